//! Offline training runs: `macflow train`. A run directory holds `metrics.csv` (update
//! statistics every `log_every` updates), `evals.csv` (evaluation returns),
//! `learning_curve.png`, `checkpoint.safetensors` (the latest weights) and `report.json`
//! (the final figures); every file is written atomically.
//!
//! Every evaluation is also a resume point: the networks and the optimizers' state go to
//! `resume/`, then `train_state.json` (the run's options and the step) commits them, and
//! the random stream restarts from the step ([`crate::seeds`]). `--resume` continues a
//! killed run from there, and its files end as an uninterrupted run's.
use crate::algo::{self, Algorithm, Metrics};
use crate::data::Dataset;
use crate::data::batch::DatasetSampler;
use crate::env::{EnvOptions, make_env};
use crate::eval::{EvalLog, EvalPhase, EvalResult, EvalRow, evaluate_greedy};
use crate::fsutil::atomic_write;
use crate::nn::DeviceKind;
use anyhow::{Context, Result, bail, ensure};
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub algo: String,
    pub env: String,
    pub dataset: PathBuf,
    pub steps: usize,
    pub seed: u64,
    pub batch_size: usize,
    pub eval_every: usize,
    pub eval_episodes: usize,
    pub log_every: usize,
    pub out: PathBuf,
    pub device: DeviceKind,
    /// JSON object of algorithm config overrides.
    pub overrides: Option<serde_json::Value>,
    pub agent_obsk: usize,
    pub progress: bool,
    /// Continue the run in `out` from its last resume point (start it if `out` has none).
    pub resume: bool,
}

impl TrainOptions {
    /// What a resumed run must agree on with the run it continues.
    fn identity(&self) -> serde_json::Value {
        serde_json::json!({
            "algo": self.algo,
            "env": self.env,
            "dataset": self.dataset,
            "steps": self.steps,
            "seed": self.seed,
            "batch_size": self.batch_size,
            "eval_every": self.eval_every,
            "eval_episodes": self.eval_episodes,
            "log_every": self.log_every,
            "device": self.device.name(),
            "overrides": self.overrides,
            "agent_obsk": self.agent_obsk,
        })
    }
}

/// `train_state.json`: the commit point of a resume point.
#[derive(Debug, Serialize, serde::Deserialize)]
struct TrainState {
    options: serde_json::Value,
    step: usize,
    update_seconds: f64,
    /// Wall time up to this resume point, over the run's earlier segments too.
    #[serde(default)]
    seconds: f64,
}

const TRAIN_STATE: &str = "train_state.json";

fn resume_files(out: &Path, step: usize) -> (PathBuf, PathBuf) {
    let dir = out.join("resume");
    (
        dir.join(format!("networks-{step:09}.safetensors")),
        dir.join(format!("optimizers-{step:09}.safetensors")),
    )
}

/// Writes a resume point after `step` updates (networks, optimizers, then the state that
/// names them) and removes the previous one's files.
fn save_resume_point(out: &Path, algo: &dyn Algorithm, state: &TrainState) -> Result<()> {
    let (networks, optimizers) = resume_files(out, state.step);
    std::fs::create_dir_all(out.join("resume"))?;
    crate::algo::checkpoint::save_optimizers(&algo.optimizers(), state.step as u64, &optimizers)?;
    algo.save(&networks)?;
    atomic_write(&out.join(TRAIN_STATE), serde_json::to_string_pretty(state)?.as_bytes())?;
    for e in std::fs::read_dir(out.join("resume"))?.flatten() {
        if e.path() != networks && e.path() != optimizers {
            let _ = std::fs::remove_file(e.path());
        }
    }
    Ok(())
}

/// The file name of [`MetricsLog`] in a run directory.
pub(crate) const METRICS_FILE: &str = "metrics.csv";

/// `<run>/metrics.csv`: the algorithm's statistics (losses, Q means) every `log_every`
/// updates, a row per logged update; what `macflow train` and a graph's learner both write.
/// Rewritten whole and atomically at each row, so a kill leaves the previous file.
pub(crate) struct MetricsLog {
    path: PathBuf,
    rows: Vec<Metrics>,
    steps: Vec<usize>,
}

impl MetricsLog {
    /// The log of `run_dir` with its rows up to update `step` (a run resumed at `step`
    /// continues from them; 0 starts a new log).
    pub(crate) fn open(run_dir: &Path, step: usize) -> Result<Self> {
        let path = run_dir.join(METRICS_FILE);
        let mut log = MetricsLog { path, rows: Vec::new(), steps: Vec::new() };
        if step == 0 || !log.path.exists() {
            return Ok(log);
        }
        let mut reader =
            csv::Reader::from_path(&log.path).with_context(|| format!("{}", log.path.display()))?;
        let headers = reader.headers()?.clone();
        for record in reader.records() {
            let record = record.with_context(|| format!("{}", log.path.display()))?;
            let at: usize = record[0]
                .parse()
                .with_context(|| format!("{}: step {:?}", log.path.display(), &record[0]))?;
            if at > step {
                break;
            }
            let mut row = Metrics::new();
            for (key, value) in headers.iter().zip(record.iter()).skip(1) {
                if !value.is_empty() {
                    row.insert(
                        key.to_string(),
                        value.parse().with_context(|| format!("{}: {key}", log.path.display()))?,
                    );
                }
            }
            log.rows.push(row);
            log.steps.push(at);
        }
        Ok(log)
    }

    /// Appends the statistics of update `step` and rewrites the file.
    pub(crate) fn push(&mut self, step: usize, metrics: Metrics) -> Result<()> {
        self.rows.push(metrics);
        self.steps.push(step);
        let mut keys: Vec<&String> = self.rows.iter().flat_map(|r| r.keys()).collect();
        keys.sort();
        keys.dedup();
        let mut s = format!("step,{}\n", keys.iter().map(|k| k.as_str()).collect::<Vec<_>>().join(","));
        for (row, step) in self.rows.iter().zip(&self.steps) {
            let vals: Vec<String> =
                keys.iter().map(|k| row.get(*k).map(|v| format!("{v}")).unwrap_or_default()).collect();
            s.push_str(&format!("{step},{}\n", vals.join(",")));
        }
        atomic_write(&self.path, s.as_bytes())
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    pub algo: String,
    pub env: String,
    pub dataset: String,
    /// The SHA-256 of the dataset's transitions ([`crate::data::Dataset::data_sha256`]), so
    /// a result names the exact data it was trained on.
    pub data_sha256: String,
    pub dataset_mean_return: f64,
    pub steps: usize,
    pub seed: u64,
    pub device: String,
    pub final_eval: EvalResult,
    pub evals: Vec<EvalRow>,
    pub final_metrics: Metrics,
    /// Wall time of the run, over all its segments when it was resumed (the work redone
    /// after a kill, from the last resume point on, is not counted).
    pub seconds: f64,
    pub ms_per_update: f64,
    /// The CPU the run trained on ([`crate::bench::machine`]).
    pub machine: String,
    /// The engine that ran bf16 products here ([`crate::nn::bf16_matmul::engine_name`]:
    /// `amx`, `avx512-bf16` or `none`; with none, a `matmul = "bf16"` config trained with
    /// f32 products).
    pub bf16_engine: String,
}

/// Refuses to reuse a run directory that already holds a run.
fn prepare_out(out: &Path) -> Result<()> {
    if out.join("report.json").exists() || out.join("checkpoint.safetensors").exists() {
        bail!(
            "{} already holds a run (report.json or checkpoint.safetensors); choose another --out",
            out.display()
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create run directory {}", out.display()))
}

/// The column `metric` of the run's `metrics.csv` as `(step, value)` rows (rows without
/// it left out), or `None` if the algorithm logs no such statistic.
pub fn metric_series(run_dir: &Path, metric: &str) -> Result<Option<Vec<(f64, f64)>>> {
    let path = run_dir.join(METRICS_FILE);
    let mut reader =
        ::csv::Reader::from_path(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let Some(col) = reader.headers()?.iter().position(|h| h == metric) else { return Ok(None) };
    let mut out = Vec::new();
    for (i, row) in reader.records().enumerate() {
        let row = row.with_context(|| format!("{}: row {}", path.display(), i + 1))?;
        if let (Some(step), Some(v)) = (row.get(0), row.get(col).filter(|v| !v.is_empty())) {
            out.push((step.parse()?, v.parse()?));
        }
    }
    Ok(Some(out))
}

pub fn train(opts: &TrainOptions) -> Result<TrainReport> {
    ensure!(opts.steps > 0, "--steps must be at least 1");
    ensure!(opts.batch_size > 0, "--batch-size must be at least 1");
    ensure!(opts.eval_episodes > 0, "--eval-episodes must be at least 1");
    let mut env = make_env(&opts.env, &EnvOptions { agent_obsk: opts.agent_obsk })?;
    let ds = Dataset::load_for(&opts.dataset, env.spec())?;
    let mut algo = algo::make(&opts.algo, env.spec(), opts.device, opts.seed, opts.overrides.as_ref())?;
    let sampler = DatasetSampler::new(&ds).with_context(|| format!("dataset {}", opts.dataset.display()))?;
    let _claim = crate::fsutil::lock_dir(&opts.out, "macflow train")?;
    let state_path = opts.out.join(TRAIN_STATE);
    ensure!(
        !(opts.resume && opts.out.join("report.json").exists()),
        "{} holds a finished run (report.json); nothing to resume",
        opts.out.display()
    );
    let resumed: Option<TrainState> = if opts.resume && state_path.exists() {
        let text = std::fs::read_to_string(&state_path)?;
        let state: TrainState =
            serde_json::from_str(&text).with_context(|| format!("{}", state_path.display()))?;
        ensure!(
            state.options == opts.identity(),
            "{} was started with other options: {} (now {})",
            opts.out.display(),
            state.options,
            opts.identity()
        );
        Some(state)
    } else {
        prepare_out(&opts.out)?;
        None
    };
    let first = resumed.as_ref().map_or(0, |s| s.step);
    if let Some(state) = &resumed {
        let (networks, optimizers) = resume_files(&opts.out, state.step);
        algo.load(&networks).with_context(|| format!("resume {}", opts.out.display()))?;
        algo.resume_at(state.step as u64);
        ensure!(
            crate::algo::checkpoint::load_optimizers(
                &mut algo.optimizers_mut(),
                state.step as u64,
                &optimizers
            )?,
            "{}: no optimizer state for step {}",
            optimizers.display(),
            state.step
        );
    }
    // The stream restarts at every resume point, so a resumed run draws what an
    // uninterrupted one does.
    let mut rng = crate::seeds::rng(opts.seed, crate::seeds::Stream::Learner, first as u64);
    let eval_every = if opts.eval_every == 0 { opts.steps } else { opts.eval_every };
    let log_every = opts.log_every.max(1);
    let bar = if opts.progress {
        indicatif::ProgressBar::new(opts.steps as u64).with_style(
            indicatif::ProgressStyle::with_template("train {bar:30} {pos}/{len} {per_sec} eta {eta} {msg}")
                .expect("template"),
        )
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut metrics = MetricsLog::open(&opts.out, first)?;
    let mut evals = EvalLog::open(&opts.out)?;
    evals.keep_until(first as u64)?;
    let mut last = Metrics::new();
    let start = std::time::Instant::now();
    let mut update_seconds = resumed.as_ref().map_or(0.0, |s| s.update_seconds);
    let seconds_before = resumed.as_ref().map_or(0.0, |s| s.seconds);
    let mut final_eval = None;
    bar.set_position(first as u64);
    for step in first + 1..=opts.steps {
        let batch = sampler.sample_for(opts.batch_size, algo.batch_window(), &mut rng);
        let t0 = std::time::Instant::now();
        last = crate::nn::on_compute_pool(|| algo.update(&batch, &mut rng))?;
        update_seconds += t0.elapsed().as_secs_f64();
        crate::algo::ensure_finite(&last, "training", step as u64)?;
        if step % log_every == 0 || step == opts.steps {
            metrics.push(step, last.clone())?;
        }
        if step % eval_every == 0 || step == opts.steps {
            let r = evaluate_greedy(
                algo.as_mut(),
                env.as_mut(),
                opts.eval_episodes,
                crate::seeds::seed_of(opts.seed, crate::seeds::Stream::Evaluation, 0),
            )?;
            bar.set_message(format!("return {:.2} ± {:.2}", r.mean_return, r.std_return));
            evals.push(EvalRow::new(EvalPhase::Offline, step as u64, 0, &r))?;
            algo.save(&opts.out.join("checkpoint.safetensors"))?;
            if step < opts.steps {
                let seconds = seconds_before + start.elapsed().as_secs_f64();
                let state = TrainState { options: opts.identity(), step, update_seconds, seconds };
                save_resume_point(&opts.out, algo.as_ref(), &state)?;
                rng = crate::seeds::rng(opts.seed, crate::seeds::Stream::Learner, step as u64);
            }
            crate::plot::learning_curve(
                &opts.out.join("learning_curve.png"),
                &format!("{} on {}", opts.algo, opts.env),
                "gradient step",
                &evals.curve(),
                None,
            )?;
            final_eval = Some(r);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let report = TrainReport {
        algo: opts.algo.clone(),
        env: opts.env.clone(),
        dataset: opts.dataset.display().to_string(),
        data_sha256: Dataset::data_sha256(&opts.dataset)?,
        dataset_mean_return: ds.meta.mean_return,
        steps: opts.steps,
        seed: opts.seed,
        device: opts.device.name().into(),
        final_eval: final_eval.expect("the last step evaluates"),
        evals: evals.rows().to_vec(),
        final_metrics: last,
        seconds: seconds_before + start.elapsed().as_secs_f64(),
        ms_per_update: update_seconds * 1e3 / opts.steps as f64,
        machine: crate::bench::machine(),
        bf16_engine: crate::nn::bf16_matmul::engine_name().into(),
    };
    atomic_write(&opts.out.join("report.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    // Finished: the resume point is no longer needed.
    let _ = std::fs::remove_dir_all(opts.out.join("resume"));
    let _ = std::fs::remove_file(&state_path);
    Ok(report)
}

/// `macflow eval`: loads a checkpoint (its header says which algorithm and env spec) and
/// evaluates it.
pub fn eval_checkpoint(
    path: &Path,
    env_id: &str,
    episodes: usize,
    seed: u64,
    device: DeviceKind,
    agent_obsk: usize,
) -> Result<EvalResult> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    let header =
        algo::checkpoint::read_header(&bytes).with_context(|| format!("checkpoint {}", path.display()))?;
    let mut env = make_env(env_id, &EnvOptions { agent_obsk })?;
    if header.spec != algo::checkpoint_spec(&header.algo, env.spec()) {
        bail!(
            "checkpoint {} was trained on '{}', not on '{}' (or with another observation layout)",
            path.display(),
            header.spec.id,
            env_id
        );
    }
    let mut algo: Box<dyn Algorithm> = algo::make(&header.algo, env.spec(), device, 0, Some(&header.config))?;
    algo.load(path)?;
    evaluate_greedy(algo.as_mut(), env.as_mut(), episodes, seed)
}

/// A trained checkpoint acting as a dataset's behaviour policy (`macflow collect --policy <checkpoint>`).
pub struct CheckpointPolicy {
    algo: Box<dyn Algorithm>,
    source: String,
}

impl CheckpointPolicy {
    pub fn load(path: &Path, spec: &crate::env::EnvSpec, device: DeviceKind) -> Result<Self> {
        Self::load_with(path, spec, device, None)
    }

    /// [`CheckpointPolicy::load`] with fields of the checkpoint's algorithm config
    /// replaced, e.g. `{"exploration_noise": 0.1}` for MATD3's behaviour noise.
    pub fn load_with(
        path: &Path,
        spec: &crate::env::EnvSpec,
        device: DeviceKind,
        overrides: Option<&serde_json::Value>,
    ) -> Result<Self> {
        let algo = load_checkpoint(path, spec, device, overrides)?;
        let source = format!("checkpoint {} ({})", path.display(), algo.name());
        Ok(CheckpointPolicy { algo, source })
    }
}

/// The algorithm a checkpoint holds (its header names it and its config), checked against
/// an env of `spec`, built with the config's fields of `overrides` replaced, and loaded.
pub fn load_checkpoint(
    path: &Path,
    spec: &crate::env::EnvSpec,
    device: DeviceKind,
    overrides: Option<&serde_json::Value>,
) -> Result<Box<dyn Algorithm>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    let header =
        algo::checkpoint::read_header(&bytes).with_context(|| format!("checkpoint {}", path.display()))?;
    header
        .check(&header.algo, &algo::checkpoint_spec(&header.algo, spec))
        .with_context(|| format!("checkpoint {}", path.display()))?;
    let mut config = header.config.clone();
    if let (Some(c), Some(o)) = (config.as_object_mut(), overrides.and_then(|o| o.as_object())) {
        c.extend(o.clone());
    }
    let mut algo = algo::make(&header.algo, spec, device, 0, Some(&config))
        .with_context(|| format!("checkpoint {}", path.display()))?;
    algo.load(path)?;
    Ok(algo)
}

impl crate::env::BehaviourPolicy for CheckpointPolicy {
    fn describe(&self) -> String {
        self.source.clone()
    }
    fn act(
        &mut self,
        env: &dyn crate::env::MultiAgentEnv,
        rng: &mut rand_chacha::ChaCha8Rng,
    ) -> Vec<crate::env::Action> {
        let n = env.spec().n_agents();
        let legal: Vec<Option<Vec<bool>>> = (0..n).map(|i| env.legal_actions(i)).collect();
        // The checkpoint was checked against this env's spec when loaded, so acting on its
        // observations cannot fail on shapes.
        self.algo.act_all(&env.observations(), &legal, rng).expect("checkpoint policy acts on its own env")
    }
}
