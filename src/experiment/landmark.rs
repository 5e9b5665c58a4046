//! Section 4.3 ("Didactic Example: Validating the Wasserstein–Value Gap Relation") and
//! appendix H.4 (the same game scaled from 3 to 40 agents): landmark covering with the
//! expert (optimal-assignment) dataset of 50 trajectories, MAC-Flow trained for 1000
//! updates at batch 64. Expected outcome (paper figure "Theoretical validation in a
//! didactic example" (c), (d)): at every checkpoint the empirical value gap between the
//! joint flow policy and the factorized one-step policies stays below the bound of
//! Proposition 4.3,
//!
//! `|E_{a∼π_w(o)} Q_tot(o, a) − E_{a∼π_φ(o)} Q_tot(o, a)| ≤ L_Q·W2(π_w(o), π_φ(o)) ≤ L_Q·sqrt(E_z ‖μ_w(o, z) − μ_φ(o, z)‖²)`.
//!
//! How each term is measured at a checkpoint, on `eval_states` joint observations drawn
//! once from the dataset and `noise_draws` joint noise draws z per observation:
//! * **gap** is taken on Q_tot, the quantity Proposition 4.3 is about (an env-return gap
//!   would compare different state distributions, which the proposition says nothing
//!   of): per observation `|mean_z Q_tot(o, a_w(z)) − mean_z Q_tot(o, a_φ(z))|` with the
//!   deployed (clipped) actions of both policies and the online critics (twin mean, mean
//!   mixer, as in eq. (9)), averaged over observations;
//! * **distill_loss** is eq. (9)'s distillation term on the same o and z: Σ over agents of
//!   `‖μ_wi(o_i, z_i) − [μ_φ(o, z)]_i‖²` (raw one-step output, as training sees it),
//!   averaged; clipping only brings the deployed actions closer, so the bound stays valid;
//! * **l_q**, the Lipschitz constant of Q_tot(o, ·) in the joint action, is estimated as
//!   the largest gradient norm `‖∇_a Q_tot(o, a)‖₂` (autodiff through the critics) over
//!   every observation and, per noise draw, four actions: a_φ(z), a_w(z), a uniform point
//!   on the segment between them (the mean-value theorem needs the gradient there) and a
//!   uniform point of the action box. A sample maximum underestimates the supremum;
//!   `max_secant_ratio`, the largest `|ΔQ_tot| / ‖Δa‖` over the (a_w, a_φ) pairs, is
//!   reported to show the estimate dominates what the pairs actually see;
//! * **w2**, the middle term, is the exact W2 between the two empirical sample sets of each
//!   observation (optimal assignment with `lsap` on squared distances; the same-noise
//!   pairing is one feasible assignment, so `w2 ≤ sqrt(distill_loss)` always), averaged;
//! * **bound** is `l_q·sqrt(distill_loss)` and **bound_w2** `l_q·w2`.
//!
//! The paper's panel (a) also has the distillation loss and the gap falling together over
//! training; [`LandmarkOutcome`] reports that trend and the gap–W2 correlation of panel
//! (d) as figures, and checks only what Proposition 4.3 states.
//!
//! Each checkpoint also rolls both policies out in the env from the same reset seeds
//! (joint flow acting centrally vs. one-step policies acting per agent) and reports their
//! mean episode returns, for context; those are not what the bound is about.
use super::{ExperimentOptions, train_macflow};
use crate::algo::Algorithm;
use crate::algo::macflow::{MacFlow, MacFlowConfig};
use crate::algo::nets::normal;
use crate::data::batch::DatasetSampler;
use crate::data::collect::collect;
use crate::env::didactic::landmark::{LandmarkCovering, LandmarkExpert};
use crate::env::{Action, MultiAgentEnv};
use crate::seeds::{Fixed, fixed};
use anyhow::{Result, ensure};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::BTreeMap;

/// Dataset size of appendix H.4: 50 expert trajectories.
pub const DATASET_EPISODES: usize = 50;
/// Training length of appendix H.4: 1000 updates (at batch 64, the default).
pub const STEPS: usize = 1000;

/// What the landmark experiment measures and how often.
#[derive(Clone, Debug, Serialize)]
pub struct LandmarkSettings {
    /// Agent counts to run (section 4.3 uses 3; appendix H.4 scales to 40).
    pub agents: Vec<usize>,
    /// Updates between checkpoints (the last update is always a checkpoint).
    pub checkpoint_every: usize,
    /// Dataset observations the Q_tot terms are averaged over.
    pub eval_states: usize,
    /// Joint noise draws per observation.
    pub noise_draws: usize,
    /// Env episodes per policy per checkpoint for the (context) returns.
    pub rollout_episodes: usize,
}

impl Default for LandmarkSettings {
    fn default() -> Self {
        LandmarkSettings {
            agents: vec![3, 40],
            checkpoint_every: 100,
            eval_states: 32,
            noise_draws: 16,
            rollout_episodes: 5,
        }
    }
}

/// One checkpoint's measurements (see the module docs for each).
#[derive(Clone, Debug, Serialize)]
pub struct Checkpoint {
    pub step: usize,
    pub gap: f64,
    pub distill_loss: f64,
    pub l_q: f64,
    pub bound: f64,
    pub w2: f64,
    pub bound_w2: f64,
    pub max_secant_ratio: f64,
    /// Mean Q_tot under each policy (the two sides of the gap, before the per-state |·|).
    pub q_joint: f64,
    pub q_factorized: f64,
    /// Mean of the training loop's `distill_loss` metric since the previous checkpoint.
    pub train_distill_loss: f64,
    /// Mean env episode return (sum over steps of the mean reward) of each policy.
    pub return_joint: f64,
    pub return_factorized: f64,
}

/// The verdicts of one agent count.
#[derive(Clone, Debug, Serialize)]
pub struct LandmarkOutcome {
    /// Proposition 4.3 as the paper plots it: `gap ≤ l_q·sqrt(distill_loss)` at every
    /// checkpoint.
    pub gap_below_bound_at_every_checkpoint: bool,
    /// The tighter middle term: `gap ≤ l_q·w2` at every checkpoint.
    pub gap_below_w2_bound_at_every_checkpoint: bool,
    /// The L_Q estimate is at least every observed secant ratio at every checkpoint.
    pub l_q_dominates_secants: bool,
    /// The distillation loss at the last checkpoint is below the first's (the paper's
    /// panel (a) shows it falling; a trend figure, not a check of Proposition 4.3).
    pub distill_loss_decreased: bool,
    /// Pearson correlation of `gap` and `w2` across checkpoints (panel (d)'s "monotonic
    /// trend"; a figure, not a check).
    pub gap_w2_correlation: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct LandmarkRun {
    pub agents: usize,
    pub dataset_transitions: usize,
    pub dataset_mean_return: f64,
    pub checkpoints: Vec<Checkpoint>,
    pub outcome: LandmarkOutcome,
    pub seconds: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct LandmarkReport {
    /// Keyed by the agent count ("3", "40").
    pub by_agents: BTreeMap<String, LandmarkRun>,
    /// How the gap and L_Q are obtained (the module docs in one line each).
    pub method: BTreeMap<&'static str, &'static str>,
    pub settings: LandmarkSettings,
    pub options: ExperimentOptions,
}

fn method() -> BTreeMap<&'static str, &'static str> {
    BTreeMap::from([
        (
            "gap",
            "on Q_tot (online critics, twin mean, mean mixer): per dataset observation |mean_z Q_tot(o, a_w(z)) - mean_z Q_tot(o, a_phi(z))| with the same noise z and deployed (clipped) actions, averaged over observations",
        ),
        (
            "distill_loss",
            "sum over agents of ||mu_wi(o_i, z_i) - [mu_phi(o, z)]_i||^2 (raw one-step output), mean over the same observations and noise",
        ),
        (
            "l_q",
            "max of ||grad_a Q_tot(o, a)||_2 by autodiff over the observations and, per noise draw, a_phi(z), a_w(z), a uniform point between them and a uniform point of the action box",
        ),
        ("w2", "exact W2 (lsap assignment) between the two policies' sample sets per observation, averaged"),
        ("bound", "l_q * sqrt(distill_loss) (Proposition 4.3); bound_w2 = l_q * w2"),
    ])
}

/// Rows of Q_tot gradients computed at once (bounds memory at 40 agents).
const GRAD_CHUNK: usize = 256;

/// The Q_tot terms of one checkpoint (everything but the returns and the train loss).
struct QTerms {
    gap: f64,
    distill_loss: f64,
    l_q: f64,
    w2: f64,
    max_secant_ratio: f64,
    q_joint: f64,
    q_factorized: f64,
}

/// Q_tot and ‖∇_a Q_tot‖ for `rows` joint observations/actions, in chunks.
fn q_and_grad_norms(
    algo: &MacFlow,
    obs: &[f32],
    actions: &[f32],
    rows: usize,
    no: usize,
    na: usize,
) -> Result<(Vec<f32>, Vec<f64>)> {
    let (mut q, mut norms) = (Vec::with_capacity(rows), Vec::with_capacity(rows));
    for start in (0..rows).step_by(GRAD_CHUNK) {
        let end = (start + GRAD_CHUNK).min(rows);
        let (qc, g) =
            algo.q_tot_action_grad(&obs[start * no..end * no], &actions[start * na..end * na], end - start)?;
        q.extend(qc);
        norms.extend(g.chunks(na).map(|r| r.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt()));
    }
    Ok((q, norms))
}

/// The Q_tot terms of Proposition 4.3 (see the module docs) at `s` joint observations
/// `eval_obs` (`[S, N, O]` flat) with `draws` joint noise draws each.
fn measure(
    algo: &MacFlow,
    eval_obs: &[f32],
    s: usize,
    n: usize,
    o: usize,
    draws: usize,
    rng: &mut ChaCha8Rng,
) -> Result<QTerms> {
    // Landmark actions are 2-d movement vectors.
    let (no, na) = (n * o, n * 2);
    let b = s * draws;
    // Row r = (state r / draws, draw r % draws).
    let obs: Vec<f32> = eval_obs.chunks(no).flat_map(|st| st.repeat(draws)).collect();
    let z = normal(rng, b * na);
    let (flow, raw) = algo.joint_and_factorized(&obs, &z, b)?;
    let deployed: Vec<f32> = raw.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
    let sq = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| ((p - q) as f64).powi(2)).sum::<f64>();
    let distill_loss =
        (0..b).map(|r| sq(&raw[r * na..(r + 1) * na], &flow[r * na..(r + 1) * na])).sum::<f64>() / b as f64;
    // Probe actions for L_Q: a point on each (a_φ, a_w) segment and one in the box.
    let mut segment = Vec::with_capacity(b * na);
    for r in 0..b {
        let t: f32 = rng.random();
        segment.extend((0..na).map(|k| flow[r * na + k] + t * (deployed[r * na + k] - flow[r * na + k])));
    }
    let uniform: Vec<f32> = (0..b * na).map(|_| rng.random_range(-1.0f32..=1.0)).collect();
    let probes = [flow.clone(), deployed.clone(), segment, uniform].concat();
    let (q, norms) = q_and_grad_norms(algo, &obs.repeat(4), &probes, 4 * b, no, na)?;
    let (q_flow, q_w) = (&q[..b], &q[b..2 * b]);
    let l_q = norms.iter().cloned().fold(0.0, f64::max);
    let mut max_secant_ratio = 0.0f64;
    for r in 0..b {
        let d = sq(&deployed[r * na..(r + 1) * na], &flow[r * na..(r + 1) * na]).sqrt();
        if d > 1e-6 {
            max_secant_ratio = max_secant_ratio.max((q_w[r] - q_flow[r]).abs() as f64 / d);
        }
    }
    let (mut gap, mut w2) = (0.0, 0.0);
    for st in 0..s {
        let rows = st * draws..(st + 1) * draws;
        let mean = |q: &[f32]| q[rows.clone()].iter().map(|&x| x as f64).sum::<f64>() / draws as f64;
        gap += (mean(q_w) - mean(q_flow)).abs();
        let cost: Vec<f64> = rows
            .clone()
            .flat_map(|i| rows.clone().map(move |j| (i, j)))
            .map(|(i, j)| sq(&deployed[i * na..(i + 1) * na], &flow[j * na..(j + 1) * na]))
            .collect();
        let (ri, ci) = lsap::solve(draws, draws, &cost, false)
            .map_err(|e| anyhow::anyhow!("assignment failed: {e:?}"))?;
        w2 += (ri.iter().zip(&ci).map(|(&i, &j)| cost[i * draws + j]).sum::<f64>() / draws as f64).sqrt();
    }
    let mean_all = |q: &[f32]| q.iter().map(|&x| x as f64).sum::<f64>() / q.len() as f64;
    Ok(QTerms {
        gap: gap / s as f64,
        distill_loss,
        l_q,
        w2: w2 / s as f64,
        max_secant_ratio,
        q_joint: mean_all(q_flow),
        q_factorized: mean_all(q_w),
    })
}

/// Mean episode return of the joint flow (acting on the joint observation) or of the
/// one-step policies, from the reset seeds drawn from `seed`.
fn rollout_return(
    algo: &MacFlow,
    env: &mut LandmarkCovering,
    joint: bool,
    episodes: usize,
    seed: u64,
) -> Result<f64> {
    let mut seeds = ChaCha8Rng::seed_from_u64(seed);
    let mut noise = ChaCha8Rng::seed_from_u64(fixed(seed, Fixed::LandmarkRolloutNoise));
    let n = env.n_agents();
    let mut total = 0.0;
    for _ in 0..episodes {
        let mut obs = env.reset(seeds.random());
        loop {
            let actions: Vec<Action> = if joint {
                let a = algo.sample_joint_flow(&obs, 1, &mut noise);
                a.chunks(2).map(|c| Action::Continuous(vec![c[0] as f64, c[1] as f64])).collect()
            } else {
                algo.act_all(&obs, &vec![None; n], &mut noise)?
            };
            let step = env.step(&actions)?;
            total += step.rewards.iter().sum::<f64>() / n as f64;
            if step.terminated || step.truncated {
                break;
            }
            obs = step.obs;
        }
    }
    Ok(total / episodes as f64)
}

fn one_run(n: usize, opts: &ExperimentOptions, settings: &LandmarkSettings) -> Result<LandmarkRun> {
    let t0 = std::time::Instant::now();
    let mut env = LandmarkCovering::new(n, 0)?;
    let ds =
        collect(&mut env, &mut LandmarkExpert::default(), opts.dataset_episodes, opts.seed, 1, |_, _| {})?;
    let sampler = DatasetSampler::new(&ds)?;
    let spec = env.spec().clone();
    let o = spec.max_obs_dim();
    let mut pick = ChaCha8Rng::seed_from_u64(fixed(opts.seed, Fixed::LandmarkStates));
    let rows: Vec<usize> =
        (0..settings.eval_states).map(|_| sampler.rows()[pick.random_range(0..sampler.len())]).collect();
    let eval_obs = sampler.gather(&rows).obs;
    let cfg = MacFlowConfig { hidden: opts.hidden.clone(), matmul: opts.matmul, ..MacFlowConfig::default() };
    let mut measure_rng = ChaCha8Rng::seed_from_u64(fixed(opts.seed, Fixed::LandmarkMeasure));
    let mut checkpoints = Vec::new();
    let mut window = Vec::new();
    train_macflow(cfg, opts, &spec, &sampler, |step, algo, m| {
        window.push(m["distill_loss"]);
        if step % settings.checkpoint_every != 0 && step != opts.steps {
            return Ok(());
        }
        let q = measure(algo, &eval_obs, settings.eval_states, n, o, settings.noise_draws, &mut measure_rng)?;
        let seed = fixed(opts.seed, Fixed::LandmarkRollouts);
        checkpoints.push(Checkpoint {
            step,
            gap: q.gap,
            distill_loss: q.distill_loss,
            l_q: q.l_q,
            bound: q.l_q * q.distill_loss.sqrt(),
            w2: q.w2,
            bound_w2: q.l_q * q.w2,
            max_secant_ratio: q.max_secant_ratio,
            q_joint: q.q_joint,
            q_factorized: q.q_factorized,
            train_distill_loss: window.iter().sum::<f64>() / window.len() as f64,
            return_joint: rollout_return(algo, &mut env, true, settings.rollout_episodes, seed)?,
            return_factorized: rollout_return(algo, &mut env, false, settings.rollout_episodes, seed)?,
        });
        window.clear();
        Ok(())
    })?;
    let (first, last) = (checkpoints.first().expect("one checkpoint"), checkpoints.last().expect("one"));
    let outcome = LandmarkOutcome {
        gap_below_bound_at_every_checkpoint: checkpoints.iter().all(|c| c.gap <= c.bound),
        gap_below_w2_bound_at_every_checkpoint: checkpoints.iter().all(|c| c.gap <= c.bound_w2),
        l_q_dominates_secants: checkpoints.iter().all(|c| c.max_secant_ratio <= c.l_q),
        distill_loss_decreased: last.distill_loss < first.distill_loss,
        gap_w2_correlation: correlation(
            &checkpoints.iter().map(|c| c.gap).collect::<Vec<_>>(),
            &checkpoints.iter().map(|c| c.w2).collect::<Vec<_>>(),
        ),
    };
    Ok(LandmarkRun {
        agents: n,
        dataset_transitions: ds.meta.transitions,
        dataset_mean_return: ds.meta.mean_return,
        checkpoints,
        outcome,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// Pearson correlation of two equally long series (0 when either is constant).
fn correlation(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let cov: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let (vx, vy): (f64, f64) =
        (x.iter().map(|a| (a - mx).powi(2)).sum(), y.iter().map(|b| (b - my).powi(2)).sum());
    if vx > 0.0 && vy > 0.0 { cov / (vx * vy).sqrt() } else { 0.0 }
}

pub fn run_with(opts: &ExperimentOptions, settings: &LandmarkSettings) -> Result<LandmarkReport> {
    ensure!(!settings.agents.is_empty(), "the landmark experiment needs at least one agent count");
    ensure!(opts.steps >= 1, "the landmark experiment needs at least one update");
    ensure!(settings.checkpoint_every >= 1, "checkpoint_every must be at least 1");
    ensure!(
        settings.eval_states >= 1 && settings.noise_draws >= 1,
        "eval_states and noise_draws must be >= 1"
    );
    ensure!(settings.rollout_episodes >= 1, "rollout_episodes must be at least 1");
    let mut by_agents = BTreeMap::new();
    for &n in &settings.agents {
        by_agents.insert(n.to_string(), one_run(n, opts, settings)?);
    }
    Ok(LandmarkReport { by_agents, method: method(), settings: settings.clone(), options: opts.clone() })
}

pub fn run(opts: &ExperimentOptions) -> Result<LandmarkReport> {
    run_with(opts, &LandmarkSettings::default())
}
