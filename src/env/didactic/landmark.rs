//! Landmark covering (`landmark-<N>`): the paper's didactic task (Section "Didactic
//! Example"), scaled up to 40 agents in the appendix.
//!
//! * **Plane and layout.** N agents and N landmarks in an unbounded 2-D plane. With
//!   [`LandmarkCovering::new`] the landmarks sit evenly on the circle of radius
//!   [`LANDMARK_RADIUS`] = 1 around the origin: landmark `k` at angle `φ + 2πk/N`. The
//!   rotation `φ` is 0 for `seed_layout = 0` (the registry's layout, so landmark 0 is at
//!   `(1, 0)`); any other seed draws `φ` uniformly from `[0, 2π/N)` with
//!   `ChaCha8Rng::seed_from_u64(seed_layout)`. [`LandmarkCovering::with_landmarks`] takes
//!   an explicit layout.
//! * **Observation** of agent `i` (dim `2 + 2N`): its own absolute position `(x_i, y_i)`,
//!   then every landmark's absolute position `(lx_0, ly_0, …, lx_{N-1}, ly_{N-1})`. Agents
//!   do not see each other.
//! * **Action**: a movement vector in `[-1, 1]^2`; the agent moves by
//!   [`LANDMARK_STEP_SIZE`] (0.1) times it. Out-of-range or non-finite actions are errors.
//! * **Reward** (per agent, after the move): minus the distance from agent `i` to the
//!   landmark assigned to it by the optimal assignment, i.e. the permutation minimising the
//!   total agent–landmark Euclidean distance, solved exactly with the Jonker–Volgenant
//!   shortest augmenting path algorithm of the `lsap` crate (a port of scipy's
//!   `linear_sum_assignment`). The team return is the sum over agents.
//! * **Episodes**: `reset(seed)` draws every agent's start uniformly from
//!   `[-1, 1]^2` with `ChaCha8Rng::seed_from_u64(seed)`; episodes never terminate and are
//!   truncated after [`LANDMARK_EPISODE_STEPS`] (25) steps.
//! * **Global state** (dim `4N`): all agent positions `(x_0, y_0, …)`, then all landmark
//!   positions.
use crate::env::{
    Action, ActionSpace, AgentSpec, BehaviourPolicy, EnvError, EnvSpec, MultiAgentEnv, Step, validate_actions,
};
use anyhow::{Result, bail, ensure};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Fewest agents a landmark game takes.
pub const LANDMARK_MIN_AGENTS: usize = 3;
/// Most agents a landmark game takes (the appendix scales up to 40).
pub const LANDMARK_MAX_AGENTS: usize = 40;
/// Distance moved per unit of action along each axis.
pub const LANDMARK_STEP_SIZE: f64 = 0.1;
/// Episodes are truncated after this many steps.
pub const LANDMARK_EPISODE_STEPS: usize = 25;
/// Radius of the circle the default landmark layout lies on.
pub const LANDMARK_RADIUS: f64 = 1.0;
/// Agents start uniformly in `[-START_HALF_WIDTH, START_HALF_WIDTH]^2`.
pub const LANDMARK_START_HALF_WIDTH: f64 = 1.0;

/// The optimal assignment of agents to landmarks: entry `i` is the landmark of agent `i`
/// under the permutation of minimum total Euclidean distance. Needs as many landmarks as
/// agents, and finite coordinates.
pub fn optimal_assignment(agents: &[[f64; 2]], landmarks: &[[f64; 2]]) -> Result<Vec<usize>> {
    let n = agents.len();
    ensure!(landmarks.len() == n, "{n} agents but {} landmarks", landmarks.len());
    let cost: Vec<f64> =
        agents.iter().flat_map(|a| landmarks.iter().map(move |l| distance(*a, *l))).collect();
    ensure!(cost.iter().all(|c| c.is_finite()), "non-finite agent or landmark coordinates");
    let (rows, cols) =
        lsap::solve(n, n, &cost, false).map_err(|e| anyhow::anyhow!("assignment failed: {e:?}"))?;
    let mut assignment = vec![usize::MAX; n];
    for (r, c) in rows.into_iter().zip(cols) {
        assignment[r] = c;
    }
    ensure!(assignment.iter().all(|&c| c < n), "assignment solver left an agent unassigned");
    Ok(assignment)
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The landmark covering game; see the module docs for its definition.
pub struct LandmarkCovering {
    spec: EnvSpec,
    landmarks: Vec<[f64; 2]>,
    agents: Vec<[f64; 2]>,
    t: usize,
    started: bool,
}

impl LandmarkCovering {
    /// N agents and N landmarks evenly on the unit circle, rotated by a seeded angle
    /// (none for `seed_layout = 0`); N must be in `3..=40`.
    pub fn new(n_agents: usize, seed_layout: u64) -> Result<Self> {
        check_count(n_agents)?;
        let phi = if seed_layout == 0 {
            0.0
        } else {
            let mut rng = ChaCha8Rng::seed_from_u64(seed_layout);
            rng.random_range(0.0..std::f64::consts::TAU / n_agents as f64)
        };
        let landmarks = (0..n_agents)
            .map(|k| {
                let angle = phi + std::f64::consts::TAU * k as f64 / n_agents as f64;
                [LANDMARK_RADIUS * angle.cos(), LANDMARK_RADIUS * angle.sin()]
            })
            .collect();
        Self::with_landmarks(landmarks)
    }

    /// A game with an explicit landmark layout (one landmark per agent, 3 to 40).
    pub fn with_landmarks(landmarks: Vec<[f64; 2]>) -> Result<Self> {
        let n = landmarks.len();
        check_count(n)?;
        ensure!(landmarks.iter().flatten().all(|c| c.is_finite()), "landmark coordinates must be finite");
        let spec = EnvSpec {
            id: format!("landmark-{n}"),
            partition: (0..n)
                .map(|i| format!("agent {i}: point mass {i} (covers one of {n} landmarks)"))
                .collect(),
            agents: vec![
                AgentSpec {
                    obs_dim: 2 + 2 * n,
                    action: ActionSpace::Continuous { dim: 2, low: -1.0, high: 1.0 }
                };
                n
            ],
            state_dim: 4 * n,
            max_episode_steps: LANDMARK_EPISODE_STEPS,
        };
        Ok(LandmarkCovering { spec, agents: vec![[0.0; 2]; n], landmarks, t: 0, started: false })
    }

    pub fn n_agents(&self) -> usize {
        self.landmarks.len()
    }
    pub fn landmarks(&self) -> &[[f64; 2]] {
        &self.landmarks
    }
    pub fn agent_positions(&self) -> &[[f64; 2]] {
        &self.agents
    }
    /// Steps taken in the current episode.
    pub fn steps_taken(&self) -> usize {
        self.t
    }

    /// Starts an episode from the given agent positions instead of random ones.
    pub fn reset_to(&mut self, positions: &[[f64; 2]]) -> Result<Vec<Vec<f64>>, EnvError> {
        if positions.len() != self.n_agents() {
            return Err(self.invalid(format!(
                "reset_to got {} positions for {} agents",
                positions.len(),
                self.n_agents()
            )));
        }
        if !positions.iter().flatten().all(|c| c.is_finite()) {
            return Err(self.invalid("reset_to got non-finite positions".into()));
        }
        self.agents = positions.to_vec();
        self.t = 0;
        self.started = true;
        Ok(self.observations())
    }

    /// The current optimal assignment (landmark of each agent).
    pub fn assignment(&self) -> Result<Vec<usize>, EnvError> {
        optimal_assignment(&self.agents, &self.landmarks).map_err(|e| self.invalid(e.to_string()))
    }

    /// Per-agent rewards at the current positions: minus the distance to the landmark
    /// given by the optimal assignment.
    pub fn current_rewards(&self) -> Result<Vec<f64>, EnvError> {
        let assignment = self.assignment()?;
        Ok(self.agents.iter().zip(assignment).map(|(a, l)| -distance(*a, self.landmarks[l])).collect())
    }

    fn invalid(&self, reason: String) -> EnvError {
        EnvError::InvalidState { env: self.spec.id.clone(), reason }
    }
}

fn check_count(n: usize) -> Result<()> {
    if !(LANDMARK_MIN_AGENTS..=LANDMARK_MAX_AGENTS).contains(&n) {
        bail!("landmark covering takes {LANDMARK_MIN_AGENTS} to {LANDMARK_MAX_AGENTS} agents, got {n}");
    }
    Ok(())
}

impl MultiAgentEnv for LandmarkCovering {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Vec<Vec<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let h = LANDMARK_START_HALF_WIDTH;
        for p in &mut self.agents {
            *p = [rng.random_range(-h..=h), rng.random_range(-h..=h)];
        }
        self.t = 0;
        self.started = true;
        self.observations()
    }

    fn step(&mut self, actions: &[Action]) -> Result<Step, EnvError> {
        if !self.started {
            return Err(EnvError::NotReset { env: self.spec.id.clone() });
        }
        if self.t >= LANDMARK_EPISODE_STEPS {
            return Err(self.invalid(format!(
                "episode was truncated after {LANDMARK_EPISODE_STEPS} steps; call reset()"
            )));
        }
        validate_actions(&self.spec, actions, |_| None)?;
        for (p, a) in self.agents.iter_mut().zip(actions) {
            let Action::Continuous(a) = a else { unreachable!("validated as continuous") };
            p[0] += LANDMARK_STEP_SIZE * a[0];
            p[1] += LANDMARK_STEP_SIZE * a[1];
        }
        self.t += 1;
        let rewards = self.current_rewards()?;
        Ok(Step {
            obs: self.observations(),
            rewards,
            terminated: false,
            truncated: self.t >= LANDMARK_EPISODE_STEPS,
        })
    }

    fn state(&self) -> Vec<f64> {
        self.agents.iter().chain(&self.landmarks).flatten().copied().collect()
    }

    fn observations(&self) -> Vec<Vec<f64>> {
        let landmarks: Vec<f64> = self.landmarks.iter().flatten().copied().collect();
        self.agents
            .iter()
            .map(|p| {
                let mut o = Vec::with_capacity(2 + landmarks.len());
                o.extend_from_slice(p);
                o.extend_from_slice(&landmarks);
                o
            })
            .collect()
    }
}

/// Default action noise of [`LandmarkExpert`] (standard deviation, in action units).
pub const LANDMARK_EXPERT_NOISE: f64 = 0.1;

/// Noisy scripted expert for `landmark-<N>` datasets. At every step it solves the optimal
/// assignment for the current positions (read from the global state) and moves each agent
/// straight toward its landmark: action `clip((l - p) / step_size, -1, 1)`, i.e. full
/// speed when far and exactly onto the landmark when within reach; then adds independent
/// Gaussian noise of standard deviation `noise_std` to every component and clips into
/// `[-1, 1]` again. Since starts are random, which agent covers which landmark changes
/// from episode to episode: the dataset holds the many partitions of agents across
/// landmarks.
#[derive(Clone, Debug)]
pub struct LandmarkExpert {
    noise_std: f64,
}

impl Default for LandmarkExpert {
    fn default() -> Self {
        LandmarkExpert { noise_std: LANDMARK_EXPERT_NOISE }
    }
}

impl LandmarkExpert {
    pub fn new(noise_std: f64) -> Result<Self> {
        ensure!(
            noise_std.is_finite() && noise_std >= 0.0,
            "noise_std must be finite and >= 0, got {noise_std}"
        );
        Ok(LandmarkExpert { noise_std })
    }
    pub fn noise_std(&self) -> f64 {
        self.noise_std
    }

    /// The noiseless expert action of every agent for the given positions.
    pub fn clean_actions(agents: &[[f64; 2]], landmarks: &[[f64; 2]]) -> Result<Vec<[f64; 2]>> {
        let assignment = optimal_assignment(agents, landmarks)?;
        Ok(agents
            .iter()
            .zip(assignment)
            .map(|(p, l)| {
                let l = landmarks[l];
                [
                    ((l[0] - p[0]) / LANDMARK_STEP_SIZE).clamp(-1.0, 1.0),
                    ((l[1] - p[1]) / LANDMARK_STEP_SIZE).clamp(-1.0, 1.0),
                ]
            })
            .collect())
    }
}

impl BehaviourPolicy for LandmarkExpert {
    fn describe(&self) -> String {
        format!(
            "expert: moves each agent toward its landmark under the optimal assignment (clip((l-p)/{LANDMARK_STEP_SIZE}, -1, 1)), plus N(0, {}^2) noise per component, clipped to [-1, 1]",
            self.noise_std
        )
    }

    /// # Panics
    /// If `env` is not a landmark covering game (its global state is not `4N` long).
    fn act(&mut self, env: &dyn MultiAgentEnv, rng: &mut ChaCha8Rng) -> Vec<Action> {
        let n = env.spec().n_agents();
        let state = env.state();
        assert!(
            env.spec().id.starts_with("landmark-") && state.len() == 4 * n,
            "LandmarkExpert drives landmark-<N> envs only, got '{}'",
            env.spec().id
        );
        let pts: Vec<[f64; 2]> = state.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
        let (agents, landmarks) = pts.split_at(n);
        let clean = Self::clean_actions(agents, landmarks).expect("landmark env state is finite and square");
        clean
            .into_iter()
            .map(|a| {
                Action::Continuous(
                    a.iter().map(|&x| (x + super::gaussian(rng, self.noise_std)).clamp(-1.0, 1.0)).collect(),
                )
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPS: f64 = 1e-12;

    fn cont(a: &[[f64; 2]]) -> Vec<Action> {
        a.iter().map(|a| Action::Continuous(a.to_vec())).collect()
    }

    /// Landmarks L0 = (0,0), L1 = (4,0), L2 = (0,3); agents A0 = (0,-3), A1 = (0,1),
    /// A2 = (2,0). Every agent's nearest landmark is L0. Greedy closest-pair-first takes
    /// A1-L0 (1), then A2-L1 (2), then A0-L2 (6): total 9. The optimum is A0-L0 (3),
    /// A1-L2 (2), A2-L1 (2): total 7 (the other four permutations cost
    /// 1+√20+√13 ≈ 9.08, 3+√13+√17 ≈ 10.73, 5+1+√13 ≈ 9.61, 5+√17+2 ≈ 11.12).
    fn hand_game() -> LandmarkCovering {
        let mut g = LandmarkCovering::with_landmarks(vec![[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]]).unwrap();
        g.reset_to(&[[0.0, -3.0], [0.0, 1.0], [2.0, 0.0]]).unwrap();
        g
    }

    #[test]
    fn optimal_assignment_beats_greedy_by_hand() {
        let g = hand_game();
        assert_eq!(g.assignment().unwrap(), vec![0, 2, 1]);
        let r = g.current_rewards().unwrap();
        assert_eq!(r, vec![-3.0, -2.0, -2.0]);
        // Zero actions leave everything in place: the step reward is the same.
        let mut g = g;
        let s = g.step(&cont(&[[0.0, 0.0]; 3])).unwrap();
        assert_eq!(s.rewards, vec![-3.0, -2.0, -2.0]);
        assert!(!s.terminated && !s.truncated);
    }

    #[test]
    fn move_then_reward() {
        let mut g = hand_game();
        // A0 moves up by 0.1 to (0,-2.9) → 2.9 from L0; A1 moves by (0.05,-0.1) to
        // (0.05, 0.9): distance to L2 = hypot(0.05, 2.1); A2 moves right by 0.1 to
        // (2.1, 0) → 1.9 from L1. The assignment stays 0,2,1 (cost ≈ 6.90 vs 8.95 next).
        let s = g.step(&cont(&[[0.0, 1.0], [0.5, -1.0], [1.0, 0.0]])).unwrap();
        assert_eq!(g.assignment().unwrap(), vec![0, 2, 1]);
        assert!((g.agent_positions()[1][0] - 0.05).abs() < EPS);
        assert!((g.agent_positions()[1][1] - 0.9).abs() < EPS);
        let expect = [-2.9, -(0.05f64 * 0.05 + 2.1 * 2.1).sqrt(), -1.9];
        for (r, e) in s.rewards.iter().zip(expect) {
            assert!((r - e).abs() < 1e-12, "{r} vs {e}");
        }
    }

    #[test]
    fn assignment_on_rectangle() {
        // Agents listed in a different order from the landmarks, each 0.1√2 from one
        // corner: the assignment maps each to its own corner, not the index order.
        let landmarks = [[-1.0, 1.0], [1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]];
        let agents = [[0.9, 0.9], [-0.9, 0.9], [0.9, -0.9], [-0.9, -0.9]];
        assert_eq!(optimal_assignment(&agents, &landmarks).unwrap(), vec![1, 0, 3, 2]);
        assert!(optimal_assignment(&agents[..3], &landmarks).is_err());
        assert!(optimal_assignment(&[[f64::NAN, 0.0]], &[[0.0, 0.0]]).is_err());
    }

    #[test]
    fn layout_and_obs() {
        let mut g = LandmarkCovering::new(4, 0).unwrap();
        let l = g.landmarks();
        let expect = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]];
        for (a, b) in l.iter().zip(expect) {
            assert!((a[0] - b[0]).abs() < EPS && (a[1] - b[1]).abs() < EPS, "{a:?} vs {b:?}");
        }
        let spec = g.spec().clone();
        assert_eq!(spec.id, "landmark-4");
        assert_eq!(spec.agents[0].obs_dim, 10);
        assert_eq!(spec.state_dim, 16);
        assert_eq!(spec.max_episode_steps, 25);
        g.reset_to(&[[0.5, 0.25], [0.0, 0.0], [-2.0, 3.0], [0.1, 0.2]]).unwrap();
        let obs = g.observations();
        assert_eq!(obs.len(), 4);
        assert_eq!(&obs[2][..2], &[-2.0, 3.0]);
        assert_eq!(obs[2].len(), 10);
        assert_eq!(&obs[0][2..], &g.state()[8..]);
        let st = g.state();
        assert_eq!(&st[..8], &[0.5, 0.25, 0.0, 0.0, -2.0, 3.0, 0.1, 0.2]);
        // A seeded layout is a rotation of the circle: still radius 1, spacing 90°.
        let r = LandmarkCovering::new(4, 7).unwrap();
        let r2 = LandmarkCovering::new(4, 7).unwrap();
        assert_eq!(r.landmarks(), r2.landmarks());
        assert_ne!(r.landmarks(), g.landmarks());
        for (p, q) in r.landmarks().iter().zip(r.landmarks().iter().cycle().skip(1)) {
            assert!((p[0].hypot(p[1]) - 1.0).abs() < EPS);
            assert!((p[0] * q[0] + p[1] * q[1]).abs() < EPS, "neighbours 90° apart");
        }
    }

    #[test]
    fn reset_is_seeded_and_in_box() {
        let mut g = LandmarkCovering::new(5, 0).unwrap();
        let a = g.reset(3);
        let b = g.reset(3);
        let c = g.reset(4);
        assert_eq!(a, b);
        assert_ne!(a, c);
        for o in &a {
            assert!(o[0].abs() <= 1.0 && o[1].abs() <= 1.0);
        }
    }

    #[test]
    fn truncation_after_25_steps() {
        let mut g = LandmarkCovering::new(3, 0).unwrap();
        g.reset(0);
        for t in 1..=25 {
            let s = g.step(&cont(&[[0.0, 0.0]; 3])).unwrap();
            assert!(!s.terminated);
            assert_eq!(s.truncated, t == 25, "step {t}");
        }
        assert!(matches!(g.step(&cont(&[[0.0, 0.0]; 3])), Err(EnvError::InvalidState { .. })));
        g.reset(1);
        assert!(g.step(&cont(&[[0.0, 0.0]; 3])).is_ok());
    }

    #[test]
    fn invalid_actions_are_errors() {
        let mut g = LandmarkCovering::new(3, 0).unwrap();
        let z = [0.0, 0.0];
        assert_eq!(g.step(&cont(&[z; 3])), Err(EnvError::NotReset { env: "landmark-3".into() }));
        g.reset(0);
        let before = g.state();
        let env = || "landmark-3".to_string();
        assert_eq!(g.step(&cont(&[z; 2])), Err(EnvError::AgentCount { env: env(), expected: 3, got: 2 }));
        let mut a = cont(&[z; 3]);
        a[1] = Action::Continuous(vec![0.0]);
        assert_eq!(g.step(&a), Err(EnvError::ActionLength { env: env(), agent: 1, expected: 2, got: 1 }));
        let e = g.step(&cont(&[z, z, [0.0, f64::NAN]])).unwrap_err();
        assert!(matches!(e, EnvError::NonFinite { agent: 2, index: 1, .. }), "{e:?}");
        assert_eq!(
            g.step(&cont(&[[1.5, 0.0], z, z])),
            Err(EnvError::OutOfRange { env: env(), agent: 0, index: 0, value: 1.5, low: -1.0, high: 1.0 })
        );
        let mut a = cont(&[z; 3]);
        a[0] = Action::Discrete(1);
        assert_eq!(g.step(&a), Err(EnvError::NotContinuous { env: env(), agent: 0, got: 1 }));
        // Rejected steps change nothing and do not count.
        assert_eq!(g.state(), before);
        assert_eq!(g.steps_taken(), 0);
        assert!(g.reset_to(&[z; 2]).is_err());
        assert!(g.reset_to(&[z, z, [f64::INFINITY, 0.0]]).is_err());
    }

    #[test]
    fn agent_count_bounds() {
        assert!(LandmarkCovering::new(2, 0).is_err());
        assert!(LandmarkCovering::new(41, 0).is_err());
        let mut g = LandmarkCovering::new(40, 0).unwrap();
        assert_eq!(g.spec().agents[39].obs_dim, 82);
        g.reset(9);
        let s = g.step(&cont(&[[0.0, 0.0]; 40])).unwrap();
        assert_eq!(s.rewards.len(), 40);
        let mut seen = g.assignment().unwrap();
        seen.sort();
        assert_eq!(seen, (0..40).collect::<Vec<_>>());
        assert!(LandmarkCovering::with_landmarks(vec![[0.0, 0.0]; 2]).is_err());
        assert!(LandmarkCovering::with_landmarks(vec![[0.0, 0.0], [1.0, 0.0], [f64::NAN, 0.0]]).is_err());
    }

    #[test]
    fn expert_actions_by_hand() {
        // Hand game: A0 → L0 straight up, 3 away: (0, 1); A1 → L2 (0,3) from (0,1): (0, 1);
        // A2 → L1 (4,0) from (2,0): (1, 0). Near a landmark the action lands exactly on it.
        let g = hand_game();
        let clean = LandmarkExpert::clean_actions(g.agent_positions(), g.landmarks()).unwrap();
        assert_eq!(clean, vec![[0.0, 1.0], [0.0, 1.0], [1.0, 0.0]]);
        let near = LandmarkExpert::clean_actions(
            &[[0.03, -0.05], [3.0, 0.0], [0.0, 2.96]],
            &[[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]],
        )
        .unwrap();
        let want = [[-0.3, 0.5], [1.0, 0.0], [0.0, 0.4]];
        for (a, b) in near.iter().zip(want) {
            assert!((a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12, "{a:?} vs {b:?}");
        }
        // Noiseless expert through the trait equals clean_actions.
        let mut expert = LandmarkExpert::new(0.0).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert_eq!(expert.act(&g, &mut rng), cont(&clean));
        assert!(LandmarkExpert::new(-0.1).is_err());
        assert!(LandmarkExpert::new(f64::NAN).is_err());
    }

    #[test]
    fn noisy_expert_covers_landmarks_with_valid_actions() {
        let mut g = LandmarkCovering::new(6, 0).unwrap();
        let mut expert = LandmarkExpert::default();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut partitions = std::collections::HashSet::new();
        for ep in 0..20 {
            g.reset(ep);
            partitions.insert(g.assignment().unwrap());
            let s = loop {
                let a = expert.act(&g, &mut rng);
                let s = g.step(&a).expect("expert actions are always valid");
                if s.truncated {
                    break s;
                }
            };
            // Start ≤ 2 away along each axis; 25 steps at up to 0.1 per axis is enough to
            // arrive, so every agent ends close to its landmark (noise 0.1 → ~0.01 jitter).
            assert!(s.rewards.iter().all(|&r| r > -0.05), "episode {ep}: {:?}", s.rewards);
        }
        // Different starts give different partitions of agents across landmarks.
        assert!(partitions.len() > 5, "{}", partitions.len());
    }
}
