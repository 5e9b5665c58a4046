//! Multi-agent environments behind one trait, in the spirit of PettingZoo's parallel API.
//!
//! Every environment validates what it is given: a wrong number of agents, a wrong
//! action length, a non-finite or out-of-range action is an [`EnvError`], never a
//! silent clip or a panic.
pub mod didactic;
pub mod mamujoco;
pub mod mpe;
pub mod registry;
pub mod replay;

pub use registry::{EnvOptions, make_env};

use thiserror::Error;

/// The action space of one agent.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ActionSpace {
    /// A box `[low, high]^dim`.
    Continuous { dim: usize, low: f64, high: f64 },
    /// One of `n` actions; which are legal at a step is given by
    /// [`MultiAgentEnv::legal_actions`].
    Discrete { n: usize },
}

impl ActionSpace {
    /// Width of the action in a dataset row: `dim` for boxes, `n` (one-hot) for discrete.
    pub fn width(&self) -> usize {
        match self {
            ActionSpace::Continuous { dim, .. } => *dim,
            ActionSpace::Discrete { n } => *n,
        }
    }
    pub fn is_discrete(&self) -> bool {
        matches!(self, ActionSpace::Discrete { .. })
    }
}

/// What one agent sees and does.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AgentSpec {
    pub obs_dim: usize,
    pub action: ActionSpace,
}

/// Static description of an environment instance.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvSpec {
    /// Registry id, e.g. `halfcheetah-6x1`.
    pub id: String,
    /// Human-readable agent partition (which joints / entities each agent owns).
    pub partition: Vec<String>,
    pub agents: Vec<AgentSpec>,
    pub state_dim: usize,
    /// Episodes are truncated after this many steps.
    pub max_episode_steps: usize,
}

impl EnvSpec {
    pub fn n_agents(&self) -> usize {
        self.agents.len()
    }
    pub fn is_discrete(&self) -> bool {
        self.agents.iter().any(|a| a.action.is_discrete())
    }
    pub fn max_obs_dim(&self) -> usize {
        self.agents.iter().map(|a| a.obs_dim).max().unwrap_or(0)
    }
    pub fn max_action_width(&self) -> usize {
        self.agents.iter().map(|a| a.action.width()).max().unwrap_or(0)
    }
}

/// One agent's action.
#[derive(Clone, Debug, PartialEq)]
pub enum Action {
    Continuous(Vec<f64>),
    Discrete(usize),
}

/// What `step` returns: the parallel-API tuple (infos left out).
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub obs: Vec<Vec<f64>>,
    pub rewards: Vec<f64>,
    pub terminated: bool,
    pub truncated: bool,
}

#[derive(Debug, Error, PartialEq)]
pub enum EnvError {
    #[error("{env}: expected actions for {expected} agents, got {got}")]
    AgentCount { env: String, expected: usize, got: usize },
    #[error("{env}: agent {agent} action has length {got}, expected {expected}")]
    ActionLength { env: String, agent: usize, expected: usize, got: usize },
    #[error("{env}: agent {agent} action[{index}] = {value} is not finite")]
    NonFinite { env: String, agent: usize, index: usize, value: f64 },
    #[error("{env}: agent {agent} action[{index}] = {value} is outside [{low}, {high}]")]
    OutOfRange { env: String, agent: usize, index: usize, value: f64, low: f64, high: f64 },
    #[error("{env}: agent {agent} got a discrete action {got} but its action space is continuous")]
    NotContinuous { env: String, agent: usize, got: usize },
    #[error("{env}: agent {agent} got a continuous action but its action space is discrete")]
    NotDiscrete { env: String, agent: usize },
    #[error("{env}: agent {agent} action {action} is not among its {n} actions")]
    DiscreteRange { env: String, agent: usize, action: usize, n: usize },
    #[error("{env}: agent {agent} action {action} is not legal at this step")]
    Illegal { env: String, agent: usize, action: usize },
    #[error("{env}: step() called before reset()")]
    NotReset { env: String },
    #[error("{env}: invalid state: {reason}")]
    InvalidState { env: String, reason: String },
}

/// A cooperative multi-agent environment with simultaneous moves.
pub trait MultiAgentEnv: Send {
    fn spec(&self) -> &EnvSpec;
    /// Starts a new episode; the same seed gives the same initial state.
    fn reset(&mut self, seed: u64) -> Vec<Vec<f64>>;
    /// Advances one step with every agent's action.
    fn step(&mut self, actions: &[Action]) -> Result<Step, EnvError>;
    /// The global state (what a centralized critic may see).
    fn state(&self) -> Vec<f64>;
    /// Current observation of every agent.
    fn observations(&self) -> Vec<Vec<f64>>;
    /// Legal-action mask of `agent` for discrete spaces; `None` for continuous ones.
    fn legal_actions(&self, _agent: usize) -> Option<Vec<bool>> {
        None
    }
}

/// Checks `actions` against `spec` (count, kind, length, finiteness, bounds,
/// legality); shared by every environment so that they all reject the same things
/// with the same words.
pub fn validate_actions(
    spec: &EnvSpec,
    actions: &[Action],
    legal: impl Fn(usize) -> Option<Vec<bool>>,
) -> Result<(), EnvError> {
    let env = || spec.id.clone();
    if actions.len() != spec.n_agents() {
        return Err(EnvError::AgentCount { env: env(), expected: spec.n_agents(), got: actions.len() });
    }
    for (agent, (action, agent_spec)) in actions.iter().zip(&spec.agents).enumerate() {
        match (&agent_spec.action, action) {
            (ActionSpace::Continuous { dim, low, high }, Action::Continuous(a)) => {
                if a.len() != *dim {
                    return Err(EnvError::ActionLength { env: env(), agent, expected: *dim, got: a.len() });
                }
                for (index, &value) in a.iter().enumerate() {
                    if !value.is_finite() {
                        return Err(EnvError::NonFinite { env: env(), agent, index, value });
                    }
                    if value < *low || value > *high {
                        return Err(EnvError::OutOfRange {
                            env: env(),
                            agent,
                            index,
                            value,
                            low: *low,
                            high: *high,
                        });
                    }
                }
            }
            (ActionSpace::Continuous { .. }, Action::Discrete(got)) => {
                return Err(EnvError::NotContinuous { env: env(), agent, got: *got });
            }
            (ActionSpace::Discrete { .. }, Action::Continuous(_)) => {
                return Err(EnvError::NotDiscrete { env: env(), agent });
            }
            (ActionSpace::Discrete { n }, Action::Discrete(a)) => {
                if a >= n {
                    return Err(EnvError::DiscreteRange { env: env(), agent, action: *a, n: *n });
                }
                if let Some(mask) = legal(agent)
                    && !mask[*a]
                {
                    return Err(EnvError::Illegal { env: env(), agent, action: *a });
                }
            }
        }
    }
    Ok(())
}

/// A behaviour policy that writes datasets: uniform random actions for any env, or
/// the scripted generators that come with the didactic games.
pub trait BehaviourPolicy {
    /// One line for the dataset's provenance metadata.
    fn describe(&self) -> String;
    /// The joint action for the env's current step.
    fn act(&mut self, env: &dyn MultiAgentEnv, rng: &mut rand_chacha::ChaCha8Rng) -> Vec<Action>;
}

/// Uniform random actions over each agent's (legal) action space.
pub struct RandomPolicy;

impl BehaviourPolicy for RandomPolicy {
    fn describe(&self) -> String {
        "random: uniform over each agent's action space (legal actions only)".into()
    }
    fn act(&mut self, env: &dyn MultiAgentEnv, rng: &mut rand_chacha::ChaCha8Rng) -> Vec<Action> {
        use rand::Rng;
        env.spec()
            .agents
            .iter()
            .enumerate()
            .map(|(i, agent)| match agent.action {
                ActionSpace::Continuous { dim, low, high } => {
                    Action::Continuous((0..dim).map(|_| rng.random_range(low..=high)).collect())
                }
                ActionSpace::Discrete { n } => {
                    let legal: Vec<usize> = match env.legal_actions(i) {
                        Some(mask) => (0..n).filter(|&a| mask[a]).collect(),
                        None => (0..n).collect(),
                    };
                    Action::Discrete(legal[rng.random_range(0..legal.len())])
                }
            })
            .collect()
    }
}
