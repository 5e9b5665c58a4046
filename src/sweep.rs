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
use crate::eval::{EvalLog, EvalRow, PhaseEnds};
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
    /// deviation: `metric-<dataset>-<metric>.png` (training cells only; an algorithm that
    /// does not log the statistic is left out).
    #[serde(default)]
    pub metrics: Vec<String>,
    /// Also report normalized scores `100 × (S − S_random) / (S_expert − S_random)`, with
    /// each dataset's reference returns from its `datasets.json` ([`Reference`]).
    #[serde(default)]
    pub normalize: bool,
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
const BUDGET_PHASES: [&str; 5] =
    ["offline_steps", "online_steps", "batch_size", "eval_every", "eval_episodes"];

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
/// uses for MPE): the uniform random policy's evaluation return (`random_return` in
/// `datasets.json`) and the Expert checkpoint's evaluation return (exploration off), both
/// on the behaviour run's evaluation episodes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reference {
    pub random: f64,
    pub expert: f64,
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
            let name = a.name.clone().unwrap_or_else(|| a.algo.clone());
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
                 dataset whose datasets.json has `random_return` and an Expert checkpoint has them)",
                ds.name
            );
        }
        ensure!(
            b.online.is_none() || file.report.metrics.is_empty(),
            "{at}: report.metrics: the cells of an offline-to-online sweep write no metrics.csv"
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
        for (k, v) in
            BUDGET_PHASES.iter().zip([b.steps, online.steps, b.batch_size, b.eval_every, b.eval_episodes])
        {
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
        let expert =
            index.kinds.get("expert").and_then(|e| e.checkpoint.as_ref()).map(|c| c.eval.mean_return);
        if let (Some(random), Some(expert)) = (index.random_return, expert) {
            reference = Some(Reference { random, expert });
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

const FAILED: &str = "failed.json";

/// Runs the grid's unfinished cells, `jobs` at a time, as child processes of `exe`
/// (`macflow`). Returns the number of cells that failed.
pub fn run(grid: &Grid, out: &Path, exe: &Path, jobs: usize) -> Result<usize> {
    ensure!(jobs >= 1, "--jobs must be at least 1");
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let grid_path = out.join("sweep.json");
    if let Ok(text) = std::fs::read_to_string(&grid_path) {
        let before: Grid = serde_json::from_str(&text).with_context(|| format!("{}", grid_path.display()))?;
        ensure!(
            before.budget == grid.budget,
            "{} was swept with another [budget]; choose another `out`",
            out.display()
        );
        // Cells made on other bytes (a dataset remade on another machine, say) must not be
        // mixed into this table.
        for ds in &grid.datasets {
            let Some(old) = before.datasets.iter().find(|o| o.name == ds.name) else { continue };
            ensure!(
                old.data_sha256.is_empty() || old.data_sha256 == ds.data_sha256,
                "{} was swept on other data under {} ({}: data sha256 {}, the sweep's cells were trained on {}); \
                 restore that dataset or choose another `out`",
                out.display(),
                ds.name,
                ds.file.display(),
                ds.data_sha256,
                old.data_sha256
            );
        }
    }
    atomic_write(&grid_path, serde_json::to_string_pretty(grid)?.as_bytes())?;
    let cells = grid.cells(out);
    let todo: Vec<&Cell> = cells.iter().filter(|c| c.status() != CellStatus::Done).collect();
    let bar = indicatif::ProgressBar::new(cells.len() as u64).with_style(
        indicatif::ProgressStyle::with_template("sweep {bar:30} {pos}/{len} cells, eta {eta} {msg}")
            .expect("template"),
    );
    bar.set_position((cells.len() - todo.len()) as u64);
    // The ETA counts only the cells this call trains, not the ones found done.
    bar.reset_eta();
    let started = std::time::Instant::now();
    let mut running: Vec<(&Cell, std::process::Child, std::time::Instant)> = Vec::new();
    let (mut queue, mut failed) = (todo.into_iter(), 0usize);
    loop {
        while running.len() < jobs {
            let Some(cell) = queue.next() else { break };
            std::fs::create_dir_all(&cell.dir)?;
            let _ = std::fs::remove_file(cell.dir.join(FAILED));
            let log = std::fs::File::create(cell.log())?;
            let mut cmd = std::process::Command::new(exe);
            // The error line, not a backtrace, is what failed.json keeps.
            cmd.args(cell.args(grid)?).env("RUST_LIB_BACKTRACE", "0").stdout(log.try_clone()?).stderr(log);
            die_with_parent(&mut cmd);
            running.push((
                cell,
                cmd.spawn().with_context(|| format!("cannot start {}", exe.display()))?,
                std::time::Instant::now(),
            ));
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
        let mut i = 0;
        while i < running.len() {
            let Some(status) = running[i].1.try_wait()? else {
                i += 1;
                continue;
            };
            let (cell, _, t0) = running.swap_remove(i);
            let label = format!(
                "{} {} seed{}",
                grid.datasets[cell.dataset].name, grid.algos[cell.algo].name, cell.seed
            );
            let minutes = t0.elapsed().as_secs_f64() / 60.0;
            if status.success() {
                let rows = EvalLog::open(&cell.dir).map(|l| l.rows().to_vec()).unwrap_or_default();
                let f = |x: Option<f64>| x.map(|s| format!("{s:.2}")).unwrap_or_else(|| "?".into());
                let score = if cell.graph {
                    let e = PhaseEnds::of(&rows);
                    format!(
                        "return {} at the end of offline, {} at the end of online",
                        f(e.offline_end),
                        f(e.online_end)
                    )
                } else {
                    format!("final return {}", f(rows.last().map(|r| r.mean_return)))
                };
                say(&bar, format!("done   {label}: {score} ({minutes:.1} min)"));
            } else {
                failed += 1;
                let log = std::fs::read_to_string(cell.log()).unwrap_or_default();
                let error = log
                    .lines()
                    .find_map(|l| l.strip_prefix("Error: "))
                    .or_else(|| log.lines().rev().find(|l| !l.trim().is_empty()))
                    .unwrap_or("exited without a message")
                    .to_string();
                atomic_write(
                    &cell.dir.join(FAILED),
                    serde_json::to_string_pretty(
                        &serde_json::json!({ "error": error, "exit": status.to_string() }),
                    )?
                    .as_bytes(),
                )?;
                say(&bar, format!("failed {label}: {error}"));
            }
            bar.inc(1);
            bar.set_message(format!("{:.0} min so far", started.elapsed().as_secs_f64() / 60.0));
        }
    }
    bar.finish_and_clear();
    Ok(failed)
}

/// A line above the bar, or on stdout when there is no terminal (and so no bar).
fn say(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() { println!("{line}") } else { bar.println(line) }
}

/// The child dies with the sweep (kill -9 included), so a rerun never finds a cell still
/// being trained by an orphan.
fn die_with_parent(cmd: &mut std::process::Command) {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: prctl is async-signal-safe and touches only the child's own state.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
}

/// The machine a finished cell trained on and its bf16 engine, as its `report.json` records
/// them ("unrecorded" and None for reports written before the fields existed). A report that names other data (another
/// [`crate::data::Dataset::data_sha256`]) than the grid's is an error: its number belongs to
/// another table.
fn cell_machine(dir: &Path, dataset: &DatasetCell) -> Result<(String, Option<String>)> {
    let path = dir.join("report.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("read {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?;
    if let (Some(trained_on), false) = (v["data_sha256"].as_str(), dataset.data_sha256.is_empty()) {
        ensure!(
            trained_on == dataset.data_sha256,
            "{}: trained on data sha256 {trained_on}, but the sweep's {} is {}",
            path.display(),
            dataset.name,
            dataset.data_sha256
        );
    }
    let engine = v["bf16_engine"].as_str().map(String::from);
    let machine = match (v["machine"].as_str(), &engine) {
        (Some(m), Some(engine)) => format!("{m}, bf16 engine {engine}"),
        _ => "unrecorded".into(),
    };
    Ok((machine, engine))
}

/// One table entry: an algorithm on a dataset over its seeds.
#[derive(Clone, Debug, Serialize)]
pub struct Entry {
    pub dataset: String,
    pub algo: String,
    /// Per seed: the final evaluation's mean return (None while not done).
    pub scores: BTreeMap<u64, Option<f64>>,
    /// Per seed: the mean of the last three evaluations.
    pub scores_last3: BTreeMap<u64, Option<f64>>,
    pub status: BTreeMap<u64, CellStatus>,
    /// Over the finished seeds (all of them, or None): mean and two standard deviations
    /// (the population standard deviation, numpy's default).
    pub mean: Option<f64>,
    pub two_std: Option<f64>,
    pub mean_last3: Option<f64>,
    pub two_std_last3: Option<f64>,
    /// In a column that asks for bf16 products: the finished seeds that trained where the
    /// CPU had no bf16 engine, so with f32 products (marked † in `results.md`).
    pub f32_fallback_seeds: usize,
    /// With `[report] normalize`: each seed's final score normalized by the dataset's
    /// [`Reference`], with their mean and two standard deviations.
    pub normalized: Option<Scores>,
    /// Offline-to-online sweeps only: each seed's return at the end of the offline phase,
    /// at the end of the online phase, and the online one minus the offline one.
    pub o2o: Option<O2oEntry>,
}

/// An entry's returns either side of the offline/online switch (the paper's RQ3).
#[derive(Clone, Debug, Serialize)]
pub struct O2oEntry {
    pub offline_end: Scores,
    pub online_end: Scores,
    pub improvement: Scores,
}

/// One figure of each seed (None while the seed is not done), with the mean and two
/// standard deviations once every seed is done.
#[derive(Clone, Debug, Serialize)]
pub struct Scores {
    pub seeds: BTreeMap<u64, Option<f64>>,
    pub mean: Option<f64>,
    pub two_std: Option<f64>,
}

impl Scores {
    fn of(seeds: BTreeMap<u64, Option<f64>>) -> Scores {
        let all: Option<Vec<f64>> = seeds.values().cloned().collect();
        let (mean, two_std) = all.map(|v| mean_two_std(&v)).unzip();
        Scores { seeds, mean, two_std }
    }
}

/// Seeds' runs of `(x, value)` points as one curve: at each point they all have (the
/// shortest run's), the first run's x, the mean and the standard deviation over seeds.
fn seed_band(runs: &[Vec<(f64, f64)>]) -> Vec<(f64, f64, f64)> {
    let len = runs.iter().map(Vec::len).min().unwrap_or(0);
    (0..len)
        .map(|i| {
            let (m, two) = mean_two_std(&runs.iter().map(|r| r[i].1).collect::<Vec<_>>());
            (runs[0][i].0, m, two / 2.0)
        })
        .collect()
}

/// `mean` and `2·std` (population) of `xs`.
pub fn mean_two_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    (mean, 2.0 * var.sqrt())
}

/// The aggregated sweep: `results.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Results {
    pub budget: Budget,
    pub seeds: Vec<u64>,
    pub datasets: Vec<DatasetCell>,
    pub algos: Vec<String>,
    pub entries: Vec<Entry>,
    /// The machines the finished cells trained on (from their `report.json`), each with
    /// its bf16 engine: a sweep resumed on another machine mixes them, and a
    /// `matmul = "bf16"` column trained where the engine is `none` ran f32 products.
    pub machines: Vec<String>,
}

/// `macflow sweep report <out>`: writes `results.md`, `results.csv`, `results.json` and
/// `curves-<dataset>.png` into `out`, from whatever the cells hold now.
pub fn report(out: &Path) -> Result<Results> {
    let grid_path = out.join("sweep.json");
    let text = std::fs::read_to_string(&grid_path)
        .with_context(|| format!("{} is not a sweep (no sweep.json)", out.display()))?;
    let grid: Grid = serde_json::from_str(&text).with_context(|| format!("{}", grid_path.display()))?;
    let cells = grid.cells(out);
    let mut entries = Vec::new();
    let mut machines = std::collections::BTreeSet::new();
    let mut curves: BTreeMap<usize, Vec<crate::plot::Curve>> = BTreeMap::new();
    for (d, ds) in grid.datasets.iter().enumerate() {
        for (a, algo) in grid.algos.iter().enumerate() {
            let mine: Vec<&Cell> = cells.iter().filter(|c| c.dataset == d && c.algo == a).collect();
            let (mut scores, mut last3, mut status) = (BTreeMap::new(), BTreeMap::new(), BTreeMap::new());
            let mut ends: BTreeMap<u64, Option<PhaseEnds>> = BTreeMap::new();
            let mut runs: Vec<Vec<EvalRow>> = Vec::new();
            let mut f32_fallback_seeds = 0;
            for c in &mine {
                let st = c.status();
                let rows = if c.dir.join("evals.csv").exists() {
                    EvalLog::open(&c.dir)?.rows().to_vec()
                } else {
                    vec![]
                };
                let done = st == CellStatus::Done;
                scores.insert(c.seed, done.then(|| rows.last().map(|r| r.mean_return)).flatten());
                let tail: Vec<f64> = rows.iter().rev().take(3).map(|r| r.mean_return).collect();
                last3.insert(
                    c.seed,
                    (done && !tail.is_empty()).then(|| tail.iter().sum::<f64>() / tail.len() as f64),
                );
                ends.insert(c.seed, done.then(|| PhaseEnds::of(&rows)));
                status.insert(c.seed, st);
                if done {
                    runs.push(rows);
                    let (machine, engine) = cell_machine(&c.dir, ds)?;
                    machines.insert(machine);
                    if algo.asks_bf16() && engine.as_deref() == Some("none") {
                        f32_fallback_seeds += 1;
                    }
                }
            }
            let final_scores = Scores::of(scores.clone());
            let last3_scores = Scores::of(last3.clone());
            let o2o = grid.budget.online.is_some().then(|| {
                let per_seed = |f: fn(&PhaseEnds) -> Option<f64>| -> Scores {
                    Scores::of(ends.iter().map(|(&k, e)| (k, e.as_ref().and_then(f))).collect())
                };
                O2oEntry {
                    offline_end: per_seed(|e| e.offline_end),
                    online_end: per_seed(|e| e.online_end),
                    improvement: per_seed(|e| Some(e.online_end? - e.offline_end?)),
                }
            });
            if !runs.is_empty() {
                let runs: Vec<Vec<(f64, f64)>> = runs
                    .iter()
                    .map(|rows| rows.iter().map(|r| (r.updates as f64, r.mean_return)).collect())
                    .collect();
                curves.entry(d).or_default().push((algo.name.clone(), seed_band(&runs)));
            }
            let normalized = grid.report.normalize.then(|| {
                let reference = ds.reference.expect("checked when the grid was loaded");
                Scores::of(scores.iter().map(|(&k, s)| (k, s.map(|s| reference.normalize(s)))).collect())
            });
            entries.push(Entry {
                f32_fallback_seeds,
                normalized,
                dataset: ds.name.clone(),
                algo: algo.name.clone(),
                scores,
                scores_last3: last3,
                status,
                mean: final_scores.mean,
                two_std: final_scores.two_std,
                mean_last3: last3_scores.mean,
                two_std_last3: last3_scores.two_std,
                o2o,
            });
        }
    }
    let results = Results {
        budget: grid.budget.clone(),
        seeds: grid.seeds.clone(),
        datasets: grid.datasets.clone(),
        algos: grid.algos.iter().map(|a| a.name.clone()).collect(),
        entries,
        machines: machines.into_iter().collect(),
    };
    atomic_write(&out.join("results.json"), serde_json::to_string_pretty(&results)?.as_bytes())?;
    atomic_write(&out.join("results.csv"), results_csv(&results)?.as_bytes())?;
    let md = if results.budget.online.is_some() { o2o_md(&results) } else { results_md(&results) };
    atomic_write(&out.join("results.md"), md.as_bytes())?;
    let switch =
        grid.budget.online.is_some().then_some((grid.budget.steps as f64, "online fine-tuning starts"));
    for (d, series) in curves {
        let name = folder(&grid.datasets[d].name).display().to_string().replace('/', "-");
        let x_label = if switch.is_some() { "gradient step (offline, then online)" } else { "gradient step" };
        crate::plot::curves(
            &out.join(format!("curves-{name}.png")),
            &format!("{} (mean ± std over seeds)", grid.datasets[d].name),
            [x_label, "evaluation return"],
            &series,
            switch,
        )?;
    }
    for metric in &grid.report.metrics {
        metric_figures(&grid, &cells, out, metric)?;
    }
    Ok(results)
}

/// Per dataset, `metric` of the cells' `metrics.csv` over updates: each algorithm's mean
/// over its finished seeds (at the steps they share) with a band of ± one standard
/// deviation, in `metric-<dataset>-<metric>.png`.
fn metric_figures(grid: &Grid, cells: &[Cell], out: &Path, metric: &str) -> Result<()> {
    for (d, ds) in grid.datasets.iter().enumerate() {
        let mut series = Vec::new();
        for (a, algo) in grid.algos.iter().enumerate() {
            let runs: Vec<Vec<(f64, f64)>> = cells
                .iter()
                .filter(|c| c.dataset == d && c.algo == a && c.status() == CellStatus::Done)
                .filter_map(|c| crate::train::metric_series(&c.dir, metric).transpose())
                .collect::<Result<_>>()?;
            let points = seed_band(&runs);
            if !points.is_empty() {
                series.push((algo.name.clone(), points));
            }
        }
        if !series.is_empty() {
            let name = folder(&ds.name).display().to_string().replace('/', "-");
            crate::plot::curves(
                &out.join(format!("metric-{name}-{metric}.png")),
                &format!("{} on {} (mean ± std over seeds)", metric, ds.name),
                ["gradient step", metric],
                &series,
                None,
            )?;
        }
    }
    Ok(())
}

fn results_csv(r: &Results) -> Result<String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "dataset",
        "algo",
        "seeds_done",
        "seeds",
        "mean",
        "two_std",
        "mean_last3",
        "two_std_last3",
        "dataset_return",
        "offline_end_mean",
        "offline_end_two_std",
        "online_end_mean",
        "online_end_two_std",
        "improvement_mean",
        "improvement_two_std",
        "normalized_mean",
        "normalized_two_std",
    ])?;
    let f = |x: Option<f64>| x.map(|v| format!("{v}")).unwrap_or_default();
    for e in &r.entries {
        let done = e.status.values().filter(|s| **s == CellStatus::Done).count();
        let ds = r.datasets.iter().find(|d| d.name == e.dataset).map(|d| d.mean_return);
        let o2o = |pick: fn(&O2oEntry) -> &Scores| -> [String; 2] {
            let s = e.o2o.as_ref().map(pick);
            [f(s.and_then(|s| s.mean)), f(s.and_then(|s| s.two_std))]
        };
        let [off_m, off_s] = o2o(|o| &o.offline_end);
        let [on_m, on_s] = o2o(|o| &o.online_end);
        let [d_m, d_s] = o2o(|o| &o.improvement);
        w.write_record([
            e.dataset.clone(),
            e.algo.clone(),
            done.to_string(),
            e.status.len().to_string(),
            f(e.mean),
            f(e.two_std),
            f(e.mean_last3),
            f(e.two_std_last3),
            f(ds),
            off_m,
            off_s,
            on_m,
            on_s,
            d_m,
            d_s,
            f(e.normalized.as_ref().and_then(|n| n.mean)),
            f(e.normalized.as_ref().and_then(|n| n.two_std)),
        ])?;
    }
    Ok(String::from_utf8(w.into_inner()?)?)
}

/// The budget line above a table.
fn budget_line(r: &Results) -> String {
    let b = &r.budget;
    format!(
        "batch {}, hidden {}, {} episodes every {} updates",
        b.batch_size,
        b.hidden.as_ref().map(|h| format!("{h:?}")).unwrap_or_else(|| "each algorithm's default".into()),
        b.eval_episodes,
        b.eval_every
    )
}

/// The entries of dataset `ds`, in the columns' order.
fn row<'a>(r: &'a Results, ds: &DatasetCell) -> Vec<&'a Entry> {
    r.algos
        .iter()
        .map(|a| r.entries.iter().find(|e| e.dataset == ds.name && &e.algo == a).expect("entry"))
        .collect()
}

/// `mean ± 2std` of `scores`, in bold if it is the best of `among` and underlined if the
/// second; an unfinished entry says how far its seeds are.
fn score_cell(e: &Entry, scores: (Option<f64>, Option<f64>), among: &[Option<f64>]) -> String {
    let mut ranked: Vec<f64> = among.iter().flatten().copied().collect();
    ranked.sort_by(|x, y| y.total_cmp(x));
    match scores {
        (Some(m), Some(t)) => {
            let dagger = if e.f32_fallback_seeds > 0 { " †" } else { "" };
            let text = format!("{m:.1} ± {t:.1}{dagger}");
            if ranked.first() == Some(&m) {
                format!("**{text}**")
            } else if ranked.get(1) == Some(&m) {
                format!("<u>{text}</u>")
            } else {
                text
            }
        }
        _ => {
            let failed = e.status.values().filter(|s| matches!(s, CellStatus::Failed { .. })).count();
            let done = e.status.values().filter(|s| **s == CellStatus::Done).count();
            if failed > 0 {
                format!("failed ({failed} of {})", e.status.len())
            } else {
                format!("running ({done} of {} done)", e.status.len())
            }
        }
    }
}

fn machines_line(r: &Results) -> String {
    let mut s = if r.machines.is_empty() {
        String::new()
    } else {
        format!("\nTrained on: {}.\n", r.machines.join("; "))
    };
    if r.entries.iter().any(|e| e.f32_fallback_seeds > 0) {
        s.push_str(
            "\n† Some seeds of this bf16 column trained where the CPU had no bf16 engine, so with f32 products \
             (`f32_fallback_seeds` in results.json).\n",
        );
    }
    s
}

/// The table: a row per dataset, a column per algorithm, `mean ± 2std` of the final
/// evaluations, best in bold and second underlined; unfinished entries say so.
fn results_md(r: &Results) -> String {
    let mut s = format!(
        "Final evaluation return, mean ± two standard deviations over seeds {:?}; {} updates, {}.\n\n",
        r.seeds,
        r.budget.steps,
        budget_line(r)
    );
    s.push_str(&format!("| dataset | dataset return | {} |\n", r.algos.join(" | ")));
    s.push_str(&format!("| --- | --- |{}\n", " --- |".repeat(r.algos.len())));
    for ds in &r.datasets {
        let row = row(r, ds);
        let means: Vec<Option<f64>> = row.iter().map(|e| e.mean).collect();
        let cells: Vec<String> = row.iter().map(|e| score_cell(e, (e.mean, e.two_std), &means)).collect();
        s.push_str(&format!("| {} | {:.1} | {} |\n", ds.name, ds.mean_return, cells.join(" | ")));
    }
    if r.entries.iter().any(|e| e.normalized.is_some()) {
        s.push_str(
            "\nNormalized score 100 × (S − S_random) / (S_expert − S_random), mean ± two standard deviations \
             over seeds; S_random is the uniform random policy's evaluation return and S_expert the Expert \
             checkpoint's (datasets.json).\n\n",
        );
        s.push_str(&format!("| dataset | S_random | S_expert | {} |\n", r.algos.join(" | ")));
        s.push_str(&format!("| --- | --- | --- |{}\n", " --- |".repeat(r.algos.len())));
        for ds in &r.datasets {
            let row = row(r, ds);
            let pick = |e: &Entry| e.normalized.as_ref().map_or((None, None), |n| (n.mean, n.two_std));
            let means: Vec<Option<f64>> = row.iter().map(|e| pick(e).0).collect();
            let cells: Vec<String> = row.iter().map(|e| score_cell(e, pick(e), &means)).collect();
            let reference = ds.reference.expect("normalized entries have references");
            s.push_str(&format!(
                "| {} | {:.1} | {:.1} | {} |\n",
                ds.name,
                reference.random,
                reference.expert,
                cells.join(" | ")
            ));
        }
    }
    s + &machines_line(r)
}

/// The offline-to-online table: a row per dataset and algorithm, with the return at the
/// end of the offline phase, at the end of the online phase and their difference; in
/// each dataset the best online end and the best difference in bold, the second
/// underlined.
fn o2o_md(r: &Results) -> String {
    let online = r.budget.online.as_ref().expect("an offline-to-online sweep");
    let mut s = format!(
        "Evaluation return at the end of the offline phase ({} updates) and of the online phase ({} env \
         steps), mean ± two standard deviations over seeds {:?}; {}.\n\n",
        r.budget.steps,
        online.steps,
        r.seeds,
        budget_line(r)
    );
    s.push_str("| dataset | dataset return | algorithm | offline end | online end | online − offline |\n");
    s.push_str("| --- | --- | --- | --- | --- | --- |\n");
    for ds in &r.datasets {
        let row = row(r, ds);
        let scores = |e: &Entry, pick: fn(&O2oEntry) -> &Scores| {
            e.o2o.as_ref().map(pick).map_or((None, None), |s| (s.mean, s.two_std))
        };
        let online_ends: Vec<Option<f64>> = row.iter().map(|e| scores(e, |o| &o.online_end).0).collect();
        let gains: Vec<Option<f64>> = row.iter().map(|e| scores(e, |o| &o.improvement).0).collect();
        for e in &row {
            let offline = score_cell(e, scores(e, |o| &o.offline_end), &[]);
            let online = score_cell(e, scores(e, |o| &o.online_end), &online_ends);
            let gain = score_cell(e, scores(e, |o| &o.improvement), &gains);
            s.push_str(&format!(
                "| {} | {:.1} | {} | {offline} | {online} | {gain} |\n",
                ds.name, ds.mean_return, e.algo
            ));
        }
    }
    s + &machines_line(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalized_scores_put_random_at_0_and_expert_at_100() {
        let r = Reference { random: -21.1, expert: -13.3 };
        assert!(r.normalize(-21.1).abs() < 1e-12);
        assert!((r.normalize(-13.3) - 100.0).abs() < 1e-12);
        // (−17.2 + 21.1) / (−13.3 + 21.1) = 3.9 / 7.8.
        assert!((r.normalize(-17.2) - 50.0).abs() < 1e-9);
        assert!((r.normalize(-25.0) + 50.0).abs() < 1e-9, "below random is negative");
    }

    #[test]
    fn the_table_ranks_normalized_entries_and_names_the_references() {
        let reference = Reference { random: -20.0, expert: -10.0 };
        let ds = DatasetCell {
            name: "mpe-spread/medium".into(),
            file: "m.safetensors".into(),
            env: "mpe-spread".into(),
            agent_obsk: 1,
            mean_return: -21.0,
            data_sha256: String::new(),
            reference: Some(reference),
        };
        let entry = |algo: &str, finals: [f64; 2]| {
            let scores: BTreeMap<u64, Option<f64>> = [(0, Some(finals[0])), (1, Some(finals[1]))].into();
            let s = Scores::of(scores.clone());
            Entry {
                f32_fallback_seeds: usize::from(algo == "c"),
                dataset: ds.name.clone(),
                algo: algo.into(),
                scores_last3: scores.clone(),
                status: [(0, CellStatus::Done), (1, CellStatus::Done)].into(),
                mean: s.mean,
                two_std: s.two_std,
                mean_last3: s.mean,
                two_std_last3: s.two_std,
                normalized: Some(Scores::of(
                    scores.iter().map(|(&k, v)| (k, v.map(|v| reference.normalize(v)))).collect(),
                )),
                scores,
                o2o: None,
            }
        };
        let r = Results {
            budget: Budget {
                steps: 10,
                eval_every: 5,
                eval_episodes: 1,
                batch_size: 4,
                hidden: None,
                log_every: 1,
                online: None,
            },
            seeds: vec![0, 1],
            datasets: vec![ds.clone()],
            algos: vec!["a".into(), "b".into(), "c".into()],
            entries: vec![entry("a", [-15.0, -13.0]), entry("b", [-12.0, -12.0]), entry("c", [-19.0, -17.0])],
            machines: vec![],
        };
        let md = results_md(&r);
        // a: -14 ± 2 → 60 ± 20; b: -12 ± 0 → 80 ± 0 (best); c: -18 ± 2 → 20 ± 20.
        assert!(
            md.contains(
                "| mpe-spread/medium | -20.0 | -10.0 | <u>60.0 ± 20.0</u> | **80.0 ± 0.0** | 20.0 ± 20.0 † |"
            ),
            "{md}"
        );
        assert!(
            md.contains(
                "| mpe-spread/medium | -21.0 | <u>-14.0 ± 2.0</u> | **-12.0 ± 0.0** | -18.0 ± 2.0 † |"
            ),
            "{md}"
        );
        assert!(md.contains("† Some seeds of this bf16 column"), "{md}");
        let csv = results_csv(&r).unwrap();
        assert!(csv.lines().nth(2).unwrap().ends_with(",80,0"), "{csv}");
    }
}
