//! Rolls a behaviour policy out in an environment and records a [`Dataset`].
use super::{Dataset, DatasetMeta, FORMAT_VERSION, mean_std};
use crate::env::{Action, ActionSpace, BehaviourPolicy, MultiAgentEnv};
use anyhow::{Context, Result, bail};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Collects `episodes` episodes. Episode `e` resets the env with a seed drawn from
/// `seed`, and the policy draws from its own stream, so a (policy, seed) pair gives
/// the same file on one machine.
pub fn collect(
    env: &mut dyn MultiAgentEnv,
    policy: &mut dyn BehaviourPolicy,
    episodes: usize,
    seed: u64,
    agent_obsk: usize,
    mut on_episode: impl FnMut(usize, f64),
) -> Result<Dataset> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let spec = env.spec().clone();
    let (n, o, a, s) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width(), spec.state_dim);
    let k = if spec.is_discrete() { a } else { 0 };
    let mut seeds = ChaCha8Rng::seed_from_u64(seed);
    let mut policy_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9E37_79B9_7F4A_7C15);
    let (mut observations, mut actions, mut rewards, mut states) = (vec![], vec![], vec![], vec![]);
    let (mut terminals, mut truncations, mut legal) = (vec![], vec![], vec![]);
    let mut returns = Vec::with_capacity(episodes);
    for e in 0..episodes {
        let mut obs = env.reset(seeds.random());
        let mut ret = 0.0;
        loop {
            states.extend(env.state().iter().map(|&x| x as f32));
            for (i, oi) in obs.iter().enumerate() {
                observations.extend(oi.iter().map(|&x| x as f32));
                observations.extend(std::iter::repeat_n(0.0f32, o - oi.len()));
                if k > 0 {
                    let mask = env.legal_actions(i).unwrap_or_else(|| vec![true; k]);
                    legal.extend(mask.iter().map(|&m| m as u8));
                    legal.extend(std::iter::repeat_n(0u8, k - mask.len()));
                }
            }
            let joint = policy.act(env, &mut policy_rng);
            for (act, agent) in joint.iter().zip(&spec.agents) {
                match (act, &agent.action) {
                    (Action::Continuous(v), _) => {
                        actions.extend(v.iter().map(|&x| x as f32));
                        actions.extend(std::iter::repeat_n(0.0f32, a - v.len()));
                    }
                    (Action::Discrete(i), ActionSpace::Discrete { .. }) => {
                        actions.extend((0..a).map(|j| if j == *i { 1.0f32 } else { 0.0 }));
                    }
                    (Action::Discrete(_), ActionSpace::Continuous { .. }) => {
                        bail!("the behaviour policy gave a discrete action for continuous {}", spec.id)
                    }
                }
            }
            let step =
                env.step(&joint).with_context(|| format!("episode {e}: the behaviour policy's action"))?;
            rewards.extend(step.rewards.iter().map(|&r| r as f32));
            ret += step.rewards.iter().sum::<f64>() / n as f64;
            terminals.push(step.terminated as u8);
            truncations.push(step.truncated as u8);
            if step.terminated || step.truncated {
                break;
            }
            obs = step.obs;
        }
        on_episode(e, ret);
        returns.push(ret);
    }
    let (mean_return, std_return) = mean_std(&returns);
    let ds = Dataset {
        meta: DatasetMeta {
            format_version: FORMAT_VERSION,
            env_id: spec.id.clone(),
            agent_obsk,
            partition: spec.partition.clone(),
            obs_dims: spec.agents.iter().map(|x| x.obs_dim).collect(),
            action_spaces: spec.agents.iter().map(|x| x.action.clone()).collect(),
            state_dim: s,
            behaviour_policy: policy.describe(),
            seed,
            episodes,
            transitions: terminals.len(),
            mean_return,
            std_return,
            created_by: format!("macflow {}", env!("CARGO_PKG_VERSION")),
        },
        observations,
        actions,
        rewards,
        terminals,
        truncations,
        states,
        legal_actions: (k > 0).then_some(legal),
    };
    ds.validate().context("collected dataset")?;
    Ok(ds)
}
