//! Policy evaluation: decentralized rollouts of an [`Algorithm`] in an environment.
use crate::algo::Algorithm;
use crate::data::mean_std;
use crate::env::MultiAgentEnv;
use anyhow::{Context, Result, ensure};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EvalResult {
    pub episodes: usize,
    /// Episode return: sum over steps of the mean reward over agents (as in datasets).
    pub mean_return: f64,
    pub std_return: f64,
    pub returns: Vec<f64>,
}

/// Runs `episodes` episodes; episode `e` resets with a seed drawn from `seed`, so the
/// same (policy, seed) gives the same returns.
pub fn evaluate(
    algo: &dyn Algorithm,
    env: &mut dyn MultiAgentEnv,
    episodes: usize,
    seed: u64,
) -> Result<EvalResult> {
    ensure!(episodes > 0, "evaluation needs at least one episode");
    ensure!(
        algo.spec() == env.spec(),
        "the policy was built for {} but the env is {}",
        algo.spec().id,
        env.spec().id
    );
    let mut seeds = ChaCha8Rng::seed_from_u64(seed);
    let mut noise = ChaCha8Rng::seed_from_u64(seed ^ 0xA5A5_5A5A_F00D_BEEF);
    let n = env.spec().n_agents();
    let mut returns = Vec::with_capacity(episodes);
    for e in 0..episodes {
        let mut obs = env.reset(seeds.random());
        let mut ret = 0.0;
        loop {
            let legal: Vec<Option<Vec<bool>>> = (0..n).map(|i| env.legal_actions(i)).collect();
            let actions = algo.act_all(&obs, &legal, &mut noise)?;
            let step = env.step(&actions).with_context(|| format!("evaluation episode {e}"))?;
            ret += step.rewards.iter().sum::<f64>() / n as f64;
            if step.terminated || step.truncated {
                break;
            }
            obs = step.obs;
        }
        returns.push(ret);
    }
    let (mean_return, std_return) = mean_std(&returns);
    Ok(EvalResult { episodes, mean_return, std_return, returns })
}
