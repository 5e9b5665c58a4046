//! Appendix H.6, the XOR stress test: two agents, one continuous action each in [-1, 1],
//! reward −a₀·a₁ (best at the anti-aligned corners), and a dataset of two sharp modes
//! around (−1, +1) and (+1, −1). No per-agent value can express the coupling, so IGM
//! factorization is bound to fail here. Expected outcome: the joint flow keeps both modes;
//! the distilled factorized policies, each seeing only its own noise, lose them: their
//! independent draws spread over the square (aligned corners and centre alike), with
//! actions pulled toward the centre.
use super::{ExperimentOptions, train_macflow};
use crate::algo::macflow::MacFlowConfig;
use crate::data::batch::DatasetSampler;
use crate::data::collect::collect;
use crate::env::MultiAgentEnv;
use crate::env::didactic::xor::{Xor, XorModes, xor_mode_masses};
use anyhow::Result;
use serde::Serialize;

/// Distance from a mode within which a joint action counts for it.
pub const MODE_RADIUS: f64 = 0.5;

#[derive(Clone, Debug, Serialize)]
pub struct ModeMasses {
    /// Share of joint actions within `MODE_RADIUS` of (−1, +1).
    pub mode_neg_pos: f64,
    /// Share within `MODE_RADIUS` of (+1, −1).
    pub mode_pos_neg: f64,
    /// Everything else (the centre included).
    pub elsewhere: f64,
    /// Mean |a_i| over agents and samples: 1 at the corners, 0 at the centre.
    pub mean_abs_action: f64,
}

fn masses(pairs: &[[f64; 2]]) -> ModeMasses {
    let (a, b, e) = xor_mode_masses(pairs, MODE_RADIUS);
    let mean_abs =
        pairs.iter().map(|p| (p[0].abs() + p[1].abs()) / 2.0).sum::<f64>() / pairs.len().max(1) as f64;
    ModeMasses { mode_neg_pos: a, mode_pos_neg: b, elsewhere: e, mean_abs_action: mean_abs }
}

#[derive(Clone, Debug, Serialize)]
pub struct XorReport {
    pub dataset: ModeMasses,
    pub joint_flow: ModeMasses,
    pub macflow: ModeMasses,
    pub options: ExperimentOptions,
}

pub fn run(opts: &ExperimentOptions) -> Result<XorReport> {
    let mut env = Xor::new();
    let ds = collect(&mut env, &mut XorModes::default(), opts.dataset_episodes, opts.seed, 1, |_, _| {})?;
    let sampler = DatasetSampler::new(&ds)?;
    let dataset: Vec<[f64; 2]> =
        sampler.rows().iter().map(|&t| [ds.actions[t * 2] as f64, ds.actions[t * 2 + 1] as f64]).collect();
    let spec = env.spec().clone();
    let cfg = MacFlowConfig { hidden: opts.hidden.clone(), matmul: opts.matmul, ..MacFlowConfig::default() };
    let (algo, mut rng) = train_macflow(cfg, opts, &spec, &sampler, |_, _, _| Ok(()))?;
    let obs = env.reset(0);
    let flow = algo.sample_joint_flow(&obs, opts.samples, &mut rng);
    let joint: Vec<[f64; 2]> = flow.chunks(2).map(|p| [p[0] as f64, p[1] as f64]).collect();
    // Factorized: each agent draws its own noise, so the joint sample pairs independent draws.
    let a0 = algo.sample_one_step(0, &obs[0], opts.samples, &mut rng);
    let a1 = algo.sample_one_step(1, &obs[1], opts.samples, &mut rng);
    let factorized: Vec<[f64; 2]> =
        a0.iter().zip(&a1).map(|(&x, &y)| [x.clamp(-1.0, 1.0) as f64, y.clamp(-1.0, 1.0) as f64]).collect();
    Ok(XorReport {
        dataset: masses(&dataset),
        joint_flow: masses(&joint),
        macflow: masses(&factorized),
        options: opts.clone(),
    })
}
