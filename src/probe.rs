//! `macflow probe`: the statistics an update logs (its losses, Q values, penalties), taken
//! at a checkpoint's parameters on fresh batches of a dataset, averaged over the batches.
//! It reads where a finished run's critic stands without training it further: each batch
//! restores the checkpoint into the algorithm and runs one update on a copy that is then
//! dropped, so nothing is written. The terms an update computes before its first optimizer
//! step are the checkpoint's exactly; the later ones see the earlier steps. The critic's
//! terms are the checkpoint's in MACQL, OMAR and MATD3+BC (the critic steps first) and in
//! ICQ and OMIGA (the actor steps first, but their in-sample critic losses do not involve
//! it); in MAC-Flow (Algorithm 1's order) the flow steps first, and the critic's target
//! takes its next actions from the flow one step on.
use crate::algo::Metrics;
use crate::data::Dataset;
use crate::data::batch::DatasetSampler;
use crate::env::{EnvOptions, make_env};
use crate::nn::DeviceKind;
use anyhow::{Context, Result, ensure};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug)]
pub struct ProbeOptions {
    pub checkpoint: PathBuf,
    pub env: String,
    pub agent_obsk: usize,
    pub dataset: PathBuf,
    pub batches: usize,
    pub batch_size: usize,
    pub seed: u64,
    pub device: DeviceKind,
}

/// One statistic over the probe's batches.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Statistic {
    pub mean: f64,
    /// Population standard deviation over the batches.
    pub std: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ProbeReport {
    pub algo: String,
    pub checkpoint: String,
    pub dataset: String,
    pub batches: usize,
    pub batch_size: usize,
    pub seed: u64,
    pub metrics: BTreeMap<String, Statistic>,
}

pub fn probe(opts: &ProbeOptions) -> Result<ProbeReport> {
    ensure!(opts.batches > 0, "--batches must be at least 1");
    ensure!(opts.batch_size > 0, "--batch-size must be at least 1");
    let path = &opts.checkpoint;
    let env = make_env(&opts.env, &EnvOptions { agent_obsk: opts.agent_obsk })?;
    let mut algo = crate::train::load_checkpoint(path, env.spec(), opts.device, None)
        .with_context(|| format!("--env {}", opts.env))?;
    let ds = Dataset::load_for(&opts.dataset, env.spec())?;
    let sampler = DatasetSampler::new(&ds).with_context(|| format!("dataset {}", opts.dataset.display()))?;
    let mut rng = crate::seeds::rng(opts.seed, crate::seeds::Stream::Learner, 0);
    let mut rows: Vec<Metrics> = Vec::with_capacity(opts.batches);
    for i in 0..opts.batches {
        if i > 0 {
            algo.load(path)?; // undo the previous batch's update
        }
        let batch = sampler.sample_for(opts.batch_size, algo.batch_window(), &mut rng);
        rows.push(crate::nn::on_compute_pool(|| algo.update(&batch, &mut rng))?);
    }
    Ok(ProbeReport {
        algo: algo.name().to_string(),
        checkpoint: path.display().to_string(),
        dataset: opts.dataset.display().to_string(),
        batches: opts.batches,
        batch_size: opts.batch_size,
        seed: opts.seed,
        metrics: summarize(&rows),
    })
}

/// Mean and population std of every metric over the rows (a metric missing from a row is
/// left out of that row's count).
pub fn summarize(rows: &[Metrics]) -> BTreeMap<String, Statistic> {
    let mut values: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for row in rows {
        for (k, &v) in row {
            values.entry(k.clone()).or_default().push(v);
        }
    }
    values
        .into_iter()
        .map(|(k, v)| {
            let n = v.len() as f64;
            let mean = v.iter().sum::<f64>() / n;
            let std = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
            (k, Statistic { mean, std })
        })
        .collect()
}

/// The report as an aligned text table, one metric per line.
pub fn render(report: &ProbeReport) -> String {
    let width = report.metrics.keys().map(String::len).max().unwrap_or(0);
    let mut out = format!(
        "{} at {} on {} ({} batches of {}, seed {})\n",
        report.algo, report.checkpoint, report.dataset, report.batches, report.batch_size, report.seed
    );
    for (k, s) in &report.metrics {
        out.push_str(&format!("  {k:<width$}  {:>12.4} ± {:.4}\n", s.mean, s.std));
    }
    out
}

/// Writes the report as JSON to `path` (atomically), for `--json`.
pub fn write_json(report: &ProbeReport, path: &Path) -> Result<()> {
    crate::fsutil::atomic_write(path, serde_json::to_string_pretty(report)?.as_bytes())
}
