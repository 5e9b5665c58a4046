//! How one MAC-Flow update runs [`super::losses`] on the machine: the random draws up front,
//! the two orders (`actor_q`), the branches on their own cores
//! ([`crate::nn::join_on_own_cores`]), the twin heads' and the batch halves' backward
//! passes, the Adam steps, the Polyak averaging, and the phase laps of the benchmarks.
//!
//! The TD target and the distillation target use the flow (and target critics) as they
//! were when the update began. The Q term of step 3 evaluates the critic after step 2
//! (`actor_q = updated`, Algorithm 1 read in order) or before it (`actor_q = snapshot`, as
//! the authors' released code does); with the snapshot the critic step and the flow BC +
//! actor steps share no parameters and run at once. In Algorithm 1's order flow BC, which
//! changes only the flow (read by nothing later in the update, since both targets use the
//! flow as it was), runs beside the critic's Adam step and the Polyak averaging: the same
//! update as steps 1-2-3 one after the other, bit for bit. In both orders the critic step
//! runs one backward per twin head on a core each (one Adam step on both gradient sets),
//! and the actor step one half of the batch per core (one Adam step on the summed
//! gradients). Either way one update is a function of the batch and the random stream
//! alone.
use super::config::{ActorQ, FlowKind};
use super::losses::{self, UpdateNoise};
use super::networks::{Critic, Ctx, Flow, MacFlowNets, twin};
use crate::algo::Metrics;
use crate::algo::nets::{AgentMlp, normal, to_vec, uniform};
use crate::algo::phases::Laps;
use crate::data::batch::Batch;
use crate::nn::{Adam, fresh_leaves, polyak_update};
use anyhow::Result;
use burn::module::Module;
use burn::tensor::{Gradients, Tensor};
use rand_chacha::ChaCha8Rng;

/// The three optimizers of Algorithm 1, one per step.
pub(super) struct Optimizers<'a> {
    pub flow: &'a mut Adam,
    pub critic: &'a mut Adam,
    pub actor: &'a mut Adam,
}

/// One update on `batch`: returns the updated networks, the metrics and the phases' laps
/// (empty unless `timed`).
pub(super) fn update(
    ctx: Ctx,
    nets: MacFlowNets,
    opt: Optimizers,
    batch: &Batch,
    rng: &mut ChaCha8Rng,
    timed: bool,
) -> Result<(MacFlowNets, Metrics, Laps)> {
    let (b, n, a) = (batch.size, ctx.shape.n, ctx.shape.a);
    // Every draw up front, in one order, so both schedules use the same noise.
    let noise = UpdateNoise {
        flow_x0: normal(rng, b * n * a),
        // Individual flows are models of their own: each agent's row draws its own t.
        flow_t: uniform(rng, if ctx.cfg.flow == FlowKind::Individual { b * n } else { b }),
        td_z: normal(rng, b * n * a),
        distill_z: if ctx.cfg.distill { normal(rng, b * n * a) } else { Vec::new() },
    };
    // Inference copies of the networks as they are before this update: the TD target and
    // the distillation target use them (the flow and target critics).
    let before = nets.valid();
    let MacFlowNets { flow, mut one_step_policy, critic, target_critic } = nets;
    let Optimizers { flow: flow_opt, critic: critic_opt, actor: actor_opt } = opt;
    let mut laps = Laps::new(timed);
    let (flow, critic, target_critic, m) = match ctx.cfg.actor_q {
        ActorQ::Updated => {
            // Algorithm 1 in order. The two Euler rollouts (the TD target's and the
            // distillation target's, both of the flow as it was) run at once, each on half
            // of the cores; so do, within the critic and actor steps, the twin heads and the
            // halves of the batch. Flow BC changes only the flow, which nothing later in this
            // update reads, so it runs beside the critic's Adam step and the Polyak averaging
            // (one core's memory-bound work): the same update as in the order of the steps,
            // bit for bit.
            let mut target_laps = Laps::new(timed);
            let (next_actions, target) = crate::nn::join_on_own_cores(
                || td_next_actions(&ctx, batch, &before, &noise, &mut laps),
                || distill_target(&ctx, batch, &before, &noise, &mut target_laps),
            );
            laps.append(target_laps);
            let (mut m, grads) = critic_gradients(&ctx, batch, &before, next_actions, &critic, &mut laps);
            // Nothing reads the networks as they were from here on; dropped, they leave the
            // Adam steps sole owners of the parameters' buffers (no copy).
            drop(before);
            let mut flow_laps = Laps::new(timed);
            let (critics, (flow, mut flow_m)) = crate::nn::join_on_own_cores(
                || critic_apply_and_polyak(&ctx, critic_opt, grads, critic, target_critic, &mut laps),
                || flow_bc_step(&ctx, batch, flow, flow_opt, &noise, &mut flow_laps),
            );
            let (critic, target_critic) = critics?;
            laps.append(flow_laps);
            m.append(&mut flow_m);
            let frozen = critic.clone().no_grad();
            m.append(&mut actor_step(
                &ctx,
                batch,
                target,
                &mut one_step_policy,
                &frozen,
                actor_opt,
                &noise,
                &mut laps,
            ));
            (flow, critic, target_critic, m)
        }
        ActorQ::Snapshot => {
            // The critic step shares no parameters with the flow BC and actor steps now: the
            // two branches run at once, each on half of the cores (on one core, one after
            // the other). Each branch records its own laps.
            let frozen = critic.clone().no_grad();
            let mut critic_laps = Laps::new(timed);
            let (critics, (flow, mut actor_m)) = crate::nn::join_on_own_cores(
                || {
                    let next_actions = td_next_actions(&ctx, batch, &before, &noise, &mut critic_laps);
                    let (m, grads) =
                        critic_gradients(&ctx, batch, &before, next_actions, &critic, &mut critic_laps);
                    critic_apply_and_polyak(&ctx, critic_opt, grads, critic, target_critic, &mut critic_laps)
                        .map(|c| (c, m))
                },
                || {
                    let (flow, mut m) = flow_bc_step(&ctx, batch, flow, flow_opt, &noise, &mut laps);
                    let target = distill_target(&ctx, batch, &before, &noise, &mut laps);
                    m.append(&mut actor_step(
                        &ctx,
                        batch,
                        target,
                        &mut one_step_policy,
                        &frozen,
                        actor_opt,
                        &noise,
                        &mut laps,
                    ));
                    (flow, m)
                },
            );
            laps.append(critic_laps);
            let ((critic, target_critic), mut m) = critics?;
            m.append(&mut actor_m);
            (flow, critic, target_critic, m)
        }
    };
    Ok((MacFlowNets { flow, one_step_policy, critic, target_critic }, m, laps))
}

/// Algorithm 1's flow step: flow BC (eq. 6) and its Adam step.
fn flow_bc_step(
    ctx: &Ctx,
    batch: &Batch,
    flow: Flow,
    flow_opt: &mut Adam,
    noise: &UpdateNoise,
    laps: &mut Laps,
) -> (Flow, Metrics) {
    let loss = losses::flow_bc(ctx, batch, &flow, noise);
    let value = loss.clone().into_scalar::<f32>() as f64;
    let flow = flow_opt.step(flow, loss);
    laps.lap("flow_bc");
    (flow, Metrics::from([("flow_loss".to_string(), value)]))
}

fn td_next_actions(
    ctx: &Ctx,
    batch: &Batch,
    before: &MacFlowNets,
    noise: &UpdateNoise,
    laps: &mut Laps,
) -> Vec<f32> {
    let next_actions = losses::td_next_actions(ctx, batch, before, noise);
    laps.lap("td_next_actions");
    next_actions
}

/// The distillation target, or nothing without Stage II (`distill = false`).
fn distill_target(
    ctx: &Ctx,
    batch: &Batch,
    before: &MacFlowNets,
    noise: &UpdateNoise,
    laps: &mut Laps,
) -> Vec<f32> {
    if !ctx.cfg.distill {
        return Vec::new();
    }
    let target = losses::distill_target(ctx, batch, before, noise);
    laps.lap("distill_flow_rollout");
    target
}

/// Algorithm 1's critic step up to its Adam step: the TD targets from the target critics
/// of `before`, then each twin head's forward, loss and backward on a core of its own (the
/// heads share no parameters); one gradient set per head.
fn critic_gradients(
    ctx: &Ctx,
    batch: &Batch,
    before: &MacFlowNets,
    next_actions: Vec<f32>,
    critic: &Critic,
    laps: &mut Laps,
) -> (Metrics, Vec<Gradients>) {
    let b = batch.size;
    let q_next = ctx.target_q_tot(before, &batch.next_obs, &next_actions, b);
    laps.lap("td_target_critics");
    let targets = losses::td_targets(ctx.cfg, ctx.shape.n, batch, &q_next);
    let backward = |q: Tensor<2>| {
        let loss = losses::td_loss(ctx, q.clone(), &targets);
        (loss.clone().into_scalar::<f32>() as f64, to_vec(q.detach()), loss.backward())
    };
    let passes = match critic {
        Critic::Igm(c) => twin(&c.heads, |head| backward(losses::igm_q_tot(ctx, batch, head))),
        Critic::Central(c) => twin(&c.heads, |head| backward(losses::central_q(ctx, batch, head))),
    };
    let q_data = &passes[0].1;
    let mut m = Metrics::new();
    m.insert("critic_loss".into(), passes.iter().map(|p| p.0).sum());
    m.insert("q_mean".into(), q_data.iter().map(|&q| q as f64).sum::<f64>() / b as f64);
    m.insert("q_max".into(), q_data.iter().fold(f32::NEG_INFINITY, |x, &q| x.max(q)) as f64);
    m.insert("q_min".into(), q_data.iter().fold(f32::INFINITY, |x, &q| x.min(q)) as f64);
    laps.lap("critic_heads");
    (m, passes.into_iter().map(|p| p.2).collect())
}

/// The critic step's one Adam step on both heads' gradients (the same step as one backward
/// of the summed losses), then the Polyak-averaged target critics.
fn critic_apply_and_polyak(
    ctx: &Ctx,
    critic_opt: &mut Adam,
    grads: Vec<Gradients>,
    critic: Critic,
    target: Critic,
    laps: &mut Laps,
) -> Result<(Critic, Critic)> {
    let critic = critic_opt.step_with_parts(critic, grads);
    laps.lap("critic_adam");
    let target = polyak_update(target, &critic, ctx.cfg.tau)?;
    laps.lap("polyak");
    Ok((critic, target))
}

/// Algorithm 1's policy step: eq. (9) towards `target` with the frozen critic. Each half of
/// the batch's rows runs forward and backward on a core of its own, through its own copy of
/// the policy's leaves (burn holds graphs that share a node under one lock for the whole
/// backward); one Adam step takes the sum of both halves' gradients. Nothing without
/// Stage II.
#[allow(clippy::too_many_arguments)]
pub(super) fn actor_step(
    ctx: &Ctx,
    batch: &Batch,
    target: Vec<f32>,
    one_step_policy: &mut AgentMlp,
    critic: &Critic,
    actor_opt: &mut Adam,
    noise: &UpdateNoise,
    laps: &mut Laps,
) -> Metrics {
    let mut m = Metrics::new();
    if !ctx.cfg.distill {
        return m;
    }
    let (b, cfg) = (batch.size, ctx.cfg);
    let split = if b >= 2 { b / 2 } else { b };
    let policy: &AgentMlp = one_step_policy;
    let half = |rows: std::ops::Range<usize>| {
        let copy = fresh_leaves(policy);
        let terms = losses::actor_terms(ctx, batch, rows, &target, &copy, critic, noise);
        (copy, terms)
    };
    let (h0, h1) = crate::nn::join_on_own_cores(|| half(0..split), || (split < b).then(|| half(split..b)));
    let halves: Vec<_> = std::iter::once(h0).chain(h1).collect();
    let q_tot: Vec<f32> = halves.iter().flat_map(|(_, t)| t.q_tot.iter().copied()).collect();
    let q_pi = q_tot.iter().map(|&q| q as f64).sum::<f64>() / b as f64;
    let scale = losses::q_scale(cfg, &q_tot);
    // The logged term stays eq. (9)'s sum (the W2 bound is its square root); a mean
    // reduction scales its weight instead.
    let alpha = losses::distill_weight(cfg, ctx.shape);
    let backward = |(copy, terms): (AgentMlp, losses::ActorTerms)| {
        let distill_value = terms.distill.clone().into_scalar::<f32>() as f64;
        (losses::actor_loss(cfg, terms, scale, alpha).backward(), copy, distill_value)
    };
    let mut halves = halves.into_iter();
    let first = halves.next().expect("at least one row");
    let parts = match halves.next() {
        Some(second) => {
            let (p0, p1) = crate::nn::join_on_own_cores(|| backward(first), || backward(second));
            vec![p0, p1]
        }
        None => vec![backward(first)],
    };
    let distill_value: f64 = parts.iter().map(|p| p.2).sum();
    m.insert("distill_loss".into(), distill_value);
    m.insert("w2_upper_bound".into(), distill_value.max(0.0).sqrt());
    m.insert("q_policy".into(), q_pi);
    m.insert("actor_loss".into(), if cfg.q_max { -q_pi / scale } else { 0.0 } + alpha * distill_value);
    let parts = parts.into_iter().map(|(grads, copy, _)| (grads, copy)).collect();
    *one_step_policy = actor_opt.step_with_sum(one_step_policy.clone(), parts);
    laps.lap("actor_step");
    m
}
