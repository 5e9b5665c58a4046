//! The MATD3+BC and MA-FQL baselines: TD targets by hand, what each loss may touch,
//! checkpoints, exploration noise, and small one-step games whose outcome a wrong loss
//! would change.
use macflow::algo::fql::{MaFql, MaFqlConfig, per_agent_targets};
use macflow::algo::matd3bc::{Matd3Bc, Matd3BcConfig, smooth_target_actions, td3_targets};
use macflow::algo::{Algorithm, checkpoint, make, merge_config};
use macflow::data::Dims;
use macflow::data::batch::{Batch, DatasetSampler};
use macflow::data::collect::collect;
use macflow::env::{Action, EnvOptions, RandomPolicy, make_env};
use macflow::nn::DeviceKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

fn hopper_data() -> macflow::data::Dataset {
    let mut env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    collect(env.as_mut(), &mut RandomPolicy, 2, 0, 1, |_, _| {}).unwrap()
}

/// Parameters of the networks whose checkpoint names start with `which`, flattened.
fn weights(algo: &dyn Algorithm, which: &str) -> Vec<f32> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.safetensors");
    algo.save(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut names: Vec<String> =
        st.names().into_iter().filter(|n| n.starts_with(which)).map(String::from).collect();
    names.sort();
    assert!(!names.is_empty(), "no tensors under {which}");
    names
        .iter()
        .flat_map(|n| {
            let t = st.tensor(n).unwrap();
            t.data().chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect::<Vec<_>>()
        })
        .collect()
}

fn scalar(a: &Action) -> f64 {
    match a {
        Action::Continuous(v) => v[0],
        Action::Discrete(_) => panic!("continuous action expected"),
    }
}

/// A one-step batch on the XOR game's spec (two agents, observation `[1]`, one action
/// each in [-1, 1]; every transition terminal) with the given actions and rewards.
fn one_step_batch(actions: Vec<f32>, rewards: Vec<f32>) -> Batch {
    let b = actions.len() / 2;
    Batch {
        size: b,
        dims: Dims { t: b, n: 2, o: 1, a: 1, s: 1, k: 0 },
        obs: vec![1.0; 2 * b],
        actions,
        rewards,
        next_obs: vec![0.0; 2 * b],
        terminal: vec![1.0; b],
        next_actions: Some(vec![0.0; 2 * b]),
        legal: None,
        next_legal: None,
    }
}

#[test]
fn td_targets_and_target_smoothing_by_hand() {
    // B = 2, N = 2. Row 0: rewards (1, 3), head means 2 and 1; row 1 terminal.
    let rewards = [1.0, 3.0, 0.5, 0.5];
    let terminal = [0.0, 1.0];
    let q_next = vec![vec![1.0, 3.0, 5.0, 5.0], vec![2.0, 0.0, 9.0, 9.0]];
    // MATD3+BC: mean reward + γ min over heads of the mixed (mean) value.
    assert_eq!(td3_targets(&rewards, &terminal, &q_next, 2, 0.5), vec![2.0 + 0.5 * 1.0, 0.5]);
    // MA-FQL: each agent's own reward + γ mean over heads of its own value.
    assert_eq!(
        per_agent_targets(&rewards, &terminal, &q_next, 2, 0.5),
        vec![1.0 + 0.5 * 1.5, 3.0 + 0.5 * 1.5, 0.5, 0.5]
    );
    // Target policy smoothing: the noise is clipped to ±c, the action to [-1, 1].
    let a = smooth_target_actions(&[0.9, -0.2, 0.0], &[1.0, -10.0, 0.5], 0.2, 0.5);
    for (got, want) in a.iter().zip([1.0, -0.7, 0.1]) {
        assert!((got - want).abs() < 1e-6, "{a:?}");
    }
}

#[test]
fn matd3_each_loss_updates_only_its_own_networks_with_the_policy_delay() {
    let ds = hopper_data();
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let small = Matd3BcConfig { hidden: vec![16, 16], ..Matd3BcConfig::default() };
    let run = |cfg: Matd3BcConfig| {
        let mut algo = Matd3Bc::new(env.spec(), cfg, DeviceKind::Flex, 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let nets = ["actor", "critic", "target_actor", "target_critic"];
        let mut snaps = vec![nets.map(|w| weights(&algo, w))];
        for _ in 0..3 {
            algo.update(&sampler.sample(16, &mut rng), &mut rng).unwrap();
            snaps.push(nets.map(|w| weights(&algo, w)));
        }
        snaps
    };
    let s = run(small.clone());
    // Targets start equal to the online networks.
    assert_eq!(s[0][0], s[0][2]);
    assert_eq!(s[0][1], s[0][3]);
    // Update 1: the critic only.
    assert_ne!(s[1][1], s[0][1]);
    assert_eq!(s[1][0], s[0][0], "the actor moved on a non-delay step");
    assert_eq!((&s[1][2], &s[1][3]), (&s[0][2], &s[0][3]), "targets moved on a non-delay step");
    // Update 2: actor and both targets; each target is exactly τ-averaged towards its online net.
    assert_ne!(s[2][0], s[1][0]);
    for (target, online) in [(2, 0), (3, 1)] {
        for ((t, t0), o) in s[2][target].iter().zip(&s[1][target]).zip(&s[2][online]) {
            assert!((t - (0.995 * t0 + 0.005 * o)).abs() < 1e-6, "target {target}: {t} {t0} {o}");
        }
    }
    // Update 3: critic again, the actor rests.
    assert_eq!(s[3][0], s[2][0]);
    assert_ne!(s[3][1], s[2][1]);
    // The actor loss back-propagates through the critic but must not change it: with a
    // different actor loss the critic after update 2 is identical and the actor is not.
    let other = run(Matd3BcConfig { alpha: 0.5, bc_weight: 0.0, ..small });
    assert_eq!(other[2][1], s[2][1], "the actor loss leaked into the critic");
    assert_ne!(other[2][0], s[2][0]);
}

#[test]
fn ma_fql_each_loss_updates_only_its_own_network() {
    let ds = hopper_data();
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let small = MaFqlConfig { hidden: vec![16, 16], ..MaFqlConfig::default() };
    let run = |cfg: MaFqlConfig| {
        let mut algo = MaFql::new(env.spec(), cfg, DeviceKind::Flex, 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let nets = ["flow", "critic", "one_step_policy", "target_critic"];
        let before = nets.map(|w| weights(&algo, w));
        let m = algo.update(&sampler.sample(16, &mut rng), &mut rng).unwrap();
        for k in ["critic_loss", "flow_loss", "distill_loss", "q_policy", "actor_loss"] {
            assert!(m[k].is_finite(), "{k} = {:?}", m.get(k));
        }
        (before, nets.map(|w| weights(&algo, w)))
    };
    let (b, a) = run(small.clone());
    for k in 0..3 {
        assert_ne!(a[k], b[k], "network {k} did not move");
    }
    assert_eq!(b[1], b[3]);
    for ((t, t0), o) in a[3].iter().zip(&b[3]).zip(&a[1]) {
        assert!((t - (0.995 * t0 + 0.005 * o)).abs() < 1e-6);
    }
    // Another actor loss (α, no Q normalization): the flow and the critic are identical.
    let (_, other) = run(MaFqlConfig { alpha: 10.0, normalize_q: false, ..small });
    assert_eq!(other[0], a[0], "the actor loss leaked into the flow");
    assert_eq!(other[1], a[1], "the actor loss leaked into the critic");
    assert_ne!(other[2], a[2]);
}

#[test]
fn checkpoints_round_trip_every_name() {
    let ds = hopper_data();
    let sampler = DatasetSampler::new(&ds).unwrap();
    let mut env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let obs = env.reset(4);
    let cfg = json!({"hidden": [16, 16]});
    for (name, stored) in [("matd3bc", "matd3bc"), ("matd3", "matd3bc"), ("ma-fql", "ma-fql")] {
        let mut algo = make(name, env.spec(), DeviceKind::Flex, 0, Some(&cfg)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for _ in 0..4 {
            algo.update(&sampler.sample(8, &mut rng), &mut rng).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ckpt.safetensors");
        algo.save(&p).unwrap();
        // Rebuilt from the header alone, as `macflow eval` does.
        let header = checkpoint::read_header(&std::fs::read(&p).unwrap()).unwrap();
        assert_eq!(header.algo, stored);
        let mut back = make(&header.algo, env.spec(), DeviceKind::Flex, 99, Some(&header.config)).unwrap();
        assert_eq!(algo.noise_dim(0), 1);
        let acts = |a: &dyn Algorithm| -> Vec<Action> {
            (0..3)
                .map(|i| {
                    let o: Vec<f32> = obs[i].iter().map(|&x| x as f32).collect();
                    a.act(i, &o, &[0.3], None).unwrap()
                })
                .collect()
        };
        assert_ne!(acts(algo.as_ref()), acts(back.as_ref()), "{name}: seeds 0 and 99 act alike");
        back.load(&p).unwrap();
        assert_eq!(acts(algo.as_ref()), acts(back.as_ref()), "{name}");
        let none = vec![None; 3];
        let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(1), ChaCha8Rng::seed_from_u64(1));
        assert_eq!(algo.act_all(&obs, &none, &mut r1).unwrap(), back.act_all(&obs, &none, &mut r2).unwrap());
        // The wrong algorithm's checkpoint is refused, naming the file.
        let mut wrong = make(
            if stored == "ma-fql" { "matd3bc" } else { "ma-fql" },
            env.spec(),
            DeviceKind::Flex,
            0,
            Some(&cfg),
        )
        .unwrap();
        let e = format!("{:#}", wrong.load(&p).unwrap_err());
        assert!(e.contains("ckpt.safetensors") && e.contains(&format!("holds algorithm '{stored}'")), "{e}");
    }
}

#[test]
fn exploration_noise_perturbs_actions_only_when_on() {
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let obs = vec![0.2f32; 8];
    let cfg = json!({"hidden": [16]});
    let matd3 = make("matd3", env.spec(), DeviceKind::Flex, 1, Some(&cfg)).unwrap();
    let offline = make(
        "matd3",
        env.spec(),
        DeviceKind::Flex,
        1,
        Some(&json!({"hidden": [16], "exploration_noise": 0.0})),
    )
    .unwrap();
    let mu = scalar(&offline.act(0, &obs, &[0.0], None).unwrap());
    for z in [-1.5f32, -0.2, 0.7, 30.0] {
        let a = scalar(&matd3.act(0, &obs, &[z], None).unwrap());
        assert!((a - (mu + 0.1 * z as f64).clamp(-1.0, 1.0)).abs() < 1e-6, "z {z}: {a} vs μ {mu}");
        assert_eq!(scalar(&offline.act(0, &obs, &[z], None).unwrap()), mu);
    }
    assert_eq!(scalar(&matd3.act(0, &obs, &[30.0], None).unwrap()), 1.0);
    // act_all draws the noise itself: different draws, different actions, when it is on.
    let all = vec![vec![0.2; 8], vec![0.2; 9], vec![0.2; 8]];
    let none = vec![None; 3];
    let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(1), ChaCha8Rng::seed_from_u64(2));
    assert_ne!(matd3.act_all(&all, &none, &mut r1).unwrap(), matd3.act_all(&all, &none, &mut r2).unwrap());
    assert_eq!(
        offline.act_all(&all, &none, &mut r1).unwrap(),
        offline.act_all(&all, &none, &mut r2).unwrap()
    );
    // `matd3` is matd3bc without the BC term and with TD3's exploration noise.
    let defaults = merge_config(Matd3BcConfig::matd3(), &json!({})).unwrap();
    assert_eq!((defaults.bc_weight, defaults.exploration_noise), (0.0, 0.1));
    assert_eq!(Matd3BcConfig::default().bc_weight, 1.0);
}

#[test]
fn discrete_and_other_action_boxes_are_refused() {
    let discrete = make_env("mpe-spread-discrete", &EnvOptions::default()).unwrap();
    for name in ["matd3bc", "matd3", "ma-fql"] {
        let e = make(name, discrete.spec(), DeviceKind::Flex, 0, None).err().expect("refused").to_string();
        assert!(e.contains("continuous actions only") && e.contains("mpe-spread-discrete"), "{name}: {e}");
    }
    // MATD3(+BC) maps its tanh actors onto any bounded box; MA-FQL acts in [-1, 1], and
    // `make` serves it on other boxes through the unit-box map.
    let box01 = make_env("mpe-spread", &EnvOptions::default()).unwrap();
    for name in ["matd3bc", "matd3", "ma-fql"] {
        assert!(make(name, box01.spec(), DeviceKind::Flex, 0, None).is_ok(), "{name} on [0, 1]");
    }
    let e = macflow::algo::fql::MaFql::new(box01.spec(), Default::default(), DeviceKind::Flex, 0)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("acts in [-1, 1]") && e.contains("mpe-spread"), "{e}");
}

/// The factorizable one-step game of the outcome tests: on the XOR spec, actions drawn
/// uniformly from [-1, 1] and rewards `r_i = −(a_i − c_i)²` with `c = (0.6, −0.6)`. (The
/// XOR reward itself is no use here: an IGM critic cannot express `−a0·a1`, and on the
/// two-mode data each agent's value is symmetric in ±1, so where a Q-maximizing actor
/// ends is a coin flip per agent.)
fn quadratic_game(b: usize, rng: &mut ChaCha8Rng) -> Batch {
    let actions: Vec<f32> = (0..2 * b).map(|_| rng.random_range(-1.0..1.0)).collect();
    let c = [0.6f32, -0.6];
    let rewards = actions.iter().enumerate().map(|(j, &a)| -(a - c[j % 2]).powi(2)).collect();
    one_step_batch(actions, rewards)
}

#[test]
fn matd3_finds_the_rewarding_action_that_bc_averages_away() {
    let spec = make_env("xor", &EnvOptions::default()).unwrap().spec().clone();
    let train = |name: &str, extra: serde_json::Value| {
        let mut cfg = json!({"hidden": [32, 32], "adam": {"lr": 1e-3}});
        cfg.as_object_mut().unwrap().extend(extra.as_object().unwrap().clone());
        let mut algo = make(name, &spec, DeviceKind::Flex, 0, Some(&cfg)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..800 {
            algo.update(&quadratic_game(128, &mut rng), &mut rng).unwrap();
        }
        [0, 1].map(|i| scalar(&algo.act(i, &[1.0], &[0.0], None).unwrap()))
    };
    let reward = |a: [f64; 2]| -((a[0] - 0.6).powi(2) + (a[1] + 0.6).powi(2)) / 2.0;
    let bc = train("bc", json!({}));
    let td3 = train("matd3", json!({"exploration_noise": 0.0}));
    let heavy_bc = train("matd3bc", json!({"bc_weight": 100.0}));
    // BC regresses on the mean of the uniform actions, 0; MATD3 climbs its critic to c.
    assert!(bc.iter().all(|a| a.abs() < 0.15), "BC {bc:?}");
    assert!((td3[0] - 0.6).abs() < 0.2 && (td3[1] + 0.6).abs() < 0.2, "MATD3 {td3:?}");
    assert!(reward(td3) > reward(bc) + 0.25, "MATD3 {td3:?} vs BC {bc:?}");
    // A dominant BC term holds the actor at the data mean: stationary at 0.6 λ / (λ + 100).
    assert!(heavy_bc.iter().all(|a| a.abs() < 0.2), "bc_weight 100: {heavy_bc:?}");
}

#[test]
fn ma_fql_stays_on_the_data_support_and_follows_its_own_reward() {
    // Each agent's actions uniform on [-0.8, 0]. Agent 0's reward 2 + a0 prefers the top of
    // that support (and beyond: the unconstrained optimum is a0 = 1); agent 1's, 2 − a0,
    // does not depend on its own action. Each agent's own critic should push agent 0 up
    // and leave agent 1 alone (a shared team reward would leave both alone), while
    // distillation from the agent's flow with the same noise keeps the one-step policy a
    // spread-out distribution near the data, not the point the critic prefers.
    let spec = make_env("xor", &EnvOptions::default()).unwrap().spec().clone();
    let data = |b: usize, rng: &mut ChaCha8Rng| {
        let actions: Vec<f32> = (0..2 * b).map(|_| rng.random_range(-0.8..0.0)).collect();
        let rewards = actions.chunks(2).flat_map(|p| [2.0 + p[0], 2.0 - p[0]]).collect();
        one_step_batch(actions, rewards)
    };
    // α 2 rather than 3: a larger, easier to see move for the same 800 updates.
    let cfg = MaFqlConfig {
        hidden: vec![32, 32],
        alpha: 2.0,
        adam: macflow::nn::AdamSettings { lr: 1e-3, ..Default::default() },
        ..MaFqlConfig::default()
    };
    let mut algo = MaFql::new(&spec, cfg, DeviceKind::Flex, 0).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let steps = 800;
    let mut q = Vec::new();
    for _ in 0..steps {
        q.push(algo.update(&data(128, &mut rng), &mut rng).unwrap()["q_policy"]);
    }
    let z = macflow::algo::nets::normal(&mut rng, 2000);
    let mean = |x: &[f32]| x.iter().map(|&v| v as f64).sum::<f64>() / x.len() as f64;
    let std =
        |x: &[f32]| (x.iter().map(|&v| (v as f64 - mean(x)).powi(2)).sum::<f64>() / x.len() as f64).sqrt();
    let inside = |x: &[f32], lo: f64, hi: f64| {
        x.iter().filter(|&&v| (lo..=hi).contains(&(v as f64))).count() as f64 / x.len() as f64
    };
    let mut shift = [0.0; 2];
    for (i, s) in shift.iter_mut().enumerate() {
        let flow = algo.sample_agent(i, &[1.0], &z, true).unwrap();
        let pi = algo.sample_agent(i, &[1.0], &z, false).unwrap();
        // The flow reproduces the data (mean −0.4, std 0.8/√12 ≈ 0.23; its edges come out
        // a little soft at this size) ...
        let (fm, fs) = (mean(&flow), std(&flow));
        assert!((fm + 0.4).abs() < 0.06 && (0.15..0.3).contains(&fs), "agent {i} flow: mean {fm} std {fs}");
        // ... and the one-step policy stays a spread-out distribution on (or just above) its
        // support: the critic alone would send agent 0 to a single point at +1.
        let (pm, ps, ins) = (mean(&pi), std(&pi), inside(&pi, -0.9, 0.25));
        assert!(ins > 0.95 && ps > 0.12, "agent {i} one-step policy: mean {pm} std {ps}, {ins} inside");
        *s = mean(&pi) - mean(&flow);
    }
    assert!(shift[0] > 0.05 && shift[0] > shift[1].abs() + 0.03, "shifts {shift:?}");
    // The critics learn the policy's values: 2 + E[a0] for agent 0 and 2 − E[a0] for agent 1,
    // whose mean `q_policy` reports (2, up to the critics' error).
    let late = q[steps - 50..].iter().sum::<f64>() / 50.0;
    assert!((late - 2.0).abs() < 0.15, "Q(policy) {:.3} -> {late:.3}", q[0]);
}
