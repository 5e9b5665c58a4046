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
    let _ = opts;
    match id {
        "mpe-spread" => return Ok(Box::new(super::mpe::Spread::new(true))),
        "mpe-spread-discrete" => return Ok(Box::new(super::mpe::Spread::new(false))),
        _ => {}
    }
    bail!("unknown environment id '{id}'; known ids: {}", ENV_IDS.join(", "))
}
