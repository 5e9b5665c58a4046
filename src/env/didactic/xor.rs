//! The continuous XOR stress test of the appendix ("XOR Stress Test"): two agents, each
//! with a 1-d action in `[-1, 1]`, one step, and the team reward
//! `r(a0, a1) = -a0 · a1` given to both agents (see [`xor_reward`]).
//!
//! The reward is maximal (`+1`) exactly at the anti-aligned corners `(-1, +1)` and
//! `(+1, -1)`, minimal (`-1`) at the aligned ones, and `0` at the centre. It is not a sum
//! `f(a0) + g(a1)` of per-agent terms: for any such sum
//! `r(1,1) + r(-1,-1) - r(1,-1) - r(-1,1) = 0`, while here it is `-4`. Each agent's best
//! action depends entirely on the other's, which is what breaks IGM factorisation.
//!
//! Observation: the constant `[1.0]` for each agent; global state `[1.0]`. The step is
//! terminal (`terminated = true`); stepping again before `reset` is an error.
use crate::env::{
    Action, ActionSpace, AgentSpec, BehaviourPolicy, EnvError, EnvSpec, MultiAgentEnv, Step, validate_actions,
};
use anyhow::{Result, ensure};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The XOR team reward `-a0 · a1`.
pub fn xor_reward(a0: f64, a1: f64) -> f64 {
    -a0 * a1
}

/// The XOR game; see the module docs.
pub struct Xor {
    spec: EnvSpec,
    episode: super::OneStepEpisode,
}

impl Default for Xor {
    fn default() -> Self {
        Self::new()
    }
}

impl Xor {
    pub fn new() -> Self {
        let spec = EnvSpec {
            id: "xor".into(),
            partition: vec!["agent 0: scalar action a0".into(), "agent 1: scalar action a1".into()],
            agents: vec![
                AgentSpec {
                    obs_dim: 1,
                    action: ActionSpace::Continuous { dim: 1, low: -1.0, high: 1.0 }
                };
                2
            ],
            state_dim: 1,
            max_episode_steps: 1,
        };
        Xor { spec, episode: super::OneStepEpisode::default() }
    }
}

impl MultiAgentEnv for Xor {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// The game is deterministic: the seed is unused.
    fn reset(&mut self, _seed: u64) -> Vec<Vec<f64>> {
        self.episode.begin();
        self.observations()
    }

    fn step(&mut self, actions: &[Action]) -> Result<Step, EnvError> {
        self.episode.check(&self.spec.id)?;
        validate_actions(&self.spec, actions, |_| None)?;
        let [Action::Continuous(a0), Action::Continuous(a1)] = actions else {
            unreachable!("validated as two continuous actions")
        };
        let r = xor_reward(a0[0], a1[0]);
        self.episode.finish();
        Ok(Step { obs: self.observations(), rewards: vec![r, r], terminated: true, truncated: false })
    }

    fn state(&self) -> Vec<f64> {
        vec![1.0]
    }

    fn observations(&self) -> Vec<Vec<f64>> {
        vec![vec![1.0]; 2]
    }
}

/// The modes of the XOR dataset: `(-1, +1)` first, `(+1, -1)` second.
pub const XOR_MODES: [[f64; 2]; 2] = [[-1.0, 1.0], [1.0, -1.0]];
/// Default per-coordinate noise of [`XorModes`].
pub const XOR_MODE_SIGMA: f64 = 0.05;

/// Fractions of joint samples `(a0, a1)` near mode `(-1, +1)`, near mode `(+1, -1)`, and
/// elsewhere (centre and everything else), in that order; they sum to 1.
///
/// A sample is near a mode when its Euclidean distance to the mode is at most `radius`.
/// The modes are `2√2` apart, so for `radius < √2` the two neighbourhoods are disjoint;
/// for larger radii a sample within both counts for the nearer mode (the first on a tie).
/// Non-finite samples count as elsewhere. An empty slice gives `(0, 0, 0)`.
pub fn xor_mode_masses(samples: &[[f64; 2]], radius: f64) -> (f64, f64, f64) {
    if samples.is_empty() {
        return (0.0, 0.0, 0.0);
    }
    let mut near = [0usize; 2];
    for s in samples {
        let d = XOR_MODES.map(|m| (s[0] - m[0]).hypot(s[1] - m[1]));
        // NaN distances fail every comparison and fall through to "elsewhere".
        let k = if d[0] <= d[1] { 0 } else { 1 };
        if d[k] <= radius {
            near[k] += 1;
        }
    }
    let n = samples.len() as f64;
    let (a, b) = (near[0] as f64 / n, near[1] as f64 / n);
    (a, b, (samples.len() - near[0] - near[1]) as f64 / n)
}

/// The XOR dataset generator: two sharp, disconnected modes. Each joint action picks
/// `(-1, +1)` or `(+1, -1)` with probability 1/2, adds independent `N(0, sigma^2)` noise
/// to both coordinates and clips them into `[-1, 1]` (so samples pile up on the
/// boundary; the env itself rejects out-of-range actions rather than clipping).
#[derive(Clone, Debug)]
pub struct XorModes {
    sigma: f64,
}

impl Default for XorModes {
    fn default() -> Self {
        XorModes { sigma: XOR_MODE_SIGMA }
    }
}

impl XorModes {
    pub fn new(sigma: f64) -> Result<Self> {
        ensure!(sigma.is_finite() && sigma >= 0.0, "sigma must be finite and >= 0, got {sigma}");
        Ok(XorModes { sigma })
    }
    pub fn sigma(&self) -> f64 {
        self.sigma
    }
    pub fn sample_joint(&self, rng: &mut ChaCha8Rng) -> [f64; 2] {
        let mode = XOR_MODES[rng.random_range(0..2)];
        mode.map(|m| (m + super::gaussian(rng, self.sigma)).clamp(-1.0, 1.0))
    }
}

impl BehaviourPolicy for XorModes {
    fn describe(&self) -> String {
        format!(
            "modes: (-1,+1) or (+1,-1) with probability 1/2 each, plus N(0, {}^2) noise per agent, clipped to [-1, 1]",
            self.sigma
        )
    }
    /// # Panics
    /// If `env` does not have two agents with 1-d continuous actions.
    fn act(&mut self, env: &dyn MultiAgentEnv, rng: &mut ChaCha8Rng) -> Vec<Action> {
        let spec = env.spec();
        assert!(
            spec.n_agents() == 2
                && spec.agents.iter().all(|a| matches!(a.action, ActionSpace::Continuous { dim: 1, .. })),
            "XorModes drives the two-agent XOR game only, got '{}'",
            spec.id
        );
        self.sample_joint(rng).iter().map(|&a| Action::Continuous(vec![a])).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn play(g: &mut Xor, a0: f64, a1: f64) -> Result<Step, EnvError> {
        g.reset(0);
        g.step(&[Action::Continuous(vec![a0]), Action::Continuous(vec![a1])])
    }

    #[test]
    fn rewards_at_corners_and_centre() {
        let mut g = Xor::new();
        for (a0, a1, r) in [
            (-1.0, 1.0, 1.0),
            (1.0, -1.0, 1.0),
            (1.0, 1.0, -1.0),
            (-1.0, -1.0, -1.0),
            (0.0, 0.0, 0.0),
            (0.5, -0.5, 0.25),
            (0.0, 1.0, 0.0),
        ] {
            let s = play(&mut g, a0, a1).unwrap();
            assert_eq!(s.rewards, vec![r, r], "({a0}, {a1})");
            assert!(s.terminated && !s.truncated);
            assert_eq!(s.obs, vec![vec![1.0], vec![1.0]]);
        }
        // Interaction contrast: zero for any sum of per-agent terms, -4 here.
        let c = xor_reward(1.0, 1.0) + xor_reward(-1.0, -1.0) - xor_reward(1.0, -1.0) - xor_reward(-1.0, 1.0);
        assert_eq!(c, -4.0);
    }

    #[test]
    fn invalid_xor_actions() {
        let mut g = Xor::new();
        assert!(matches!(
            g.step(&[Action::Continuous(vec![0.0]), Action::Continuous(vec![0.0])]),
            Err(EnvError::NotReset { .. })
        ));
        let e = play(&mut g, 1.0001, 0.0).unwrap_err();
        assert!(matches!(e, EnvError::OutOfRange { agent: 0, index: 0, .. }), "{e:?}");
        let e = play(&mut g, 0.0, f64::NAN).unwrap_err();
        assert!(matches!(e, EnvError::NonFinite { agent: 1, .. }), "{e:?}");
        g.reset(0);
        let e = g.step(&[Action::Continuous(vec![0.0, 0.0]), Action::Continuous(vec![0.0])]).unwrap_err();
        assert!(matches!(e, EnvError::ActionLength { agent: 0, expected: 1, got: 2, .. }), "{e:?}");
        let e = g.step(&[Action::Continuous(vec![0.0]), Action::Discrete(0)]).unwrap_err();
        assert!(matches!(e, EnvError::NotContinuous { agent: 1, .. }), "{e:?}");
        g.step(&[Action::Continuous(vec![0.0]), Action::Continuous(vec![0.0])]).unwrap();
        let e = g.step(&[Action::Continuous(vec![0.0]), Action::Continuous(vec![0.0])]).unwrap_err();
        assert!(matches!(e, EnvError::InvalidState { .. }), "{e:?}");
    }

    #[test]
    fn mode_masses_by_hand() {
        let samples = [
            [-1.0, 1.0],  // mode A
            [-0.9, 0.9],  // A: distance 0.1·√2 ≈ 0.141
            [1.0, -1.0],  // mode B
            [0.0, 0.0],   // centre
            [0.5, 0.5],   // elsewhere
            [1.0, 1.0],   // elsewhere (aligned corner)
            [-1.0, 0.75], // 0.25 from A: outside radius 0.2
        ];
        let (a, b, c) = xor_mode_masses(&samples, 0.2);
        assert_eq!((a, b, c), (2.0 / 7.0, 1.0 / 7.0, 4.0 / 7.0));
        let (a, b, c) = xor_mode_masses(&samples, 0.3);
        assert_eq!((a, b, c), (3.0 / 7.0, 1.0 / 7.0, 3.0 / 7.0));
        // Radius 2: the balls overlap; every sample is within 2 of its nearer mode. The
        // centre, (0.5, 0.5) and (1, 1) are equidistant from both (ties): counted for A.
        let (a, b, c) = xor_mode_masses(&samples, 2.0);
        assert_eq!((a, b, c), (6.0 / 7.0, 1.0 / 7.0, 0.0));
        assert_eq!(xor_mode_masses(&[], 0.2), (0.0, 0.0, 0.0));
        assert_eq!(xor_mode_masses(&[[f64::NAN, 1.0], [1.0, -1.0]], 0.2), (0.0, 0.5, 0.5));
    }

    #[test]
    fn generator_keeps_two_sharp_modes() {
        let g = Xor::new();
        let mut p = XorModes::default();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let samples: Vec<[f64; 2]> = (0..20_000)
            .map(|_| match &p.act(&g, &mut rng)[..] {
                [Action::Continuous(a), Action::Continuous(b)] => [a[0], b[0]],
                _ => unreachable!(),
            })
            .collect();
        assert!(samples.iter().flatten().all(|x| (-1.0..=1.0).contains(x)));
        // σ = 0.05: a sample leaves the 0.3-ball with probability ~e^{-18}.
        let (a, b, c) = xor_mode_masses(&samples, 0.3);
        assert!((a - 0.5).abs() < 0.02 && (b - 0.5).abs() < 0.02, "{a} {b}");
        assert_eq!(c, 0.0);
        // Clipping: about half of each coordinate's draws land exactly on the boundary.
        let on_edge = samples.iter().filter(|s| s[0].abs() == 1.0).count() as f64 / samples.len() as f64;
        assert!((on_edge - 0.5).abs() < 0.02, "{on_edge}");
        // Every sample is a valid env action with reward close to the optimum 1.
        let mut env = Xor::new();
        for s in &samples[..200] {
            let r = play(&mut env, s[0], s[1]).unwrap().rewards[0];
            assert!(r > 0.7, "{s:?} {r}");
        }
        let sharp = XorModes::new(0.0).unwrap();
        assert!(XOR_MODES.contains(&sharp.sample_joint(&mut rng)));
        assert!(XorModes::new(-1.0).is_err());
    }
}
