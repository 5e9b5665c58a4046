//! MAC-Flow's networks and what evaluating them means: Stage I's flow (joint, or per agent
//! in the ablation), Stage II's one-step policies μ_wi(o_i, z_i), the twin critics (IGM
//! with the mean mixer, or centralized in the ablation) and their Polyak targets; Euler
//! integration of the flow (Algorithm 2), the one-step outputs, and Q̄_tot of the target
//! critics.
use super::config::{CriticKind, FlowKind, MacFlowConfig};
use crate::algo::nets::{AgentMlp, TwinCritic, TwinJoint, euler, tensor2, to_vec};
use crate::nn::{Mlp, MlpConfig};
use crate::seeds::{Net, net_init};
use anyhow::Result;
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// Problem sizes, fixed by the env spec.
#[derive(Clone, Copy, Debug)]
pub(super) struct Shape {
    pub n: usize,
    pub o: usize,
    /// Action width: the box dimension, or K one-hot entries.
    pub a: usize,
    pub discrete: bool,
}

/// Stage I's flow.
#[derive(Module, Debug)]
pub enum Flow {
    /// `v_φ(t, o, x)` over the joint observation and joint action (the paper).
    Joint(Mlp),
    /// One flow per agent on its own observation (ablation, appendix H.1).
    Individual(AgentMlp),
}

/// The value factorization; twin heads either way.
#[derive(Module, Debug)]
pub enum Critic {
    /// Individual critics Q_θi(o_i, a_i), Q_tot their mean (IGM with the mean mixer).
    Igm(TwinCritic),
    /// One centralized critic Q(o, a) on the joint observation and action (ablation).
    Central(TwinJoint),
}

/// All of MAC-Flow's networks: the checkpoint.
#[derive(Module, Debug)]
pub struct MacFlowNets {
    /// Stage I, the flow v_φ.
    pub flow: Flow,
    /// Stage II, the one-step policies μ_wi(o_i, z_i).
    pub one_step_policy: AgentMlp,
    /// The twin critics, and their Polyak targets.
    pub critic: Critic,
    pub target_critic: Critic,
}

impl MacFlowNets {
    pub(super) fn build(cfg: &MacFlowConfig, s: Shape, seed: u64, device: &Device) -> Result<Self> {
        let h = &cfg.hidden;
        let (n, o, a) = (s.n, s.o, s.a);
        let flow = match cfg.flow {
            FlowKind::Joint => Flow::Joint(
                MlpConfig::new(n * o + n * a + 1, h, n * a, cfg.actor_layer_norm)
                    .with_matmul(cfg.matmul)
                    .init(seed, device)?,
            ),
            FlowKind::Individual => Flow::Individual(AgentMlp::new(
                cfg.sharing,
                n,
                &MlpConfig::new(o + a + 1, h, a, cfg.actor_layer_norm).with_matmul(cfg.matmul),
                seed,
                device,
            )?),
        };
        let one_step_policy = AgentMlp::new(
            cfg.sharing,
            n,
            &MlpConfig::new(o + a, h, a, cfg.actor_layer_norm).with_matmul(cfg.matmul),
            net_init(seed, Net::OneStepPolicy),
            device,
        )?;
        // Discrete critics give Q for every action from the observation; continuous ones
        // take the action as input.
        let (cin, cout) = if s.discrete { (o, a) } else { (o + a, 1) };
        let critic = |seed: u64| -> Result<Critic> {
            Ok(match cfg.critic {
                CriticKind::Igm => Critic::Igm(TwinCritic::new(
                    cfg.sharing,
                    n,
                    &MlpConfig::new(cin, h, cout, cfg.critic_layer_norm).with_matmul(cfg.critic_matmul()),
                    seed,
                    device,
                )?),
                CriticKind::Centralized => Critic::Central(TwinJoint {
                    heads: (0..2)
                        .map(|k| {
                            MlpConfig::new(n * o + n * a, h, 1, cfg.critic_layer_norm)
                                .with_matmul(cfg.critic_matmul())
                                .init(seed + k, device)
                        })
                        .collect::<Result<_>>()?,
                }),
            })
        };
        // Targets start as copies of the online critics (same seed, same weights).
        Ok(MacFlowNets {
            flow,
            one_step_policy,
            critic: critic(net_init(seed, Net::Critic))?,
            target_critic: critic(net_init(seed, Net::Critic))?,
        })
    }
}

/// `f` on both twin heads at once, each on a core of its own.
pub(super) fn twin<H: Sync, R: Send>(heads: &[H], f: impl Fn(&H) -> R + Sync) -> Vec<R> {
    let [h0, h1] = heads else { unreachable!("twin critics have two heads") };
    let (r0, r1) = crate::nn::join_on_own_cores(|| f(h0), || f(h1));
    vec![r0, r1]
}

/// The element-wise mean of the twin heads' outputs.
fn twin_mean(each: Vec<Vec<f32>>) -> Vec<f32> {
    each[0].iter().zip(&each[1]).map(|(x, y)| (x + y) / 2.0).collect()
}

/// What evaluating the networks needs besides them: problem sizes, the hyperparameters and
/// the devices. `Sync`, unlike [`super::MacFlow`] (its deploy cache), so the branches of a
/// concurrent update can share it.
#[derive(Clone, Copy)]
pub(super) struct Ctx<'a> {
    pub shape: Shape,
    pub cfg: &'a MacFlowConfig,
    pub train: &'a Device,
    pub infer: &'a Device,
}

impl Ctx<'_> {
    /// μ_φ(o, z): joint actions from the flow by Euler integration (Algorithm 2), on the
    /// inference device. `obs` is `[B, N, O]` flat, `z` `[B, N, A]` flat; returns `[B, N, A]`
    /// flat (continuous: clipped to [-1, 1]; discrete: the raw integrated one-hot relaxation).
    pub fn sample_flow(&self, nets: &MacFlowNets, obs: &[f32], z: Vec<f32>, b: usize) -> Vec<f32> {
        let Shape { n, o, a, discrete } = self.shape;
        let (d, steps) = (self.infer, self.cfg.flow_steps);
        let out = match &nets.flow {
            Flow::Joint(flow) => {
                to_vec(euler(flow, tensor2(obs.to_vec(), b, n * o, d), tensor2(z, b, n * a, d), steps))
            }
            Flow::Individual(flow) => {
                to_vec(euler(flow, tensor2(obs.to_vec(), b * n, o, d), tensor2(z, b * n, a, d), steps))
            }
        };
        if discrete { out } else { out.into_iter().map(|x| x.clamp(-1.0, 1.0)).collect() }
    }

    /// One-step policy outputs (actions, or logits for discrete) on the inference device.
    pub fn one_step_outputs(&self, nets: &MacFlowNets, obs: &[f32], z: &[f32], rows: usize) -> Vec<f32> {
        let Shape { o, a, .. } = self.shape;
        let d = self.infer;
        let input = Tensor::cat(vec![tensor2(obs.to_vec(), rows, o, d), tensor2(z.to_vec(), rows, a, d)], 1);
        to_vec(nets.one_step_policy.forward(input))
    }

    /// Turns per-agent outputs `[rows, A]` into actions: clipped boxes, or the argmax over
    /// legal actions (`masks` `[rows, A]` of 0/1) for discrete spaces.
    pub fn to_actions(self, out: &[f32], masks: Option<&[f32]>) -> Vec<f32> {
        let a = self.shape.a;
        if !self.shape.discrete {
            return out.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
        }
        let mut onehot = vec![0.0f32; out.len()];
        for (r, row) in out.chunks(a).enumerate() {
            let best = (0..a)
                .filter(|&k| masks.is_none_or(|m| m[r * a + k] > 0.5))
                .max_by(|&i, &j| row[i].total_cmp(&row[j]))
                .unwrap_or(0);
            onehot[r * a + best] = 1.0;
        }
        onehot
    }

    /// Q̄_tot(o', a') from the target critics, on the inference device, each twin head on a
    /// core of its own: `[B]`.
    pub fn target_q_tot(
        &self,
        nets: &MacFlowNets,
        next_obs: &[f32],
        next_actions: &[f32],
        b: usize,
    ) -> Vec<f32> {
        let Shape { n, o, a, discrete } = self.shape;
        let d = self.infer;
        let obs_agent = || tensor2(next_obs.to_vec(), b * n, o, d);
        match &nets.target_critic {
            Critic::Igm(critic) => {
                let q: Vec<f32> = if discrete {
                    let qall = twin_mean(twin(&critic.heads, |h| to_vec(h.forward(obs_agent()))));
                    qall.chunks(a)
                        .zip(next_actions.chunks(a))
                        .map(|(q, oh)| q.iter().zip(oh).map(|(x, y)| x * y).sum())
                        .collect()
                } else {
                    twin_mean(twin(&critic.heads, |h| {
                        let act = tensor2(next_actions.to_vec(), b * n, a, d);
                        to_vec(h.forward(Tensor::cat(vec![obs_agent(), act], 1)))
                    }))
                };
                q.chunks(n).map(|qs: &[f32]| qs.iter().sum::<f32>() / n as f32).collect()
            }
            Critic::Central(critic) => twin_mean(twin(&critic.heads, |h| {
                to_vec(h.forward(Tensor::cat(
                    vec![
                        tensor2(next_obs.to_vec(), b, n * o, d),
                        tensor2(next_actions.to_vec(), b, n * a, d),
                    ],
                    1,
                )))
            })),
        }
    }
}
