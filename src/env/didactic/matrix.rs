//! The two-agent binary matrix game of the appendix ("Pure Coordination Game" and
//! "Payoff Game"): each agent picks 0 or 1 once, and both receive the team reward
//! `(0,0) = 0`, `(0,1) = (1,0) = 1`, `(1,1) = 2` (see [`payoff`]).
//!
//! * **Ids**: `pure-coordination` and `payoff` are the same game; they differ only in
//!   the dataset generator ([`BiasedCoordination`] vs. [`ZetaMixture`]).
//! * **Observation**: the game is stateless, so every agent observes the constant
//!   1-d vector `[1.0]` (a placeholder input for networks); the global state is `[1.0]`.
//! * **Actions**: `ActionSpace::Discrete { n: 2 }`, both always legal.
//! * **Episodes**: one step; the step is terminal (`terminated = true`,
//!   `truncated = false`); stepping again before `reset` is an error.
use crate::env::{
    Action, ActionSpace, AgentSpec, BehaviourPolicy, EnvError, EnvSpec, MultiAgentEnv, Step, validate_actions,
};
use anyhow::{Result, ensure};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Team reward of the joint action `(a0, a1)`: the number of agents that chose 1.
///
/// # Panics
/// If an action is not 0 or 1 (the env validates actions before calling it).
pub fn payoff(a0: usize, a1: usize) -> f64 {
    assert!(a0 < 2 && a1 < 2, "matrix game actions are 0 or 1, got ({a0}, {a1})");
    (a0 + a1) as f64
}

fn check_table(p: &[[f64; 2]; 2]) -> Result<()> {
    ensure!(
        p.iter().flatten().all(|&x| x.is_finite() && x >= 0.0),
        "joint-action probabilities must be finite and >= 0, got {p:?}"
    );
    let total: f64 = p.iter().flatten().sum();
    ensure!((total - 1.0).abs() <= 1e-6, "joint-action probabilities must sum to 1, got {total} ({p:?})");
    Ok(())
}

/// Expected team reward `Σ p[a0][a1] · payoff(a0, a1)` of a joint-action probability
/// table `[[p00, p01], [p10, p11]]` (row = agent 0's action). Entries must be finite,
/// non-negative and sum to 1 (within 1e-6).
pub fn expected_payoff(p: &[[f64; 2]; 2]) -> Result<f64> {
    check_table(p)?;
    Ok((0..2).flat_map(|a0| (0..2).map(move |a1| p[a0][a1] * payoff(a0, a1))).sum())
}

/// The pure-coordination / payoff game; see the module docs.
pub struct MatrixGame {
    spec: EnvSpec,
    episode: super::OneStepEpisode,
}

impl MatrixGame {
    /// The game under the id `pure-coordination`.
    pub fn pure_coordination() -> Self {
        Self::with_id("pure-coordination")
    }
    /// The game under the id `payoff`.
    pub fn payoff_game() -> Self {
        Self::with_id("payoff")
    }

    fn with_id(id: &str) -> Self {
        let spec = EnvSpec {
            id: id.into(),
            partition: vec![
                "agent 0: row player (action 0 or 1)".into(),
                "agent 1: column player (action 0 or 1)".into(),
            ],
            agents: vec![AgentSpec { obs_dim: 1, action: ActionSpace::Discrete { n: 2 } }; 2],
            state_dim: 1,
            max_episode_steps: 1,
        };
        MatrixGame { spec, episode: super::OneStepEpisode::default() }
    }
}

impl MultiAgentEnv for MatrixGame {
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
        validate_actions(&self.spec, actions, |a| self.legal_actions(a))?;
        let [Action::Discrete(a0), Action::Discrete(a1)] = actions else {
            unreachable!("validated as two discrete actions")
        };
        let r = payoff(*a0, *a1);
        self.episode.finish();
        Ok(Step { obs: self.observations(), rewards: vec![r, r], terminated: true, truncated: false })
    }

    fn state(&self) -> Vec<f64> {
        vec![1.0]
    }

    fn observations(&self) -> Vec<Vec<f64>> {
        vec![vec![1.0]; 2]
    }

    fn legal_actions(&self, agent: usize) -> Option<Vec<bool>> {
        (agent < 2).then(|| vec![true, true])
    }
}

/// Draws a joint action from a probability table `[[p00, p01], [p10, p11]]`.
fn sample_table(p: &[[f64; 2]; 2], rng: &mut ChaCha8Rng) -> (usize, usize) {
    let u: f64 = rng.random();
    let mut acc = 0.0;
    for (a0, row) in p.iter().enumerate() {
        for (a1, &q) in row.iter().enumerate() {
            acc += q;
            if u < acc {
                return (a0, a1);
            }
        }
    }
    // Rounding left u above the running sum: the last cell with mass.
    let last = (0..4).rev().find(|&k| p[k / 2][k % 2] > 0.0).unwrap_or(3);
    (last / 2, last % 2)
}

fn check_matrix_env(env: &dyn MultiAgentEnv, who: &str) {
    let spec = env.spec();
    assert!(
        spec.n_agents() == 2 && spec.agents.iter().all(|a| a.action == ActionSpace::Discrete { n: 2 }),
        "{who} drives the two-agent binary matrix game only, got '{}'",
        spec.id
    );
}

/// Default joint-action frequencies of the biased pure-coordination dataset:
/// `p00 = 0.05, p01 = 0.45, p10 = 0.45, p11 = 0.05`.
pub const BIASED_DEFAULT: [[f64; 2]; 2] = [[0.05, 0.45], [0.45, 0.05]];

/// The biased pure-coordination dataset generator: joint actions drawn i.i.d. from a
/// table dominated by the suboptimal off-diagonal modes `(0,1)`, `(1,0)`, with rare
/// `(1,1)` (optimal) and `(0,0)`; [`BIASED_DEFAULT`] unless configured.
#[derive(Clone, Debug)]
pub struct BiasedCoordination {
    table: [[f64; 2]; 2],
}

impl Default for BiasedCoordination {
    fn default() -> Self {
        BiasedCoordination { table: BIASED_DEFAULT }
    }
}

impl BiasedCoordination {
    /// A generator with the given table (finite, non-negative, summing to 1).
    pub fn new(table: [[f64; 2]; 2]) -> Result<Self> {
        check_table(&table)?;
        Ok(BiasedCoordination { table })
    }
    pub fn table(&self) -> [[f64; 2]; 2] {
        self.table
    }
    pub fn sample_joint(&self, rng: &mut ChaCha8Rng) -> (usize, usize) {
        sample_table(&self.table, rng)
    }
}

impl BehaviourPolicy for BiasedCoordination {
    fn describe(&self) -> String {
        let p = self.table;
        format!(
            "biased: i.i.d. joint actions with p(0,0)={}, p(0,1)={}, p(1,0)={}, p(1,1)={}",
            p[0][0], p[0][1], p[1][0], p[1][1]
        )
    }
    /// # Panics
    /// If `env` is not the two-agent binary matrix game.
    fn act(&mut self, env: &dyn MultiAgentEnv, rng: &mut ChaCha8Rng) -> Vec<Action> {
        check_matrix_env(env, "BiasedCoordination");
        let (a0, a1) = self.sample_joint(rng);
        vec![Action::Discrete(a0), Action::Discrete(a1)]
    }
}

/// The payoff game's ζ-mixture generator `D^ζ = ζ·{(0,0),(1,1)} + (1-ζ)·{(0,1),(1,0)}`:
/// with probability ζ a diagonal (strong-interaction) joint action, uniformly one of
/// `(0,0)`, `(1,1)`; otherwise an off-diagonal one, uniformly `(0,1)` or `(1,0)`. The
/// joint table is `[[ζ/2, (1-ζ)/2], [(1-ζ)/2, ζ/2]]`, whose expected reward is 1 for
/// every ζ.
#[derive(Clone, Debug)]
pub struct ZetaMixture {
    zeta: f64,
}

impl ZetaMixture {
    /// ζ must be in `[0, 1]`.
    pub fn new(zeta: f64) -> Result<Self> {
        ensure!((0.0..=1.0).contains(&zeta), "zeta must be in [0, 1], got {zeta}");
        Ok(ZetaMixture { zeta })
    }
    pub fn zeta(&self) -> f64 {
        self.zeta
    }
    /// The generator's joint-action probability table.
    pub fn table(&self) -> [[f64; 2]; 2] {
        let (d, o) = (self.zeta / 2.0, (1.0 - self.zeta) / 2.0);
        [[d, o], [o, d]]
    }
    pub fn sample_joint(&self, rng: &mut ChaCha8Rng) -> (usize, usize) {
        let diagonal = rng.random::<f64>() < self.zeta;
        let first: usize = rng.random_range(0..2);
        if diagonal { (first, first) } else { (first, 1 - first) }
    }
}

impl BehaviourPolicy for ZetaMixture {
    fn describe(&self) -> String {
        format!(
            "zeta={}: with probability {} uniformly (0,0)/(1,1), otherwise uniformly (0,1)/(1,0)",
            self.zeta, self.zeta
        )
    }
    /// # Panics
    /// If `env` is not the two-agent binary matrix game.
    fn act(&mut self, env: &dyn MultiAgentEnv, rng: &mut ChaCha8Rng) -> Vec<Action> {
        check_matrix_env(env, "ZetaMixture");
        let (a0, a1) = self.sample_joint(rng);
        vec![Action::Discrete(a0), Action::Discrete(a1)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn counts(mut draw: impl FnMut() -> (usize, usize), n: usize) -> [[f64; 2]; 2] {
        let mut c = [[0.0; 2]; 2];
        for _ in 0..n {
            let (a, b) = draw();
            c[a][b] += 1.0;
        }
        c.map(|r| r.map(|x| x / n as f64))
    }

    fn close(a: [[f64; 2]; 2], b: [[f64; 2]; 2], tol: f64) {
        for i in 0..2 {
            for j in 0..2 {
                assert!((a[i][j] - b[i][j]).abs() <= tol, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn payoff_table() {
        assert_eq!(payoff(0, 0), 0.0);
        assert_eq!(payoff(0, 1), 1.0);
        assert_eq!(payoff(1, 0), 1.0);
        assert_eq!(payoff(1, 1), 2.0);
    }

    #[test]
    fn one_step_episode() {
        for id in ["pure-coordination", "payoff"] {
            let mut g =
                if id == "payoff" { MatrixGame::payoff_game() } else { MatrixGame::pure_coordination() };
            assert_eq!(g.spec().id, id);
            assert_eq!(g.spec().max_episode_steps, 1);
            assert!(matches!(
                g.step(&[Action::Discrete(0), Action::Discrete(0)]),
                Err(EnvError::NotReset { .. })
            ));
            for (a0, a1, r) in [(0, 0, 0.0), (0, 1, 1.0), (1, 0, 1.0), (1, 1, 2.0)] {
                assert_eq!(g.reset(5), vec![vec![1.0], vec![1.0]]);
                assert_eq!(g.state(), vec![1.0]);
                assert_eq!(g.legal_actions(1), Some(vec![true, true]));
                let s = g.step(&[Action::Discrete(a0), Action::Discrete(a1)]).unwrap();
                assert_eq!(s.rewards, vec![r, r]);
                assert!(s.terminated && !s.truncated);
                assert!(matches!(
                    g.step(&[Action::Discrete(0), Action::Discrete(0)]),
                    Err(EnvError::InvalidState { .. })
                ));
            }
        }
    }

    #[test]
    fn invalid_matrix_actions() {
        let mut g = MatrixGame::pure_coordination();
        g.reset(0);
        let env = || "pure-coordination".to_string();
        assert_eq!(
            g.step(&[Action::Discrete(0)]),
            Err(EnvError::AgentCount { env: env(), expected: 2, got: 1 })
        );
        assert_eq!(
            g.step(&[Action::Discrete(2), Action::Discrete(0)]),
            Err(EnvError::DiscreteRange { env: env(), agent: 0, action: 2, n: 2 })
        );
        assert_eq!(
            g.step(&[Action::Discrete(0), Action::Continuous(vec![1.0])]),
            Err(EnvError::NotDiscrete { env: env(), agent: 1 })
        );
        // Still playable after rejected steps.
        assert_eq!(g.step(&[Action::Discrete(1), Action::Discrete(1)]).unwrap().rewards, vec![2.0, 2.0]);
    }

    #[test]
    fn expected_payoff_of_tables() {
        // 0.1·0 + 0.2·1 + 0.3·1 + 0.4·2 = 1.3
        assert!((expected_payoff(&[[0.1, 0.2], [0.3, 0.4]]).unwrap() - 1.3).abs() < 1e-12);
        assert_eq!(expected_payoff(&[[0.0, 0.0], [0.0, 1.0]]).unwrap(), 2.0);
        // Biased default: 0.45 + 0.45 + 2·0.05 = 1.0
        assert!((expected_payoff(&BIASED_DEFAULT).unwrap() - 1.0).abs() < 1e-12);
        // Product of uniform marginals: 0.25·(0+1+1+2) = 1.0
        assert!((expected_payoff(&[[0.25; 2]; 2]).unwrap() - 1.0).abs() < 1e-12);
        assert!(expected_payoff(&[[0.5, 0.5], [0.5, 0.0]]).is_err());
        assert!(expected_payoff(&[[1.2, -0.2], [0.0, 0.0]]).is_err());
        assert!(expected_payoff(&[[f64::NAN, 0.5], [0.5, 0.0]]).is_err());
        for zeta in [0.0, 0.25, 0.5, 0.75, 1.0] {
            let t = ZetaMixture::new(zeta).unwrap().table();
            assert!((expected_payoff(&t).unwrap() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn biased_frequencies() {
        let g = MatrixGame::pure_coordination();
        let mut p = BiasedCoordination::default();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let f = counts(
            || match p.act(&g, &mut rng)[..] {
                [Action::Discrete(a), Action::Discrete(b)] => (a, b),
                _ => unreachable!(),
            },
            100_000,
        );
        close(f, [[0.05, 0.45], [0.45, 0.05]], 0.01);
        let custom = BiasedCoordination::new([[0.0, 0.5], [0.3, 0.2]]).unwrap();
        let f = counts(|| custom.sample_joint(&mut rng), 100_000);
        assert_eq!(f[0][0], 0.0);
        close(f, [[0.0, 0.5], [0.3, 0.2]], 0.01);
        assert!(BiasedCoordination::new([[0.5, 0.5], [0.5, 0.5]]).is_err());
        assert!(p.describe().contains("p(1,1)=0.05"));
    }

    #[test]
    fn zeta_frequencies() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let f = counts(|| ZetaMixture::new(0.25).unwrap().sample_joint(&mut rng), 100_000);
        close(f, [[0.125, 0.375], [0.375, 0.125]], 0.01);
        let zero = ZetaMixture::new(0.0).unwrap();
        let f = counts(|| zero.sample_joint(&mut rng), 20_000);
        assert_eq!(f[0][0] + f[1][1], 0.0);
        close(f, [[0.0, 0.5], [0.5, 0.0]], 0.02);
        let one = ZetaMixture::new(1.0).unwrap();
        let f = counts(|| one.sample_joint(&mut rng), 20_000);
        assert_eq!(f[0][1] + f[1][0], 0.0);
        close(f, [[0.5, 0.0], [0.0, 0.5]], 0.02);
        for bad in [-0.01, 1.01, f64::NAN, f64::INFINITY] {
            assert!(ZetaMixture::new(bad).is_err(), "{bad}");
        }
        // Through the trait on the env.
        let g = MatrixGame::payoff_game();
        let mut z = ZetaMixture::new(0.75).unwrap();
        let f = counts(
            || match z.act(&g, &mut rng)[..] {
                [Action::Discrete(a), Action::Discrete(b)] => (a, b),
                _ => unreachable!(),
            },
            100_000,
        );
        close(f, [[0.375, 0.125], [0.125, 0.375]], 0.01);
    }
}
