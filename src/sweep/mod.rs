//! Benchmark sweeps: `macflow sweep <sweep.toml>` trains a grid of algorithms × datasets ×
//! seeds at one shared budget, and `macflow sweep report <out>` aggregates it into the
//! paper's kind of table (seeds' mean ± two standard deviations per dataset and
//! algorithm).
//!
//! Each cell is an ordinary `macflow train` run (a child process) in
//! `<out>/<dataset>/<algo>/seed<k>/`, started with `--resume`: a finished cell (it has
//! `report.json`) is skipped, a cell killed halfway continues from its last evaluation
//! and ends as an uninterrupted run ([`crate::train`]). In an offline-to-online sweep
//! (`[budget.online]`) each cell is instead a `macflow run` process graph (env, one actor
//! per agent, learner) written to the cell's `graph.toml`, continued with
//! `macflow run --resume` when it was cut short ([`crate::runtime::supervisor::resume`]),
//! and the report compares the returns at the end of each phase. A cell that fails writes
//! `failed.json` with its error and the sweep goes on; a later call retries it. The grid
//! as resolved (dataset files, envs, overrides) is `<out>/sweep.json`, which the report
//! reads.
//!
//! This file holds the sweep file and the grid it resolves to; `run.rs` trains the
//! cells, `report.rs` aggregates them.
pub mod final_eval;
mod report;
mod run;

pub use report::{Entry, O2oEntry, Results, Scores, SweepSource, mean_two_std, report, report_merged};
pub use run::{run, threads_per_cell};

use crate::fsutil::atomic_write;
use anyhow::{Context, Result, bail, ensure};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A sweep file (`configs/sweeps/*.toml`); every key is documented in docs/sweeps.md.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    /// Where the cells go.
    pub out: PathBuf,
    /// Seeds of every cell.
    pub seeds: Vec<u64>,
    /// `scenario/kind` (resolved through `<data_dir>/<scenario>/datasets.json`) or a path
    /// to a dataset file.
    pub datasets: Vec<String>,
    /// Folder of the `scenario/kind` datasets.
    #[serde(default = "default_data_dir")]
    pub data_dir: PathBuf,
    pub budget: Budget,
    pub algos: Vec<AlgoEntry>,
    #[serde(default)]
    pub report: ReportOptions,
}

/// What the report draws besides the table and the evaluation curves (`[report]`).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportOptions {
    /// Columns of the cells' `metrics.csv` (e.g. `q_mean`, `critic_loss`) drawn per dataset
    /// over updates, each algorithm's mean over seeds with a band of ± one standard
    /// deviation: `metric-<dataset>-<metric>.png` (an algorithm that does not log the
    /// statistic is left out).
    #[serde(default)]
    pub metrics: Vec<String>,
    /// Also report normalized scores `100 × (S − S_random) / (S_expert − S_random)`, with
    /// each dataset's reference returns from its `datasets.json` ([`Reference`]).
    #[serde(default)]
    pub normalize: bool,
    /// With N > 0, `macflow sweep` evaluates each finished cell's final checkpoint again
    /// over N episodes, the same N for every cell ([`final_eval`]), and the report adds
    /// that table (training cells only).
    #[serde(default)]
    pub final_episodes: usize,
    /// A published table's figures for the same datasets and columns, shown beside the
    /// sweep's own (`[report.paper]`).
    #[serde(default)]
    pub paper: Option<PaperTable>,
}

/// Figures a paper reports for some of a sweep's datasets and columns: `results.md` shows
/// them as a table of their own, laid out as the sweep's, since the paper's datasets and
/// budget differ and only the ordering of the algorithms compares.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTable {
    /// Where the figures come from and what they are (table, score, seeds, budget).
    pub source: String,
    /// Per dataset (as in `datasets`), per column name: `[mean, two standard deviations]`.
    pub scores: BTreeMap<String, BTreeMap<String, [f64; 2]>>,
}

fn default_data_dir() -> PathBuf {
    PathBuf::from("data")
}

/// The budget every cell shares.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// Gradient updates per cell.
    pub steps: usize,
    /// Updates between evaluations (each is also a resume point).
    pub eval_every: usize,
    pub eval_episodes: usize,
    pub batch_size: usize,
    /// Hidden sizes of every network (else each algorithm's default).
    #[serde(default)]
    pub hidden: Option<Vec<usize>>,
    #[serde(default = "default_log_every")]
    pub log_every: usize,
    /// Present: an offline-to-online sweep, `steps` offline updates then this online phase.
    #[serde(default)]
    pub online: Option<Online>,
}

/// The online phase every cell of an offline-to-online sweep shares (`[budget.online]`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Online {
    /// Env steps of online fine-tuning.
    pub steps: usize,
    /// Further keys of the graph's `[phases]` (`lockstep`, `learning_starts`,
    /// `updates_per_step`, `offline_fraction`, ...); the ones `[budget]` sets are refused.
    #[serde(default)]
    pub phases: toml::Table,
    /// The graph's `[runtime]`.
    #[serde(default)]
    pub runtime: toml::Table,
}

/// The graph's `[phases]` keys an offline-to-online sweep sets from `[budget]`.
const BUDGET_PHASES: [&str; 6] =
    ["offline_steps", "online_steps", "batch_size", "eval_every", "eval_episodes", "log_every"];

fn default_log_every() -> usize {
    1000
}

/// One column of the table: an algorithm with optional config overrides.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlgoEntry {
    /// `macflow algo` name (see `macflow train --help`).
    pub algo: String,
    /// The column's name and folder (default: `algo`).
    #[serde(default)]
    pub name: Option<String>,
    /// Fields of the algorithm's config to override.
    #[serde(default)]
    pub config: toml::Table,
}

impl AlgoEntry {
    /// The column's name: `name`, or the algorithm's.
    pub fn column(&self) -> &str {
        self.name.as_deref().unwrap_or(&self.algo)
    }
}

impl SweepFile {
    /// `[report.paper]` names only the sweep's datasets and columns; the error names the
    /// key (after `at`, the file).
    pub fn check_paper(&self, at: &str) -> Result<()> {
        let Some(paper) = &self.report.paper else { return Ok(()) };
        for (ds, columns) in &paper.scores {
            ensure!(
                self.datasets.contains(ds),
                "{at}: report.paper.scores.{ds:?}: not one of the sweep's datasets"
            );
            if let Some(c) = columns.keys().find(|c| !self.algos.iter().any(|a| a.column() == c.as_str())) {
                bail!("{at}: report.paper.scores.{ds:?}.{c}: not one of the sweep's columns");
            }
        }
        Ok(())
    }
}

/// The grid as resolved: `<out>/sweep.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Grid {
    pub source: PathBuf,
    /// The sweep file's `out`.
    pub out: PathBuf,
    pub budget: Budget,
    pub datasets: Vec<DatasetCell>,
    pub algos: Vec<AlgoCell>,
    pub seeds: Vec<u64>,
    #[serde(default)]
    pub report: ReportOptions,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DatasetCell {
    /// As written in the sweep file.
    pub name: String,
    pub file: PathBuf,
    pub env: String,
    pub agent_obsk: usize,
    /// The dataset's own mean episode return.
    pub mean_return: f64,
    /// The SHA-256 of the dataset's transitions ([`crate::data::Dataset::data_sha256`]): a
    /// sweep folder's cells are only ever aggregated over the same data ("" in a
    /// `sweep.json` written before the field existed).
    #[serde(default)]
    pub data_sha256: String,
    /// The scenario's reference returns, for a `scenario/kind` dataset whose
    /// `datasets.json` has them.
    #[serde(default)]
    pub reference: Option<Reference>,
}

/// The returns a normalized score is measured between (D4RL's convention, which the paper
/// uses for MPE): the uniform random policy's and the Expert checkpoint's mean evaluation
/// returns (exploration off) over `episodes` episodes, `references` in `datasets.json`
/// ([`crate::datasets::References`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reference {
    pub random: f64,
    pub expert: f64,
    /// 0 in a `sweep.json` written before the references had episodes of their own (they
    /// were then the behaviour run's evaluations).
    #[serde(default)]
    pub episodes: usize,
}

impl Reference {
    /// `100 × (score − random) / (expert − random)`: 0 is the random policy, 100 the expert.
    pub fn normalize(&self, score: f64) -> f64 {
        100.0 * (score - self.random) / (self.expert - self.random)
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AlgoCell {
    pub name: String,
    pub algo: String,
    /// The overrides passed to `macflow train --config` (with the budget's hidden sizes).
    pub overrides: serde_json::Value,
}

impl AlgoCell {
    /// Whether the column asks for bf16 products (`matmul` or `critic_matmul`).
    pub fn asks_bf16(&self) -> bool {
        ["matmul", "critic_matmul"]
            .iter()
            .any(|k| self.overrides.get(*k).and_then(|v| v.as_str()) == Some("bf16"))
    }
}

impl Grid {
    /// Reads and checks a sweep file: unknown keys, algorithms, datasets and override keys,
    /// and an empty seed list are errors naming the file and key, before anything runs.
    pub fn load(path: &Path) -> Result<Grid> {
        let at = path.display();
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read sweep file {at}"))?;
        let file: SweepFile = toml::from_str(&text).with_context(|| format!("sweep file {at}"))?;
        ensure!(!file.seeds.is_empty(), "{at}: `seeds` is empty");
        ensure!(!file.datasets.is_empty(), "{at}: `datasets` is empty");
        ensure!(!file.algos.is_empty(), "{at}: no [[algos]]");
        let b = &file.budget;
        ensure!(
            b.steps > 0 && b.eval_every > 0 && b.eval_episodes > 0 && b.batch_size > 0,
            "{at}: [budget] values must be positive"
        );
        let datasets = file
            .datasets
            .iter()
            .map(|name| {
                resolve_dataset(name, &file.data_dir).with_context(|| format!("{at}: datasets: {name:?}"))
            })
            .collect::<Result<Vec<_>>>()?;
        // Building each algorithm for the first dataset's env checks its name and every
        // override key.
        let env = crate::env::make_env(
            &datasets[0].env,
            &crate::env::EnvOptions { agent_obsk: datasets[0].agent_obsk },
        )?;
        let mut algos = Vec::new();
        for (i, a) in file.algos.iter().enumerate() {
            let name = a.column().to_string();
            ensure!(
                !name.is_empty() && !name.contains('/') && algos.iter().all(|c: &AlgoCell| c.name != name),
                "{at}: algos[{i}].name {name:?} is empty, has a '/' or is used twice"
            );
            let mut overrides = serde_json::to_value(&a.config)?;
            if let Some(h) = &b.hidden {
                overrides["hidden"] = serde_json::json!(h);
            }
            crate::algo::make(&a.algo, env.spec(), crate::nn::DeviceKind::Flex, 0, Some(&overrides))
                .with_context(|| format!("{at}: algos[{i}] ({})", a.algo))?;
            algos.push(AlgoCell { name, algo: a.algo.clone(), overrides });
        }
        if file.report.normalize
            && let Some(ds) = datasets.iter().find(|d| d.reference.is_none())
        {
            bail!(
                "{at}: report.normalize: dataset {:?} has no reference returns (a `scenario/kind` \
                 dataset whose datasets.json has `references`, which `macflow dataset make` evaluates \
                 once the Expert exists: run it again on the recipe)",
                ds.name
            );
        }
        file.check_paper(&at.to_string())?;
        ensure!(
            b.online.is_none() || file.report.final_episodes == 0,
            "{at}: report.final_episodes: offline-to-online cells are evaluated in their graphs only"
        );
        if let Some(online) = &b.online {
            ensure!(online.steps > 0, "{at}: budget.online.steps must be positive");
            if let Some(k) = BUDGET_PHASES.iter().find(|k| online.phases.contains_key(**k)) {
                bail!("{at}: budget.online.phases.{k} is set by [budget]; remove it");
            }
        }
        let grid = Grid {
            source: path.to_path_buf(),
            out: file.out.clone(),
            budget: file.budget.clone(),
            datasets,
            algos,
            seeds: file.seeds,
            report: file.report.clone(),
        };
        if grid.budget.online.is_some() {
            // Every column's graph is checked as `macflow run` would check it (an unknown
            // phases key, an algorithm that cannot fine-tune online, ...).
            for cell in grid.cells(&grid.out).iter().filter(|c| c.dataset == 0 && c.seed == grid.seeds[0]) {
                let what =
                    format!("{at}: algos[{}] ({}) as a process graph", cell.algo, grid.algos[cell.algo].name);
                let graph: crate::runtime::graph::Graph =
                    toml::Value::Table(grid.cell_graph(cell)?).try_into().with_context(|| what.clone())?;
                graph.validate(path).with_context(|| what.clone())?;
            }
        }
        Ok(grid)
    }

    /// The columns that ask for bf16 products (`matmul` or `critic_matmul`) while this CPU
    /// has no bf16 engine, so they would train with f32 products.
    pub fn bf16_without_engine(&self) -> Vec<&str> {
        if crate::nn::bf16_matmul::available() {
            return vec![];
        }
        self.algos.iter().filter(|a| a.asks_bf16()).map(|a| a.name.as_str()).collect()
    }

    /// The process graph of an offline-to-online cell (its `graph.toml`): the cell's env,
    /// dataset, algorithm and seed, `[budget]`'s phases and `[budget.online]`'s.
    pub fn cell_graph(&self, cell: &Cell) -> Result<toml::Table> {
        let (ds, algo, b) = (&self.datasets[cell.dataset], &self.algos[cell.algo], &self.budget);
        let online = b.online.as_ref().context("not an offline-to-online sweep")?;
        let int = |v: usize| toml::Value::Integer(v as i64);
        let mut phases = online.phases.clone();
        for (k, v) in BUDGET_PHASES.iter().zip([
            b.steps,
            online.steps,
            b.batch_size,
            b.eval_every,
            b.eval_episodes,
            b.log_every,
        ]) {
            phases.insert(k.to_string(), int(v));
        }
        // Each evaluation is also a resume point, as in a training cell.
        phases.entry("checkpoint_every").or_insert(int(b.eval_every));
        let mut dataset = toml::Table::new();
        dataset.insert("path".into(), ds.file.display().to_string().into());
        let mut g = toml::Table::new();
        g.insert("name".into(), format!("{}-seed{}", algo.name, cell.seed).into());
        g.insert("env".into(), ds.env.clone().into());
        g.insert("agent_obsk".into(), int(ds.agent_obsk));
        g.insert("algo".into(), algo.algo.clone().into());
        g.insert("algo_config".into(), toml::Value::try_from(&algo.overrides).context("algo config")?);
        g.insert("seed".into(), toml::Value::Integer(cell.seed as i64));
        g.insert("out".into(), cell.dir.display().to_string().into());
        g.insert("dataset".into(), dataset.into());
        g.insert("phases".into(), phases.into());
        g.insert("runtime".into(), online.runtime.clone().into());
        Ok(g)
    }

    /// Every cell, seed-major, then dataset, then algorithm: a grid cut short holds whole
    /// tables of its first seeds rather than every seed of its first datasets.
    pub fn cells(&self, out: &Path) -> Vec<Cell> {
        let mut cells = Vec::new();
        for &seed in &self.seeds {
            for (d, ds) in self.datasets.iter().enumerate() {
                for (a, algo) in self.algos.iter().enumerate() {
                    let dir = out.join(folder(&ds.name)).join(&algo.name).join(format!("seed{seed}"));
                    let graph = self.budget.online.is_some();
                    cells.push(Cell { dataset: d, algo: a, seed, dir, graph });
                }
            }
        }
        cells
    }
}

/// A dataset's folder in the sweep: `scenario/kind` as it is, a file by its stem.
fn folder(name: &str) -> PathBuf {
    let p = Path::new(name);
    if p.extension().is_some() { PathBuf::from(p.file_stem().unwrap_or_default()) } else { p.to_path_buf() }
}

fn resolve_dataset(name: &str, data_dir: &Path) -> Result<DatasetCell> {
    let mut reference = None;
    let file = if name.ends_with(".safetensors") {
        PathBuf::from(name)
    } else {
        let Some((scenario, kind)) = name.split_once('/') else {
            bail!("expected `scenario/kind` or a .safetensors file");
        };
        let dir = data_dir.join(scenario);
        let index = crate::datasets::Index::load(&dir)?.with_context(|| {
            format!("no {} (make it with `macflow dataset make`)", dir.join("datasets.json").display())
        })?;
        let entry = index.kinds.get(kind).with_context(|| {
            format!(
                "{} has no kind {kind:?} (it has {:?})",
                dir.display(),
                index.kinds.keys().collect::<Vec<_>>()
            )
        })?;
        if let Some(r) = &index.references {
            reference = Some(Reference { random: r.random, expert: r.expert, episodes: r.episodes });
        }
        if entry.file.is_absolute() || entry.file.exists() {
            entry.file.clone()
        } else {
            dir.join(&entry.file)
        }
    };
    ensure!(file.is_file(), "no dataset file {}", file.display());
    let meta = crate::data::Dataset::read_meta(&file)?;
    let data_sha256 = crate::data::Dataset::data_sha256(&file)?;
    Ok(DatasetCell {
        name: name.to_string(),
        file,
        env: meta.env_id.clone(),
        agent_obsk: meta.agent_obsk,
        mean_return: meta.mean_return,
        data_sha256,
        reference,
    })
}

/// One run of the grid.
#[derive(Clone, Debug)]
pub struct Cell {
    pub dataset: usize,
    pub algo: usize,
    pub seed: u64,
    pub dir: PathBuf,
    /// A `macflow run` process graph (offline-to-online), not a `macflow train` run.
    pub graph: bool,
}

/// Where a cell stands.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "status")]
pub enum CellStatus {
    Done,
    Failed {
        error: String,
    },
    /// Started (it has evaluations) but not finished.
    Running,
    Pending,
}

impl Cell {
    pub fn status(&self) -> CellStatus {
        // A graph writes report.json at every launch; it is done once its learner finished.
        let done = if self.graph {
            crate::runtime::supervisor::is_complete(&self.dir)
        } else {
            self.dir.join("report.json").exists()
        };
        if done {
            return CellStatus::Done;
        }
        if let Ok(text) = std::fs::read_to_string(self.dir.join(FAILED)) {
            let error = serde_json::from_str::<serde_json::Value>(&text)
                .ok()
                .and_then(|v| v["error"].as_str().map(String::from))
                .unwrap_or(text);
            return CellStatus::Failed { error };
        }
        if self.dir.join("evals.csv").exists() { CellStatus::Running } else { CellStatus::Pending }
    }

    /// The `macflow` arguments that run (or continue) this cell; a graph cell's
    /// `graph.toml` is written here.
    fn args(&self, grid: &Grid) -> Result<Vec<String>> {
        if !self.graph {
            return Ok(self.train_args(grid));
        }
        let dir = self.dir.display().to_string();
        if crate::runtime::graph::RunInfo::path(&self.dir).exists() {
            return Ok(vec!["run".into(), "--quiet".into(), "--resume".into(), dir]);
        }
        let graph_file = self.dir.join("graph.toml");
        atomic_write(&graph_file, toml::to_string(&grid.cell_graph(self)?)?.as_bytes())?;
        Ok(vec!["run".into(), "--quiet".into(), graph_file.display().to_string(), "--run-dir".into(), dir])
    }

    /// The file the cell's process writes its output to.
    fn log(&self) -> PathBuf {
        self.dir.join(if self.graph { "run.log" } else { "train.log" })
    }

    /// The `macflow train` arguments of this cell.
    fn train_args(&self, grid: &Grid) -> Vec<String> {
        let (ds, algo, b) = (&grid.datasets[self.dataset], &grid.algos[self.algo], &grid.budget);
        let mut args: Vec<String> = vec!["train".into(), "--resume".into()];
        for (k, v) in [
            ("--algo", algo.algo.clone()),
            ("--env", ds.env.clone()),
            ("--dataset", ds.file.display().to_string()),
            ("--agent-obsk", ds.agent_obsk.to_string()),
            ("--steps", b.steps.to_string()),
            ("--seed", self.seed.to_string()),
            ("--batch-size", b.batch_size.to_string()),
            ("--eval-every", b.eval_every.to_string()),
            ("--eval-episodes", b.eval_episodes.to_string()),
            ("--log-every", b.log_every.to_string()),
            ("--config", algo.overrides.to_string()),
            ("--out", self.dir.display().to_string()),
        ] {
            args.push(k.into());
            args.push(v);
        }
        args
    }
}

/// What a failed cell leaves in its folder: its error line and exit status.
const FAILED: &str = "failed.json";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalized_scores_put_random_at_0_and_expert_at_100() {
        let r = Reference { random: -21.1, expert: -13.3, episodes: 10 };
        assert!(r.normalize(-21.1).abs() < 1e-12);
        assert!((r.normalize(-13.3) - 100.0).abs() < 1e-12);
        // (−17.2 + 21.1) / (−13.3 + 21.1) = 3.9 / 7.8.
        assert!((r.normalize(-17.2) - 50.0).abs() < 1e-9);
        assert!((r.normalize(-25.0) + 50.0).abs() < 1e-9, "below random is negative");
    }

    /// A `scenario/kind` dataset takes its normalization references from `datasets.json`'s
    /// `references` (not from the behaviour run's 10-episode `random_return`), and without
    /// them has none.
    #[test]
    fn a_scenario_dataset_takes_the_references_of_its_index() {
        let dir = tempfile::tempdir().unwrap();
        let scenario = dir.path().join("spread");
        std::fs::create_dir_all(&scenario).unwrap();
        let mut env = crate::env::make_env("mpe-spread", &Default::default()).unwrap();
        let ds = crate::data::collect::collect_until(
            env.as_mut(),
            &mut crate::env::RandomPolicy,
            crate::data::collect::Until::Episodes(2),
            0,
            1,
            |_, _, _| {},
        )
        .unwrap();
        let file = scenario.join("medium.safetensors");
        ds.save(&file).unwrap();
        let entry = serde_json::json!({
            "file": file, "sha256": "", "data_sha256": "", "transitions": 50, "episodes": 2,
            "return_mean": 0.0, "return_std": 0.0, "return_min": 0.0, "return_max": 0.0,
            "checkpoint": null, "collect_noise": null, "seed": null
        });
        let mut index = serde_json::json!({
            "scenario": "spread", "env": "mpe-spread", "recipe": null, "behaviour_run": null,
            "random_return": -21.1, "kinds": { "medium": entry }, "program": "test"
        });
        let write = |index: &serde_json::Value| {
            std::fs::write(scenario.join("datasets.json"), index.to_string()).unwrap();
        };
        write(&index);
        assert_eq!(resolve_dataset("spread/medium", dir.path()).unwrap().reference, None);
        index["references"] = serde_json::json!({
            "random": -25.1, "random_std": 8.1, "expert": -13.0, "expert_std": 4.0, "episodes": 1000,
            "seed": 7, "expert_checkpoint_sha256": "ab"
        });
        write(&index);
        let cell = resolve_dataset("spread/medium", dir.path()).unwrap();
        assert_eq!(cell.reference, Some(Reference { random: -25.1, expert: -13.0, episodes: 1000 }));
    }
}
