//! The losses of Algorithm 1's three steps on one batch, as the paper writes them; the
//! order they run in, the cores they run on and the Adam steps are `schedule`'s.
//!
//! 1. Flow BC (eq. 6): `‖v_φ(t, o, x_t) − (a − x_0)‖²` with `x_t = (1 − t) x_0 + t a`.
//! 2. Critic (eq. 2 on Q_tot): `(Q_tot(o, a) − y)²` with
//!    `y = mean_i r_i + γ (1 − d) Q̄_tot(o′, a′)` and `a′` from the flow (Algorithm 2).
//! 3. Stage II (eq. 9): `−Q_tot(o, μ_w(o, z)) / mean|Q_tot| + α Σ_i ‖μ_wi(o_i, z_i) − [μ_φ(o, z)]_i‖²`,
//!    the same z in both terms.
use super::config::{DistillReduction, MacFlowConfig, TdActions};
use super::networks::{Critic, Ctx, Flow, MacFlowNets, Shape};
use crate::algo::nets::{AgentMlp, flow_matching_loss, tensor2, to_vec};
use crate::data::batch::Batch;
use crate::nn::Mlp;
use burn::tensor::Tensor;
use burn::tensor::activation::{log_softmax, softmax};

/// The noise of one update: flow BC's x_0 and t, the TD target's z for the next actions,
/// and the z shared by the one-step policies and the joint flow in eq. (9).
pub(super) struct UpdateNoise {
    pub flow_x0: Vec<f32>,
    pub flow_t: Vec<f32>,
    pub td_z: Vec<f32>,
    pub distill_z: Vec<f32>,
}

/// Step 1, flow BC (eq. 6) on the joint flow, averaged over rows and action dimensions
/// (as FQL); the individual-flow ablation takes the same loss on each agent's rows.
pub(super) fn flow_bc(ctx: &Ctx, batch: &Batch, flow: &Flow, noise: &UpdateNoise) -> Tensor<1> {
    let Shape { n, o, a, .. } = ctx.shape;
    let (b, dev) = (batch.size, ctx.train);
    let (rows, cond, width) = match flow {
        Flow::Joint(_) => (b, n * o, n * a),
        Flow::Individual(_) => (b * n, o, a),
    };
    let (obs, actions) =
        (tensor2(batch.obs.clone(), rows, cond, dev), tensor2(batch.actions.clone(), rows, width, dev));
    let (x0, t) =
        (tensor2(noise.flow_x0.clone(), rows, width, dev), tensor2(noise.flow_t.clone(), rows, 1, dev));
    match flow {
        Flow::Joint(flow) => flow_matching_loss(flow, obs, actions, x0, t),
        Flow::Individual(flow) => flow_matching_loss(flow, obs, actions, x0, t),
    }
}

/// Step 2's next joint actions a′: sampled from the flow of `before` by Euler integration
/// (Algorithm 2), or taken from its one-step policies (`td_actions = one_step`): `[B, N, A]`
/// flat.
pub(super) fn td_next_actions(
    ctx: &Ctx,
    batch: &Batch,
    before: &MacFlowNets,
    noise: &UpdateNoise,
) -> Vec<f32> {
    let (b, n) = (batch.size, ctx.shape.n);
    match ctx.cfg.td_actions {
        TdActions::JointFlow => {
            let raw = ctx.sample_flow(before, &batch.next_obs, noise.td_z.clone(), b);
            if ctx.shape.discrete { ctx.to_actions(&raw, batch.next_legal.as_deref()) } else { raw }
        }
        TdActions::OneStep => {
            let out = ctx.one_step_outputs(before, &batch.next_obs, &noise.td_z, b * n);
            ctx.to_actions(&out, batch.next_legal.as_deref())
        }
    }
}

/// Step 2's TD targets `y = mean_i r_i + γ (1 − d) Q̄_tot(o′, a′)`, from `q_next` =
/// Q̄_tot(o′, a′) ([`Ctx::target_q_tot`]): `[B]`. TD is taken on the mixed value, as value
/// decomposition with a mixer does (VDN); with MA-MuJoCo's shared reward it equals per-agent
/// TD on the mean.
pub(super) fn td_targets(cfg: &MacFlowConfig, n: usize, batch: &Batch, q_next: &[f32]) -> Vec<f32> {
    (0..batch.size)
        .map(|i| {
            let r = batch.rewards[i * n..(i + 1) * n].iter().sum::<f32>() / n as f32;
            r + cfg.discount as f32 * (1.0 - batch.terminal[i]) * q_next[i]
        })
        .collect()
}

/// Q_tot(o, a) = mean_i Q_θi(o_i, a_i) of one IGM twin head at the data's actions: `[B, 1]`.
pub(super) fn igm_q_tot(ctx: &Ctx, batch: &Batch, head: &AgentMlp) -> Tensor<2> {
    let Shape { n, o, a, discrete } = ctx.shape;
    let (b, dev) = (batch.size, ctx.train);
    let obs = tensor2(batch.obs.clone(), b * n, o, dev);
    let act = tensor2(batch.actions.clone(), b * n, a, dev);
    let q = if discrete {
        (head.forward(obs) * act).sum_dim(1)
    } else {
        head.forward(Tensor::cat(vec![obs, act], 1))
    };
    q.reshape([b, n]).mean_dim(1)
}

/// Q(o, a) of one centralized twin head at the data's joint actions (ablation): `[B, 1]`.
pub(super) fn central_q(ctx: &Ctx, batch: &Batch, head: &Mlp) -> Tensor<2> {
    let Shape { n, o, a, .. } = ctx.shape;
    let (b, dev) = (batch.size, ctx.train);
    head.forward(Tensor::cat(
        vec![tensor2(batch.obs.clone(), b, n * o, dev), tensor2(batch.actions.clone(), b, n * a, dev)],
        1,
    ))
}

/// Step 2's TD loss of one head: `mean_b (Q_tot − y)²`.
pub(super) fn td_loss(ctx: &Ctx, q_tot: Tensor<2>, targets: &[f32]) -> Tensor<1> {
    (q_tot - tensor2(targets.to_vec(), targets.len(), 1, ctx.train)).square().mean()
}

/// Step 3's distillation target μ_φ(o, z) of eq. (9): the flow of `before` (its argmax
/// one-hot for discrete actions), `[B·N, A]`.
pub(super) fn distill_target(
    ctx: &Ctx,
    batch: &Batch,
    before: &MacFlowNets,
    noise: &UpdateNoise,
) -> Vec<f32> {
    let flow_out = ctx.sample_flow(before, &batch.obs, noise.distill_z.clone(), batch.size);
    if ctx.shape.discrete { ctx.to_actions(&flow_out, batch.legal.as_deref()) } else { flow_out }
}

/// Eq. (9)'s two terms on some of the batch's rows, each scaled so that the parts of a batch
/// sum to the whole batch's terms.
pub(super) struct ActorTerms {
    /// `Σ_i ‖μ_wi(o_i, z_i) − [μ_φ(o, z)]_i‖² / B` (discrete: the cross-entropy against the
    /// flow's argmax).
    pub distill: Tensor<1>,
    /// A term whose gradient is that of `Σ_rows Q_tot / B` with respect to the policy.
    pub q_term: Tensor<1>,
    /// Q_tot per row (values).
    pub q_tot: Vec<f32>,
}

/// Eq. (9)'s terms for batch rows `rows` of the one-step policy `policy`, against
/// `target` ([`distill_target`]) and the frozen critic `critic` (`no_grad`: eq. 9 needs
/// ∂Q/∂a only). Discrete actions (appendix E): Q guidance is the expected Q under the
/// head's softmax, illegal actions masked before it.
#[allow(clippy::too_many_arguments)]
pub(super) fn actor_terms(
    ctx: &Ctx,
    batch: &Batch,
    rows: std::ops::Range<usize>,
    target: &[f32],
    policy: &AgentMlp,
    critic: &Critic,
    noise: &UpdateNoise,
) -> ActorTerms {
    let Shape { n, o, a, discrete } = ctx.shape;
    let (b, dev) = (batch.size, ctx.train);
    let (r0, r1) = (rows.start * n, rows.end * n);
    let (k, m) = (rows.len(), r1 - r0);
    let obs_agent = || tensor2(batch.obs[r0 * o..r1 * o].to_vec(), m, o, dev);
    let z = tensor2(noise.distill_z[r0 * a..r1 * a].to_vec(), m, a, dev);
    let out = policy.forward(Tensor::cat(vec![obs_agent(), z], 1));
    let target = tensor2(target[r0 * a..r1 * a].to_vec(), m, a, dev);
    if discrete {
        let mask = batch.legal.as_ref().expect("discrete batches carry legal masks");
        let penalty = tensor2(mask[r0 * a..r1 * a].iter().map(|&l| (l - 1.0) * 1e9).collect(), m, a, dev);
        let logits = out + penalty;
        let distill = (log_softmax(logits.clone(), 1) * target).sum().neg() / b as f64;
        let probs = softmax(logits, 1);
        let Critic::Igm(igm) = critic else {
            unreachable!("MacFlow::new refuses the centralized critic for discrete actions")
        };
        let q_tot = (probs * igm.forward_mean(obs_agent())).sum_dim(1).reshape([k, n]).mean_dim(1);
        return ActorTerms { distill, q_term: q_tot.clone().sum() / b as f64, q_tot: to_vec(q_tot.detach()) };
    }
    let distill = (out.clone() - target).square().sum() / b as f64;
    let a_pi = out.clamp(-1.0, 1.0);
    match critic {
        Critic::Igm(igm) => {
            // Each head's Q and ∂Q/∂a at the policy's actions as values; backward then runs
            // through the policy alone, on Σ a_π · ∂Q_tot/∂a (constant), whose gradient is
            // that of Q_tot's sum.
            let a_values = to_vec(a_pi.clone().detach());
            let heads: Vec<(Vec<f32>, Vec<f32>)> = igm
                .heads
                .iter()
                .map(|head| {
                    let act = tensor2(a_values.clone(), m, a, dev).require_grad();
                    let q = head.forward(Tensor::cat(vec![obs_agent(), act.clone()], 1));
                    let grads = q.clone().sum().backward();
                    (to_vec(q.detach()), to_vec(act.grad(&grads).expect("∂Q/∂a reaches the actions")))
                })
                .collect();
            let q_row: Vec<f32> = heads[0].0.iter().zip(&heads[1].0).map(|(x, y)| (x + y) / 2.0).collect();
            let q_tot: Vec<f32> = q_row.chunks(n).map(|q| q.iter().sum::<f32>() / n as f32).collect();
            // ∂/∂a of Σ_b mean_i ½ Σ_k Q_k(o_bi, a_bi) / B: rows are independent.
            let c = 0.5 / (b * n) as f32;
            let dq: Vec<f32> = heads[0].1.iter().zip(&heads[1].1).map(|(x, y)| (x + y) * c).collect();
            ActorTerms { distill, q_term: (a_pi * tensor2(dq, m, a, dev)).sum(), q_tot }
        }
        Critic::Central(central) => {
            let q_tot = central.forward_mean(Tensor::cat(
                vec![tensor2(batch.obs[r0 * o..r1 * o].to_vec(), k, n * o, dev), a_pi.reshape([k, n * a])],
                1,
            ));
            ActorTerms { distill, q_term: q_tot.clone().sum() / b as f64, q_tot: to_vec(q_tot.detach()) }
        }
    }
}

/// The Q term's normalization `1 / mean|Q_tot|` over the whole batch, a constant
/// (stop-gradient, as FQL); 1 with `normalize_q = false`.
pub(super) fn q_scale(cfg: &MacFlowConfig, q_tot: &[f32]) -> f64 {
    if cfg.normalize_q {
        (q_tot.iter().map(|q| q.abs() as f64).sum::<f64>() / q_tot.len() as f64).max(1e-6)
    } else {
        1.0
    }
}

/// α of eq. (9) as it weighs [`ActorTerms::distill`] (a sum over agents and action
/// dimensions): `alpha`, divided by N·A (discrete: N) for the released code's mean.
pub(super) fn distill_weight(cfg: &MacFlowConfig, s: Shape) -> f64 {
    cfg.alpha
        * match cfg.distill_reduction {
            DistillReduction::Sum => 1.0,
            DistillReduction::Mean if s.discrete => 1.0 / s.n as f64,
            DistillReduction::Mean => 1.0 / (s.n * s.a) as f64,
        }
}

/// Eq. (9): `−Q / scale + α · distill`, or `α · distill` alone (`q_max = false`).
pub(super) fn actor_loss(cfg: &MacFlowConfig, terms: ActorTerms, scale: f64, alpha: f64) -> Tensor<1> {
    if cfg.q_max { terms.q_term.neg() / scale + terms.distill * alpha } else { terms.distill * alpha }
}
