//! Environment ids and construction: the one place that maps an id such as
//! `halfcheetah-6x1` to an environment.
use super::{BehaviourPolicy, MultiAgentEnv, RandomPolicy, didactic};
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

/// Every id `make_env` accepts (landmark takes any agent count from 3 to 40, e.g. `landmark-40`).
pub const ENV_IDS: &[&str] = &[
    "halfcheetah-6x1",
    "hopper-3x1",
    "ant-2x4",
    "mpe-spread",
    "mpe-spread-discrete",
    "landmark-3",
    "pure-coordination",
    "payoff",
    "xor",
];

pub fn make_env(id: &str, opts: &EnvOptions) -> Result<Box<dyn MultiAgentEnv>> {
    if let Some(env) = didactic::make(id)? {
        return Ok(env);
    }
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

/// The behaviour policy `name` for writing datasets of env `env_id`: `random`
/// ([`RandomPolicy`]) for every env; `expert` (`landmark-<N>`), `biased`
/// (pure-coordination), `zeta=<value in [0,1]>` (payoff) and `modes` (xor) for the
/// didactic generators.
pub fn behaviour_policy(env_id: &str, name: &str) -> Result<Box<dyn BehaviourPolicy>> {
    if let Some(policy) = didactic::behaviour_policy(env_id, name)? {
        return Ok(policy);
    }
    make_env(env_id, &EnvOptions::default())?;
    match name {
        "random" => Ok(Box::new(RandomPolicy)),
        _ => bail!(
            "unknown behaviour policy '{name}' for env '{env_id}'; valid names: random (or the path of an existing checkpoint)"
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn didactic_ids_are_registered() {
        for id in ["landmark-3", "landmark-17", "landmark-40", "pure-coordination", "payoff", "xor"] {
            assert_eq!(make_env(id, &EnvOptions::default()).unwrap().spec().id, id);
        }
        for id in ["landmark-2", "landmark-41", "landmark-abc", "nope"] {
            assert!(make_env(id, &EnvOptions::default()).is_err(), "{id}");
        }
    }

    #[test]
    fn behaviour_policies_by_name() {
        assert!(behaviour_policy("landmark-7", "expert").unwrap().describe().starts_with("expert"));
        assert!(behaviour_policy("payoff", "zeta=0.5").unwrap().describe().starts_with("zeta=0.5"));
        assert!(behaviour_policy("halfcheetah-6x1", "random").unwrap().describe().starts_with("random"));
        let err = behaviour_policy("payoff", "biased").err().unwrap().to_string();
        assert!(err.contains("valid names: random, zeta=<value in [0,1]>"), "{err}");
        let err = behaviour_policy("hopper-3x1", "expert").err().unwrap().to_string();
        assert!(err.contains("valid names: random"), "{err}");
        assert!(behaviour_policy("nope", "random").is_err());
    }
}
