//! Environment ids and construction: the one place that maps an id such as
//! `halfcheetah-6x1` to an environment.
use super::MultiAgentEnv;
use anyhow::{Result, bail};

/// Options that change an environment's shape.
#[derive(Clone, Debug)]
pub struct EnvOptions {
    /// MA-MuJoCo: how many graph hops of neighbouring joints an agent observes.
    pub agent_obsk: usize,
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions { agent_obsk: 1 }
    }
}

/// Every id `make_env` accepts (landmark takes any agent count, e.g. `landmark-40`).
pub const ENV_IDS: &[&str] =
    &["halfcheetah-6x1", "hopper-3x1", "ant-2x4", "mpe-spread", "mpe-spread-discrete"];

pub fn make_env(id: &str, opts: &EnvOptions) -> Result<Box<dyn MultiAgentEnv>> {
    let robot = id.split('-').next().unwrap_or("");
    Ok(match id {
        "mpe-spread" => Box::new(super::mpe::Spread::new(true)),
        "mpe-spread-discrete" => Box::new(super::mpe::Spread::new(false)),
        _ if ["halfcheetah", "hopper", "ant"].contains(&robot) => {
            Box::new(super::mamujoco::MaMuJoCo::new(id, opts.agent_obsk)?)
        }
        _ => bail!("unknown environment id '{id}'; known ids: {}", ENV_IDS.join(", ")),
    })
}

/// The behaviour policy named `name` for `env_id`: `random` works for every env.
pub fn behaviour_policy(env_id: &str, name: &str) -> Result<Box<dyn super::BehaviourPolicy>> {
    match name {
        "random" => Ok(Box::new(super::RandomPolicy)),
        _ => bail!(
            "unknown behaviour policy '{name}' for {env_id}; valid: random (policies from checkpoints \
             come with the trained algorithms)"
        ),
    }
}

/// What `macflow env list` prints: each id with its agents and dimensions.
pub fn describe_all() -> String {
    let mut out = String::new();
    for id in ENV_IDS {
        match make_env(id, &EnvOptions::default()) {
            Ok(env) => {
                let spec = env.spec();
                let obs: Vec<usize> = spec.agents.iter().map(|a| a.obs_dim).collect();
                let act: Vec<usize> = spec.agents.iter().map(|a| a.action.width()).collect();
                out.push_str(&format!(
                    "{id:<22} agents {}  obs {:?}  actions {:?}{}  state {}  max steps {}\n",
                    spec.n_agents(),
                    obs,
                    act,
                    if spec.is_discrete() { " (discrete)" } else { "" },
                    spec.state_dim,
                    spec.max_episode_steps
                ));
            }
            Err(e) => out.push_str(&format!("{id:<22} unavailable: {e}\n")),
        }
    }
    out
}
