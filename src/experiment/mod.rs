//! The paper's didactic results as experiments with asserted outcomes
//! (`macflow experiment <name>`); each also runs as a test at small size.
pub mod landmark;
pub mod payoff;
pub mod pure_coordination;
pub mod xor;

use crate::algo::macflow::{MacFlow, MacFlowConfig};
use crate::algo::{Algorithm, Metrics};
use crate::data::batch::DatasetSampler;
use crate::env::EnvSpec;
use crate::nn::DeviceKind;
use crate::seeds::{Fixed, fixed};
use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Size knobs shared by the experiments (the tests use small ones).
#[derive(Clone, Debug, Serialize)]
pub struct ExperimentOptions {
    pub steps: usize,
    pub hidden: Vec<usize>,
    pub batch_size: usize,
    pub dataset_episodes: usize,
    /// Noise draws used to estimate each policy's action distribution.
    pub samples: usize,
    pub seed: u64,
    #[serde(skip)]
    pub device: DeviceKind,
    /// The Dense layers' products in training (`bf16`: on the CPU's bf16 engine, AMX or AVX-512 BF16, where it has one).
    pub matmul: crate::nn::Matmul,
}

impl Default for ExperimentOptions {
    fn default() -> Self {
        ExperimentOptions {
            steps: 3000,
            hidden: vec![256, 256],
            batch_size: 64,
            dataset_episodes: 5000,
            samples: 4000,
            seed: 0,
            device: DeviceKind::Flex,
            matmul: crate::nn::Matmul::F32,
        }
    }
}

/// The experiments `macflow experiment <name>` runs.
pub const EXPERIMENTS: &[&str] = &["pure-coordination", "xor", "payoff", "landmark"];

impl ExperimentOptions {
    /// The defaults of experiment `name`: [`ExperimentOptions::default`], except the
    /// landmark game, which follows appendix H.4 (50 expert trajectories, 1000 updates).
    pub fn for_experiment(name: &str) -> Self {
        match name {
            "landmark" => ExperimentOptions {
                steps: landmark::STEPS,
                dataset_episodes: landmark::DATASET_EPISODES,
                ..Default::default()
            },
            _ => ExperimentOptions::default(),
        }
    }
}

/// Runs experiment `name` (one of [`EXPERIMENTS`]) and returns its report as JSON.
pub fn run(name: &str, opts: &ExperimentOptions) -> Result<serde_json::Value> {
    Ok(match name {
        "pure-coordination" => serde_json::to_value(pure_coordination::run(opts)?)?,
        "xor" => serde_json::to_value(xor::run(opts)?)?,
        "payoff" => serde_json::to_value(payoff::run(opts)?)?,
        "landmark" => serde_json::to_value(landmark::run(opts)?)?,
        other => anyhow::bail!("unknown experiment '{other}'; known: {}", EXPERIMENTS.join(", ")),
    })
}

/// Trains MAC-Flow from seed `opts.seed` for `opts.steps` updates on batches of
/// `opts.batch_size` drawn from `sampler`; `on_update(step, algo, metrics)` runs after
/// every update (`step` counts from 1), for experiments that look inside training.
/// Returns the trained algorithm and the training stream's generator, which evaluation
/// may continue.
pub fn train_macflow(
    cfg: MacFlowConfig,
    opts: &ExperimentOptions,
    spec: &EnvSpec,
    sampler: &DatasetSampler,
    mut on_update: impl FnMut(usize, &MacFlow, &Metrics) -> Result<()>,
) -> Result<(MacFlow, ChaCha8Rng)> {
    let mut algo = MacFlow::new(spec, cfg, opts.device, opts.seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(fixed(opts.seed, Fixed::ExperimentTraining));
    for step in 1..=opts.steps {
        let batch = sampler.sample_for(opts.batch_size, algo.batch_window(), &mut rng);
        let m = crate::nn::on_compute_pool(|| algo.update(&batch, &mut rng))?;
        on_update(step, &algo, &m)?;
    }
    Ok((algo, rng))
}

/// The frequency table `[[p00, p01], [p10, p11]]` of joint binary actions.
pub fn table(pairs: impl Iterator<Item = (usize, usize)>) -> [[f64; 2]; 2] {
    let mut t = [[0.0; 2]; 2];
    let mut n = 0.0f64;
    for (a, b) in pairs {
        t[a][b] += 1.0;
        n += 1.0;
    }
    for row in &mut t {
        for p in row.iter_mut() {
            *p /= n.max(1.0);
        }
    }
    t
}

/// Index of the largest of `row`.
pub fn argmax(row: &[f32]) -> usize {
    (0..row.len()).max_by(|&i, &j| row[i].total_cmp(&row[j])).unwrap_or(0)
}

/// The joint action of a two-agent, two-action game from one row of per-agent one-hot
/// actions (or logits, or flow outputs): each agent's argmax.
pub fn action_pair(row: &[f32]) -> (usize, usize) {
    (argmax(&row[..2]), argmax(&row[2..4]))
}

/// The joint-action frequency table of a two-agent, two-action game's dataset, over the
/// transitions `sampler` draws from.
pub fn dataset_table(ds: &crate::data::Dataset, sampler: &DatasetSampler) -> [[f64; 2]; 2] {
    table(sampler.rows().iter().map(|&t| action_pair(&ds.actions[t * 4..t * 4 + 4])))
}
