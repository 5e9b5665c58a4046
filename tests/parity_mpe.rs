//! Parity of `macflow::env::mpe::Spread` with the real mpe2 1.2.0 `simple_spread_v4`:
//! replays episodes recorded by `scripts/fixtures/record_mpe.py` from their initial
//! world state and compares observations, global state, rewards and flags.
use macflow::env::mpe::{Spread, SpreadState};
use macflow::env::{Action, MultiAgentEnv, make_env};

#[derive(serde::Deserialize)]
struct Fixture {
    source: String,
    episodes: Vec<Episode>,
}

#[derive(serde::Deserialize)]
struct Episode {
    continuous: bool,
    seed: u64,
    initial: SpreadState,
    initial_obs: Vec<Vec<f64>>,
    actions: Vec<Vec<serde_json::Value>>,
    steps: Vec<StepRecord>,
}

#[derive(serde::Deserialize)]
struct StepRecord {
    obs: Vec<Vec<f64>>,
    state: Vec<f64>,
    rewards: Vec<f64>,
    terminated: bool,
    truncated: bool,
}

const REL: f64 = 1e-6;
const ABS: f64 = 1e-9;

fn load() -> Fixture {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/mpe_spread.json");
    let text = std::fs::read_to_string(path).expect("read the fixture");
    serde_json::from_str(&text).expect("parse the fixture")
}

/// Largest relative error seen and how many values differ at all, for the report line.
struct Tracker {
    worst: f64,
    inexact: usize,
    total: usize,
}

impl Tracker {
    fn check(&mut self, what: &str, got: &[f64], want: &[f64]) {
        assert_eq!(got.len(), want.len(), "{what}: length");
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            let err = (g - w).abs();
            let tol = REL * g.abs().max(w.abs()) + ABS;
            assert!(err <= tol, "{what}[{i}]: got {g:e}, mpe2 {w:e} (error {err:e} > {tol:e})");
            if w.abs() > 1e-3 {
                self.worst = self.worst.max(err / w.abs());
            }
            self.total += 1;
            self.inexact += usize::from(g != w);
        }
    }
}

fn action(v: &serde_json::Value, continuous: bool) -> Action {
    if continuous {
        Action::Continuous(
            v.as_array().expect("continuous action").iter().map(|x| x.as_f64().unwrap()).collect(),
        )
    } else {
        Action::Discrete(v.as_u64().expect("discrete action") as usize)
    }
}

#[test]
fn spread_matches_mpe2_recordings() {
    let fixture = load();
    assert!(fixture.source.contains("mpe2==1.2.0"), "{}", fixture.source);
    let n_cont = fixture.episodes.iter().filter(|e| e.continuous).count();
    assert!(n_cont >= 1 && n_cont < fixture.episodes.len(), "both action kinds are covered");
    let mut worst = Tracker { worst: 0.0, inexact: 0, total: 0 };
    let mut collisions = 0;
    for ep in &fixture.episodes {
        let tag = format!("{} seed {}", if ep.continuous { "continuous" } else { "discrete" }, ep.seed);
        let mut env = Spread::new(ep.continuous);
        env.set_state(&ep.initial).unwrap();
        assert_eq!(env.world_state(), ep.initial, "{tag}");
        for (i, o) in ep.initial_obs.iter().enumerate() {
            worst.check(&format!("{tag} initial obs {i}"), &env.observations()[i], o);
        }
        assert_eq!(ep.actions.len(), ep.steps.len(), "{tag}");
        assert_eq!(ep.steps.len(), env.spec().max_episode_steps, "{tag}");
        for (t, (joint, rec)) in ep.actions.iter().zip(&ep.steps).enumerate() {
            let actions: Vec<Action> = joint.iter().map(|a| action(a, ep.continuous)).collect();
            let step = env.step(&actions).unwrap_or_else(|e| panic!("{tag} step {t}: {e}"));
            for (i, o) in rec.obs.iter().enumerate() {
                worst.check(&format!("{tag} step {t} obs {i}"), &step.obs[i], o);
            }
            worst.check(&format!("{tag} step {t} state"), &env.state(), &rec.state);
            worst.check(&format!("{tag} step {t} rewards"), &step.rewards, &rec.rewards);
            // mpe2 hands out float32 observations and state.
            assert!(step.obs.iter().flatten().all(|&x| x as f32 as f64 == x), "{tag} step {t}: f32 obs");
            assert_eq!(step.terminated, rec.terminated, "{tag} step {t} terminated");
            assert_eq!(step.truncated, rec.truncated, "{tag} step {t} truncated");
            if rec.rewards.iter().any(|r| *r != rec.rewards[0]) {
                collisions += 1;
            }
        }
        assert!(env.step(&vec![action(&ep.actions[0][0], ep.continuous); 3]).is_err(), "{tag}: over");
    }
    // The fixture exercises the collision term, not only the distance term.
    assert!(collisions > 0);
    eprintln!(
        "mpe parity: {} episodes, {collisions} steps with collisions, {} of {} values not bit-equal, \
         largest relative error {:e}",
        fixture.episodes.len(),
        worst.inexact,
        worst.total,
        worst.worst
    );
}

#[test]
fn registry_builds_both_forms() {
    for (id, discrete) in [("mpe-spread", false), ("mpe-spread-discrete", true)] {
        let mut env = make_env(id, &Default::default()).unwrap();
        assert_eq!(env.spec().id, id);
        assert_eq!(env.spec().is_discrete(), discrete);
        assert!(macflow::env::registry::ENV_IDS.contains(&id));
        let obs = env.reset(5);
        assert_eq!(obs.len(), 3);
        assert_eq!(env.state().len(), env.spec().state_dim);
    }
}
