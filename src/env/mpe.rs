//! MPE Spread (cooperative navigation): `mpe2` 1.2.0 `simple_spread_v4` with
//! `N=3` agents, 3 landmarks, `local_ratio=0.5`, `max_cycles=25`.
//!
//! The semantics follow mpe2 step by step (`_mpe_utils/core.py`, `_mpe_utils/simple_env.py`,
//! `simple_spread/simple_spread.py`), in float64 and in mpe2's order of operations:
//!
//! * Action to force: continuous `u = [a[2] - a[1], a[4] - a[3]] * 5` (sensitivity 5, no
//!   `accel` set); discrete `0` no-op, `1` -x, `2` +x, `3` -y, `4` +y, times 5. No motor noise.
//! * Contact force between every pair of agents (landmarks do not collide), always applied:
//!   `f = 100 * delta / dist * logaddexp(0, -(dist - 0.3) / 1e-3) * 1e-3` with
//!   `delta = pos_a - pos_b`, `+f` on `a` and `-f` on `b`, accumulated pair by pair.
//! * Integration (dt 0.1, damping 0.25, mass 1, no max speed): `pos += vel * dt`, then
//!   `vel = vel * 0.75`, then `vel += force * dt` (the new position uses the old velocity).
//! * Reward of agent `i`: `global * 0.5 + local_i * 0.5`, where `global` is minus the sum over
//!   landmarks of the distance of the closest agent and `local_i` is minus the number of
//!   other agents within distance `< 0.3` of agent `i`, both after the physics step.
//! * Observation (18): `[vel, pos, landmark_j - pos (3x2), other_k - pos (2x2), comm (2x2)]`;
//!   agents are silent, so the comm slots are zeros. mpe2 returns observations as float32;
//!   they are rounded through `f32` here too. The global state (54) is what mpe2's
//!   `state()` returns: every agent's (float32) observation, concatenated in agent order.
//! * Truncation after 25 steps, never termination (`terminate_on_success=False`).
//!
//! mpe2 clips out-of-range continuous actions (with a warning); here they are an error,
//! as are all invalid actions (see [`validate_actions`]).
use super::{Action, ActionSpace, AgentSpec, EnvError, EnvSpec, MultiAgentEnv, Step, validate_actions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Number of agents (and of landmarks).
pub const N_AGENTS: usize = 3;
pub const N_LANDMARKS: usize = 3;
/// Episode length (`max_cycles`).
pub const MAX_CYCLES: usize = 25;
/// Weight of the local (collision) reward; the global reward gets `1 - LOCAL_RATIO`.
pub const LOCAL_RATIO: f64 = 0.5;
/// Per-agent observation width.
pub const OBS_DIM: usize = 4 + 2 * N_LANDMARKS + 2 * (N_AGENTS - 1) + DIM_C * (N_AGENTS - 1);
/// Width of the continuous action, and number of discrete actions.
pub const ACTION_DIM: usize = 5;

const DIM_C: usize = 2;
const DT: f64 = 0.1;
const DAMPING: f64 = 0.25;
const CONTACT_FORCE: f64 = 1e2;
const CONTACT_MARGIN: f64 = 1e-3;
const AGENT_SIZE: f64 = 0.15;
const MASS: f64 = 1.0;
const SENSITIVITY: f64 = 5.0;

/// The physical state of a Spread world (agent velocities and positions, landmark
/// positions); enough to replay an episode from its start.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct SpreadState {
    pub agent_pos: Vec<[f64; 2]>,
    pub agent_vel: Vec<[f64; 2]>,
    pub landmark_pos: Vec<[f64; 2]>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    NotReset,
    Running,
    Done,
}

/// MPE `simple_spread_v4` (3 agents), continuous or discrete actions.
pub struct Spread {
    spec: EnvSpec,
    agent_pos: [[f64; 2]; N_AGENTS],
    agent_vel: [[f64; 2]; N_AGENTS],
    landmark_pos: [[f64; 2]; N_LANDMARKS],
    steps: usize,
    phase: Phase,
}

impl Spread {
    /// `continuous`: 5-dim actions in `[0, 1]` (id `mpe-spread`); otherwise 5 discrete
    /// actions (id `mpe-spread-discrete`).
    pub fn new(continuous: bool) -> Spread {
        let action = if continuous {
            ActionSpace::Continuous { dim: ACTION_DIM, low: 0.0, high: 1.0 }
        } else {
            ActionSpace::Discrete { n: ACTION_DIM }
        };
        let spec = EnvSpec {
            id: if continuous { "mpe-spread" } else { "mpe-spread-discrete" }.into(),
            partition: (0..N_AGENTS).map(|i| format!("agent_{i}")).collect(),
            agents: vec![AgentSpec { obs_dim: OBS_DIM, action }; N_AGENTS],
            state_dim: OBS_DIM * N_AGENTS,
            max_episode_steps: MAX_CYCLES,
        };
        Spread {
            spec,
            agent_pos: [[0.0; 2]; N_AGENTS],
            agent_vel: [[0.0; 2]; N_AGENTS],
            landmark_pos: [[0.0; 2]; N_LANDMARKS],
            steps: 0,
            phase: Phase::NotReset,
        }
    }

    pub fn is_continuous(&self) -> bool {
        !self.spec.is_discrete()
    }

    /// Steps taken in the current episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The current physical state.
    pub fn world_state(&self) -> SpreadState {
        SpreadState {
            agent_pos: self.agent_pos.to_vec(),
            agent_vel: self.agent_vel.to_vec(),
            landmark_pos: self.landmark_pos.to_vec(),
        }
    }

    /// Puts the env at step 0 of an episode starting from `s`, as if just reset.
    ///
    /// Rejects wrong counts, non-finite values and two agents at the same position
    /// (mpe2's contact force divides by their distance and would give NaN).
    pub fn set_state(&mut self, s: &SpreadState) -> Result<(), EnvError> {
        let invalid = |reason: String| EnvError::InvalidState { env: self.spec.id.clone(), reason };
        for (name, v, n) in [
            ("agent_pos", &s.agent_pos, N_AGENTS),
            ("agent_vel", &s.agent_vel, N_AGENTS),
            ("landmark_pos", &s.landmark_pos, N_LANDMARKS),
        ] {
            if v.len() != n {
                return Err(invalid(format!("{name} has {} entries, expected {n}", v.len())));
            }
            for (i, p) in v.iter().enumerate() {
                if let Some(x) = p.iter().find(|x| !x.is_finite()) {
                    return Err(invalid(format!("{name}[{i}] has a non-finite value {x}")));
                }
            }
        }
        for a in 0..N_AGENTS {
            for b in a + 1..N_AGENTS {
                if s.agent_pos[a] == s.agent_pos[b] {
                    return Err(invalid(format!("agents {a} and {b} are at the same position")));
                }
            }
        }
        self.agent_pos.copy_from_slice(&s.agent_pos);
        self.agent_vel.copy_from_slice(&s.agent_vel);
        self.landmark_pos.copy_from_slice(&s.landmark_pos);
        self.steps = 0;
        self.phase = Phase::Running;
        Ok(())
    }

    /// mpe2 `Scenario.observation`, rounded to float32 as mpe2's `observe` does.
    fn observation(&self, i: usize) -> Vec<f64> {
        let pos = self.agent_pos[i];
        let mut obs = Vec::with_capacity(OBS_DIM);
        obs.extend_from_slice(&self.agent_vel[i]);
        obs.extend_from_slice(&pos);
        for lm in &self.landmark_pos {
            obs.extend_from_slice(&[lm[0] - pos[0], lm[1] - pos[1]]);
        }
        for (j, other) in self.agent_pos.iter().enumerate() {
            if j != i {
                obs.extend_from_slice(&[other[0] - pos[0], other[1] - pos[1]]);
            }
        }
        // Silent agents: their communication state is always zeros.
        obs.resize(OBS_DIM, 0.0);
        obs.iter().map(|&x| x as f32 as f64).collect()
    }

    /// The physical control force of one (validated) action: mpe2 `_set_action`.
    fn action_force(action: &Action) -> [f64; 2] {
        let mut u = [0.0f64; 2];
        match action {
            Action::Continuous(a) => {
                u[0] += a[2] - a[1];
                u[1] += a[4] - a[3];
            }
            Action::Discrete(a) => match a {
                1 => u[0] = -1.0,
                2 => u[0] = 1.0,
                3 => u[1] = -1.0,
                4 => u[1] = 1.0,
                _ => {}
            },
        }
        [u[0] * SENSITIVITY, u[1] * SENSITIVITY]
    }

    /// mpe2 `World.step` for this scenario.
    fn world_step(&mut self, actions: &[Action]) {
        let mut force: [[f64; 2]; N_AGENTS] = [[0.0; 2]; N_AGENTS];
        for (f, action) in force.iter_mut().zip(actions) {
            let u = Self::action_force(action);
            // `agent.action.u + noise` with no noise configured (noise = 0.0)
            *f = [u[0] + 0.0, u[1] + 0.0];
        }
        // apply_environment_force: every pair a < b of colliding entities (agents only).
        for a in 0..N_AGENTS {
            for b in a + 1..N_AGENTS {
                let f = collision_force(self.agent_pos[a], self.agent_pos[b]);
                force[a] = [f[0] + force[a][0], f[1] + force[a][1]];
                force[b] = [-f[0] + force[b][0], -f[1] + force[b][1]];
            }
        }
        // integrate_state
        for ((p, v), f) in self.agent_pos.iter_mut().zip(&mut self.agent_vel).zip(&force) {
            for d in 0..2 {
                p[d] += v[d] * DT;
                v[d] *= 1.0 - DAMPING;
                v[d] += (f[d] / MASS) * DT;
            }
        }
    }

    /// mpe2 `Scenario.global_reward`.
    fn global_reward(&self) -> f64 {
        let mut rew = 0.0;
        for lm in &self.landmark_pos {
            let mut min = f64::INFINITY;
            for a in &self.agent_pos {
                let d = dist(*a, *lm);
                if d < min {
                    min = d;
                }
            }
            rew -= min;
        }
        rew
    }

    /// mpe2 `Scenario.reward` (the local term): minus the number of colliding others.
    fn local_reward(&self, i: usize) -> f64 {
        let mut rew = 0.0;
        for (j, a) in self.agent_pos.iter().enumerate() {
            if j != i && dist(*a, self.agent_pos[i]) < AGENT_SIZE + AGENT_SIZE {
                rew -= 1.0;
            }
        }
        rew
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1]];
    (d[0] * d[0] + d[1] * d[1]).sqrt()
}

/// `numpy.logaddexp(0, y)`, with numpy's branches (`npy_logaddexp`).
fn logaddexp0(y: f64) -> f64 {
    let x = 0.0f64;
    if x == y {
        return x + std::f64::consts::LN_2;
    }
    let tmp = x - y;
    if tmp > 0.0 {
        x + (-tmp).exp().ln_1p()
    } else if tmp <= 0.0 {
        y + tmp.exp().ln_1p()
    } else {
        tmp
    }
}

/// mpe2 `World.get_collision_force` between two agents: the force on `a` (`b` gets
/// its negative).
fn collision_force(pa: [f64; 2], pb: [f64; 2]) -> [f64; 2] {
    let delta = [pa[0] - pb[0], pa[1] - pb[1]];
    let dist = (delta[0] * delta[0] + delta[1] * delta[1]).sqrt();
    let dist_min = AGENT_SIZE + AGENT_SIZE;
    let k = CONTACT_MARGIN;
    let penetration = logaddexp0(-(dist - dist_min) / k) * k;
    [CONTACT_FORCE * delta[0] / dist * penetration, CONTACT_FORCE * delta[1] / dist * penetration]
}

impl MultiAgentEnv for Spread {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// mpe2 `reset_world`: agent positions, then landmark positions, uniform in
    /// `[-1, 1)` per coordinate; velocities zero.
    fn reset(&mut self, seed: u64) -> Vec<Vec<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut draw = || [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let agent_pos: [[f64; 2]; N_AGENTS] = std::array::from_fn(|_| draw());
        let landmark_pos: [[f64; 2]; N_LANDMARKS] = std::array::from_fn(|_| draw());
        self.agent_pos = agent_pos;
        self.agent_vel = [[0.0; 2]; N_AGENTS];
        self.landmark_pos = landmark_pos;
        self.steps = 0;
        self.phase = Phase::Running;
        self.observations()
    }

    fn step(&mut self, actions: &[Action]) -> Result<Step, EnvError> {
        if self.phase != Phase::Running {
            return Err(EnvError::NotReset { env: self.spec.id.clone() });
        }
        validate_actions(&self.spec, actions, |i| self.legal_actions(i))?;
        self.world_step(actions);
        let global = self.global_reward();
        let rewards = (0..N_AGENTS)
            .map(|i| global * (1.0 - LOCAL_RATIO) + self.local_reward(i) * LOCAL_RATIO)
            .collect();
        self.steps += 1;
        let truncated = self.steps >= MAX_CYCLES;
        if truncated {
            self.phase = Phase::Done;
        }
        Ok(Step { obs: self.observations(), rewards, terminated: false, truncated })
    }

    fn state(&self) -> Vec<f64> {
        (0..N_AGENTS).flat_map(|i| self.observation(i)).collect()
    }

    fn observations(&self) -> Vec<Vec<f64>> {
        (0..N_AGENTS).map(|i| self.observation(i)).collect()
    }

    /// Every discrete action is always legal.
    fn legal_actions(&self, _agent: usize) -> Option<Vec<bool>> {
        if self.is_continuous() { None } else { Some(vec![true; ACTION_DIM]) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cont(a: [f64; 5]) -> Action {
        Action::Continuous(a.to_vec())
    }

    fn zeros() -> Vec<Action> {
        vec![cont([0.0; 5]); N_AGENTS]
    }

    fn state() -> SpreadState {
        SpreadState {
            agent_pos: vec![[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]],
            agent_vel: vec![[0.0; 2]; 3],
            landmark_pos: vec![[1.0, 1.0], [-1.0, 0.0], [0.0, -1.0]],
        }
    }

    #[test]
    fn spec_shapes() {
        let env = Spread::new(true);
        let spec = env.spec();
        assert_eq!(spec.id, "mpe-spread");
        assert_eq!(spec.partition, ["agent_0", "agent_1", "agent_2"]);
        assert_eq!(spec.n_agents(), 3);
        assert_eq!(spec.state_dim, 54);
        assert_eq!(spec.max_episode_steps, 25);
        assert!(spec.agents.iter().all(|a| a.obs_dim == 18));
        assert!(!spec.is_discrete());
        let d = Spread::new(false);
        assert_eq!(d.spec().id, "mpe-spread-discrete");
        assert!(d.spec().is_discrete());
        assert_eq!(d.spec().max_action_width(), 5);
    }

    #[test]
    fn invalid_actions_are_errors() {
        let mut env = Spread::new(true);
        env.reset(0);
        let before = env.world_state();
        let id = "mpe-spread".to_string();
        assert_eq!(
            env.step(&zeros()[..2]),
            Err(EnvError::AgentCount { env: id.clone(), expected: 3, got: 2 })
        );
        let mut a = zeros();
        a[1] = Action::Continuous(vec![0.0; 4]);
        assert_eq!(
            env.step(&a),
            Err(EnvError::ActionLength { env: id.clone(), agent: 1, expected: 5, got: 4 })
        );
        let mut a = zeros();
        a[2] = cont([0.0, 0.0, f64::NAN, 0.0, 0.0]);
        assert!(matches!(
            env.step(&a),
            Err(EnvError::NonFinite { agent: 2, index: 2, value, .. }) if value.is_nan()
        ));
        let mut a = zeros();
        a[0] = cont([0.0, 0.0, 0.0, 1.5, 0.0]);
        assert_eq!(
            env.step(&a),
            Err(EnvError::OutOfRange {
                env: id.clone(),
                agent: 0,
                index: 3,
                value: 1.5,
                low: 0.0,
                high: 1.0
            })
        );
        let mut a = zeros();
        a[0] = cont([-1e-9, 0.0, 0.0, 0.0, 0.0]);
        assert!(matches!(env.step(&a), Err(EnvError::OutOfRange { agent: 0, index: 0, .. })));
        let mut a = zeros();
        a[1] = Action::Discrete(1);
        assert_eq!(env.step(&a), Err(EnvError::NotContinuous { env: id, agent: 1, got: 1 }));
        // Rejected steps change nothing.
        assert_eq!(env.world_state(), before);
        assert_eq!(env.steps(), 0);

        let mut d = Spread::new(false);
        d.reset(0);
        let id = "mpe-spread-discrete".to_string();
        let a = vec![Action::Discrete(0), Action::Discrete(5), Action::Discrete(0)];
        assert_eq!(d.step(&a), Err(EnvError::DiscreteRange { env: id.clone(), agent: 1, action: 5, n: 5 }));
        let a = vec![Action::Discrete(0), Action::Discrete(0), cont([0.0; 5])];
        assert_eq!(d.step(&a), Err(EnvError::NotDiscrete { env: id, agent: 2 }));
    }

    #[test]
    fn step_before_reset_and_after_truncation() {
        let mut env = Spread::new(true);
        assert!(matches!(env.step(&zeros()), Err(EnvError::NotReset { .. })));
        env.reset(3);
        for t in 1..=MAX_CYCLES {
            let s = env.step(&zeros()).unwrap();
            assert!(!s.terminated);
            assert_eq!(s.truncated, t == MAX_CYCLES, "step {t}");
        }
        assert!(matches!(env.step(&zeros()), Err(EnvError::NotReset { .. })));
        env.reset(4);
        assert!(env.step(&zeros()).is_ok());
    }

    #[test]
    fn discrete_mask_is_all_true() {
        let mut d = Spread::new(false);
        d.reset(1);
        for i in 0..N_AGENTS {
            assert_eq!(d.legal_actions(i), Some(vec![true; 5]));
        }
        let c = Spread::new(true);
        assert_eq!(c.legal_actions(0), None);
        // every action is accepted
        for a in 0..5 {
            assert!(d.step(&vec![Action::Discrete(a); 3]).is_ok());
        }
    }

    #[test]
    fn reset_is_seeded_and_in_range() {
        let mut env = Spread::new(true);
        let o1 = env.reset(7);
        let s1 = env.world_state();
        let o2 = env.reset(7);
        assert_eq!(o1, o2);
        assert_eq!(s1, env.world_state());
        env.reset(8);
        assert_ne!(s1, env.world_state());
        for seed in 0..50 {
            env.reset(seed);
            let s = env.world_state();
            assert!(s.agent_vel.iter().all(|v| *v == [0.0, 0.0]));
            for p in s.agent_pos.iter().chain(&s.landmark_pos) {
                assert!(p.iter().all(|x| (-1.0..1.0).contains(x)));
            }
        }
    }

    #[test]
    fn observation_layout_and_state() {
        let mut env = Spread::new(true);
        let mut s = state();
        s.agent_vel[1] = [0.25, -0.5];
        env.set_state(&s).unwrap();
        let obs = env.observations();
        assert_eq!(
            obs[1],
            vec![
                0.25, -0.5, 0.5, 0.0, 0.5, 1.0, -1.5, 0.0, -0.5, -1.0, -0.5, 0.0, -0.5, 0.5, 0.0, 0.0, 0.0,
                0.0
            ]
        );
        assert_eq!(env.state(), obs.concat());
    }

    #[test]
    fn physics_and_rewards_by_hand() {
        let mut env = Spread::new(false);
        // Far apart agents: no contact force to speak of, no collisions.
        env.set_state(&state()).unwrap();
        let s = env.step(&[Action::Discrete(2), Action::Discrete(0), Action::Discrete(4)]).unwrap();
        let w = env.world_state();
        // pos uses the old (zero) velocity; vel = 0 * 0.75 + 5 * 0.1.
        assert_eq!(w.agent_pos[0], [0.0, 0.0]);
        assert!((w.agent_vel[0][0] - 0.5).abs() < 1e-12 && w.agent_vel[0][1].abs() < 1e-12);
        assert!((w.agent_vel[2][1] - 0.5).abs() < 1e-12);
        // landmark (1, 1) is closest to agents 1 and 2 (sqrt(1.25)); the others to agent 0 (1).
        let global = -(1.25f64.sqrt() + 1.0 + 1.0);
        for r in &s.rewards {
            assert!((r - 0.5 * global).abs() < 1e-12);
        }
        // Two overlapping agents: each is penalised once, and they are pushed apart.
        let mut st = state();
        st.agent_pos[1] = [0.1, 0.0];
        env.set_state(&st).unwrap();
        let s = env.step(&vec![Action::Discrete(0); 3]).unwrap();
        assert!((s.rewards[0] - s.rewards[2] + 0.5).abs() < 1e-12);
        assert!((s.rewards[1] - s.rewards[2] + 0.5).abs() < 1e-12);
        let w = env.world_state();
        assert!(w.agent_vel[0][0] < 0.0 && w.agent_vel[1][0] > 0.0);
        assert!((w.agent_vel[0][0] + w.agent_vel[1][0]).abs() < 1e-12);
    }

    #[test]
    fn set_state_rejects_bad_input() {
        let mut env = Spread::new(true);
        let bad = |f: &dyn Fn(&mut SpreadState)| {
            let mut s = state();
            f(&mut s);
            s
        };
        for s in [
            bad(&|s| {
                s.agent_pos.pop();
            }),
            bad(&|s| s.agent_vel.push([0.0; 2])),
            bad(&|s| s.landmark_pos.clear()),
            bad(&|s| s.agent_pos[1][0] = f64::NAN),
            bad(&|s| s.agent_vel[2][1] = f64::INFINITY),
            bad(&|s| s.landmark_pos[0][1] = f64::NEG_INFINITY),
            bad(&|s| s.agent_pos[2] = s.agent_pos[0]),
        ] {
            assert!(matches!(env.set_state(&s), Err(EnvError::InvalidState { .. })), "accepted {s:?}");
        }
        // A rejected state leaves the env not reset.
        assert!(matches!(env.step(&zeros()), Err(EnvError::NotReset { .. })));
        env.set_state(&state()).unwrap();
        assert_eq!(env.world_state(), state());
        assert_eq!(env.steps(), 0);
        assert!(env.step(&zeros()).is_ok());
    }

    #[test]
    fn logaddexp_matches_numpy_branches() {
        assert_eq!(logaddexp0(0.0), std::f64::consts::LN_2);
        assert_eq!(logaddexp0(-1000.0), 0.0);
        assert_eq!(logaddexp0(1000.0), 1000.0);
        assert!((logaddexp0(1.0) - (1.0 + (-1f64).exp().ln_1p())).abs() < 1e-15);
        assert!((logaddexp0(-1.0) - (-1f64).exp().ln_1p()).abs() < 1e-15);
    }
}
