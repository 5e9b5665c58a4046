//! Appendix H.5, the pure coordination game: two agents, actions {0, 1}, team reward
//! (0,0)=0, (0,1)=(1,0)=1, (1,1)=2, and a biased dataset made mostly of (0,1) and (1,0)
//! with rare (1,1) and (0,0). Expected outcome (paper figure "pure coordination"):
//! * the joint flow reproduces the dataset frequencies (BC has no reason to prefer (1,1));
//! * MAC-Flow's factorized one-step policies, guided by IGM critics, put the largest share
//!   of joint probability on (1,1);
//! * without the IGM value guidance (distillation only, `macflow-no-q`) the factorized
//!   policies come out near the uniform product (each agent's marginal is 50/50).
//!
//! Each table is estimated from `samples` noise draws: the joint flow's per-agent argmax
//! of the Euler-integrated one-hot relaxation, and for factorized policies the product of
//! the agents' marginals of the deployed action (argmax of the logits), since their noise
//! draws are independent.
use super::{ExperimentOptions, action_pair, argmax, dataset_table, table, train_macflow};
use crate::algo::macflow::{MacFlow, MacFlowConfig};
use crate::data::batch::DatasetSampler;
use crate::data::collect::collect;
use crate::env::MultiAgentEnv;
use crate::env::didactic::matrix::{BIASED_DEFAULT, BiasedCoordination, MatrixGame};
use crate::seeds::{Fixed, fixed};
use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct PureCoordinationReport {
    pub dataset: [[f64; 2]; 2],
    pub joint_flow: [[f64; 2]; 2],
    pub macflow: [[f64; 2]; 2],
    pub no_igm: [[f64; 2]; 2],
    /// Expected team reward of each table.
    pub returns: Returns,
    pub options: ExperimentOptions,
}

#[derive(Clone, Debug, Serialize)]
pub struct Returns {
    pub dataset: f64,
    pub joint_flow: f64,
    pub macflow: f64,
    pub no_igm: f64,
}

fn expected(t: &[[f64; 2]; 2]) -> f64 {
    t[0][1] + t[1][0] + 2.0 * t[1][1]
}

/// Product of the agents' deployed-action marginals.
fn factorized_table(algo: &MacFlow, obs: &[Vec<f64>], samples: usize, rng: &mut ChaCha8Rng) -> [[f64; 2]; 2] {
    let p1: Vec<f64> = (0..2)
        .map(|i| {
            let logits = algo.sample_one_step(i, &obs[i], samples, rng);
            logits.chunks(2).filter(|l| argmax(l) == 1).count() as f64 / samples as f64
        })
        .collect();
    let p = |i: usize, a: usize| if a == 1 { p1[i] } else { 1.0 - p1[i] };
    [[p(0, 0) * p(1, 0), p(0, 0) * p(1, 1)], [p(0, 1) * p(1, 0), p(0, 1) * p(1, 1)]]
}

pub fn run(opts: &ExperimentOptions) -> Result<PureCoordinationReport> {
    let mut env = MatrixGame::pure_coordination();
    let mut behaviour = BiasedCoordination::new(BIASED_DEFAULT)?;
    let ds = collect(&mut env, &mut behaviour, opts.dataset_episodes, opts.seed, 1, |_, _| {})?;
    let sampler = DatasetSampler::new(&ds)?;
    let dataset = dataset_table(&ds, &sampler);
    let spec = env.spec().clone();
    let obs = env.reset(0);
    let base = MacFlowConfig { hidden: opts.hidden.clone(), matmul: opts.matmul, ..MacFlowConfig::default() };
    let (macflow, _) = train_macflow(base.clone(), opts, &spec, &sampler, |_, _, _| Ok(()))?;
    let no_igm_cfg = MacFlowConfig { q_max: false, ..base };
    let (no_igm, _) = train_macflow(no_igm_cfg, opts, &spec, &sampler, |_, _, _| Ok(()))?;
    let mut rng = ChaCha8Rng::seed_from_u64(fixed(opts.seed, Fixed::ExperimentSampling));
    let flow = macflow.sample_joint_flow(&obs, opts.samples, &mut rng);
    let joint_flow = table(flow.chunks(4).map(action_pair));
    let macflow_t = factorized_table(&macflow, &obs, opts.samples, &mut rng);
    let no_igm_t = factorized_table(&no_igm, &obs, opts.samples, &mut rng);
    Ok(PureCoordinationReport {
        returns: Returns {
            dataset: expected(&dataset),
            joint_flow: expected(&joint_flow),
            macflow: expected(&macflow_t),
            no_igm: expected(&no_igm_t),
        },
        dataset,
        joint_flow,
        macflow: macflow_t,
        no_igm: no_igm_t,
        options: opts.clone(),
    })
}
