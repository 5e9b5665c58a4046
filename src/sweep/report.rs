//! `macflow sweep report`: the cells' evaluations aggregated into the paper's kind of
//! table (`results.md`, `results.csv`, `results.json`) and figures (learning curves per
//! dataset, `[report] metrics` over training).
use super::{Budget, Cell, CellStatus, DatasetCell, Grid, PaperTable, folder};
use crate::eval::{EvalLog, EvalRow, PhaseEnds};
use crate::fsutil::atomic_write;
use anyhow::{Context, Result, bail, ensure};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The machine a finished cell trained on, its bf16 engine and its wall time in seconds, as
/// its `report.json` records them ("unrecorded", None and 0 for reports written before the
/// fields existed). A report that names other data (another
/// [`crate::data::Dataset::data_sha256`]) than the grid's is an error: its number belongs to
/// another table.
fn cell_machine(dir: &Path, dataset: &DatasetCell) -> Result<(String, Option<String>, f64)> {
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
    Ok((machine, engine, v["seconds"].as_f64().unwrap_or(0.0)))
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
    /// [`Reference`](super::Reference), with their mean and two standard deviations.
    pub normalized: Option<Scores>,
    /// With `[report] final_episodes`: each seed's final checkpoint's mean return over those
    /// episodes ([`super::final_eval`]), and with `normalize` its normalized score.
    pub final_eval: Option<Scores>,
    pub final_eval_normalized: Option<Scores>,
    /// Offline-to-online sweeps only: each seed's return at the end of the offline phase,
    /// at the end of the online phase, and the online one minus the offline one.
    pub o2o: Option<O2oEntry>,
    /// Each `[report] metrics` statistic of each seed's `metrics.csv`.
    pub metrics: BTreeMap<String, MetricSeeds>,
}

/// One statistic of the seeds' `metrics.csv` (e.g. `q_mean`): its value at the last logged
/// update, and the least and the greatest over training. None for a seed not done, or one
/// whose algorithm does not log the statistic.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MetricSeeds {
    pub last: BTreeMap<u64, Option<f64>>,
    pub least: BTreeMap<u64, Option<f64>>,
    pub greatest: BTreeMap<u64, Option<f64>>,
}

impl MetricSeeds {
    fn insert(&mut self, seed: u64, series: Option<&[(f64, f64)]>) {
        let values = || series.into_iter().flatten().map(|p| p.1);
        self.last.insert(seed, series.and_then(|s| s.last()).map(|p| p.1));
        self.least.insert(seed, values().reduce(f64::min));
        self.greatest.insert(seed, values().reduce(f64::max));
    }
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

    /// No figure at all (an entry without this statistic).
    fn none() -> Scores {
        Scores { seeds: BTreeMap::new(), mean: None, two_std: None }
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

/// A sweep folder a table's columns come from (one, or several merged by
/// [`report_merged`]), with the machines its finished cells trained on.
#[derive(Clone, Debug, Serialize)]
pub struct SweepSource {
    pub out: PathBuf,
    pub columns: Vec<String>,
    pub machines: Vec<String>,
}

/// The aggregated sweep: `results.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Results {
    /// The sweep folders of the columns, in the columns' order.
    pub sweeps: Vec<SweepSource>,
    pub budget: Budget,
    pub seeds: Vec<u64>,
    pub datasets: Vec<DatasetCell>,
    pub algos: Vec<String>,
    pub entries: Vec<Entry>,
    /// The machines the finished cells trained on (from their `report.json`), each with
    /// its bf16 engine: a sweep resumed on another machine mixes them, and a
    /// `matmul = "bf16"` column trained where the engine is `none` ran f32 products.
    pub machines: Vec<String>,
    /// The finished cells' wall times added up (`seconds` of their `report.json`): the
    /// machine time the table cost, whatever `--jobs` ran them side by side.
    pub cell_seconds: f64,
    pub cells_done: usize,
    /// `[report] final_episodes` (0: off).
    pub final_episodes: usize,
    /// The sweep file's `[report.paper]`, if any.
    pub paper: Option<PaperTable>,
    /// `[report] metrics`: the statistics of [`Entry::metrics`], in the sweep file's order.
    pub metrics: Vec<String>,
}

/// `macflow sweep report <out>`: writes `results.md`, `results.csv`, `results.json` and
/// `curves-<dataset>.png` into `out`, from whatever the cells hold now; `metrics` are
/// statistics of the cells' `metrics.csv` reported beside the sweep file's `[report] metrics`.
pub fn report(out: &Path, metrics: &[String]) -> Result<Results> {
    let (mut grid, cells) = load(out)?;
    add_metrics(&mut grid, metrics);
    let sweeps = vec![SweepSource { out: out.to_path_buf(), columns: column_names(&grid), machines: vec![] }];
    write(&grid, &cells, sweeps, out)
}

/// `macflow sweep report <out> --with <other>... --to <dir>`: several sweeps over the same
/// datasets (the same transitions), seeds, budget and `[report]` scores, as one table with
/// the columns of each in turn, written into `to` (never into a sweep's own folder). The
/// paper's columns are split over sweeps only because some learners cost several times the
/// others' time per update; this is how their tables are read side by side. Every check
/// comes before anything is written.
pub fn report_merged(outs: &[PathBuf], to: &Path, metrics: &[String]) -> Result<Results> {
    ensure!(!outs.is_empty(), "no sweep folder to report");
    let canonical = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    if let Some(own) = outs.iter().find(|o| canonical(o) == canonical(to)) {
        bail!(
            "--to {}: that is the sweep folder {}, whose own report it would overwrite",
            to.display(),
            own.display()
        );
    }
    let (mut grid, mut cells) = load(&outs[0])?;
    let mut sweeps =
        vec![SweepSource { out: outs[0].clone(), columns: column_names(&grid), machines: vec![] }];
    for out in &outs[1..] {
        let (other, other_cells) = load(out)?;
        let (a, b) = (outs[0].display(), out.display());
        let same = |what: &str, theirs: String, ours: String| -> Result<()> {
            ensure!(theirs == ours, "{b}: its {what} is {theirs}, {a}'s is {ours}: they are not one table");
            Ok(())
        };
        let names = |g: &Grid| format!("{:?}", g.datasets.iter().map(|d| &d.name).collect::<Vec<_>>());
        same("[budget]", format!("{:?}", other.budget), format!("{:?}", grid.budget))?;
        same("seeds", format!("{:?}", other.seeds), format!("{:?}", grid.seeds))?;
        same("datasets", names(&other), names(&grid))?;
        for (x, y) in other.datasets.iter().zip(&grid.datasets) {
            same(&format!("{} data sha256", x.name), x.data_sha256.clone(), y.data_sha256.clone())?;
            same(
                &format!("{} references", x.name),
                format!("{:?}", x.reference),
                format!("{:?}", y.reference),
            )?;
        }
        let (r, s) = (&other.report, &grid.report);
        same("[report] normalize", r.normalize.to_string(), s.normalize.to_string())?;
        same("[report] final_episodes", r.final_episodes.to_string(), s.final_episodes.to_string())?;
        if let Some(dup) = other.algos.iter().find(|x| grid.algos.iter().any(|y| y.name == x.name)) {
            bail!("{b}: column {} is also one of the columns before it (in {a} or another --with)", dup.name);
        }
        let offset = grid.algos.len();
        sweeps.push(SweepSource { out: out.clone(), columns: column_names(&other), machines: vec![] });
        grid.algos.extend(other.algos);
        cells.extend(other_cells.into_iter().map(|c| Cell { algo: c.algo + offset, ..c }));
        add_metrics(&mut grid, &other.report.metrics);
        grid.report.paper = match (grid.report.paper.take(), other.report.paper) {
            (Some(mut p), Some(q)) => {
                if p.source != q.source {
                    p.source = format!("{}; and {}", p.source, q.source);
                }
                for (ds, columns) in q.scores {
                    p.scores.entry(ds).or_default().extend(columns);
                }
                Some(p)
            }
            (p, q) => p.or(q),
        };
    }
    add_metrics(&mut grid, metrics);
    write(&grid, &cells, sweeps, to)
}

/// `metrics` appended to the grid's `[report] metrics`, each once.
fn add_metrics(grid: &mut Grid, metrics: &[String]) {
    for m in metrics {
        if !grid.report.metrics.contains(m) {
            grid.report.metrics.push(m.clone());
        }
    }
}

/// A sweep folder's grid (`sweep.json`) and its cells.
fn load(out: &Path) -> Result<(Grid, Vec<Cell>)> {
    let grid_path = out.join("sweep.json");
    let text = std::fs::read_to_string(&grid_path)
        .with_context(|| format!("{} is not a sweep (no sweep.json)", out.display()))?;
    let grid: Grid = serde_json::from_str(&text).with_context(|| format!("{}", grid_path.display()))?;
    let cells = grid.cells(out);
    Ok((grid, cells))
}

fn column_names(grid: &Grid) -> Vec<String> {
    grid.algos.iter().map(|a| a.name.clone()).collect()
}

/// The table of `cells` over `grid`, written into `to`; `sweeps` are the folders the
/// columns come from, in order (their `machines` filled in here).
fn write(grid: &Grid, cells: &[Cell], mut sweeps: Vec<SweepSource>, to: &Path) -> Result<Results> {
    let mut column_machines: Vec<BTreeSet<String>> = vec![BTreeSet::new(); grid.algos.len()];
    let mut entries = Vec::new();
    let mut machines = BTreeSet::new();
    let (mut cell_seconds, mut cells_done) = (0.0, 0);
    let mut curves: BTreeMap<usize, Vec<crate::plot::Curve>> = BTreeMap::new();
    for (d, ds) in grid.datasets.iter().enumerate() {
        for (a, algo) in grid.algos.iter().enumerate() {
            let mine: Vec<&Cell> = cells.iter().filter(|c| c.dataset == d && c.algo == a).collect();
            let (mut scores, mut last3, mut status) = (BTreeMap::new(), BTreeMap::new(), BTreeMap::new());
            let mut ends: BTreeMap<u64, Option<PhaseEnds>> = BTreeMap::new();
            let mut runs: Vec<Vec<EvalRow>> = Vec::new();
            let mut f32_fallback_seeds = 0;
            let mut final_evals = BTreeMap::new();
            let mut metrics: BTreeMap<String, MetricSeeds> =
                grid.report.metrics.iter().map(|m| (m.clone(), MetricSeeds::default())).collect();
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
                final_evals.insert(
                    c.seed,
                    done.then(|| super::final_eval::load(&c.dir, grid.report.final_episodes))
                        .flatten()
                        .map(|e| e.mean_return),
                );
                let logged = done && c.dir.join(crate::train::METRICS_FILE).exists();
                for (metric, seeds) in &mut metrics {
                    let series = if logged { crate::train::metric_series(&c.dir, metric)? } else { None };
                    seeds.insert(c.seed, series.as_deref());
                }
                if done {
                    runs.push(rows);
                    let (machine, engine, seconds) = cell_machine(&c.dir, ds)?;
                    column_machines[a].insert(machine.clone());
                    machines.insert(machine);
                    cell_seconds += seconds;
                    cells_done += 1;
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
            let normalize = |scores: &BTreeMap<u64, Option<f64>>| {
                grid.report.normalize.then(|| {
                    let reference = ds.reference.expect("checked when the grid was loaded");
                    Scores::of(scores.iter().map(|(&k, s)| (k, s.map(|s| reference.normalize(s)))).collect())
                })
            };
            let normalized = normalize(&scores);
            let (final_eval, final_eval_normalized) = if grid.report.final_episodes > 0 {
                (Some(Scores::of(final_evals.clone())), normalize(&final_evals))
            } else {
                (None, None)
            };
            entries.push(Entry {
                f32_fallback_seeds,
                normalized,
                final_eval,
                final_eval_normalized,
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
                metrics,
            });
        }
    }
    let mut first = 0;
    for sweep in &mut sweeps {
        let columns = first..first + sweep.columns.len();
        sweep.machines = column_machines[columns.clone()]
            .iter()
            .flatten()
            .cloned()
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        first = columns.end;
    }
    let results = Results {
        sweeps,
        budget: grid.budget.clone(),
        seeds: grid.seeds.clone(),
        datasets: grid.datasets.clone(),
        algos: grid.algos.iter().map(|a| a.name.clone()).collect(),
        entries,
        machines: machines.into_iter().collect(),
        cell_seconds,
        cells_done,
        final_episodes: grid.report.final_episodes,
        paper: grid.report.paper.clone(),
        metrics: grid.report.metrics.clone(),
    };
    // Only now, with every cell read: a merged report whose cells do not add up writes nothing.
    std::fs::create_dir_all(to).with_context(|| format!("create {}", to.display()))?;
    atomic_write(&to.join("results.json"), serde_json::to_string_pretty(&results)?.as_bytes())?;
    atomic_write(&to.join("results.csv"), results_csv(&results)?.as_bytes())?;
    let md = if results.budget.online.is_some() { o2o_md(&results) } else { results_md(&results) };
    atomic_write(&to.join("results.md"), md.as_bytes())?;
    let switch =
        grid.budget.online.is_some().then_some((grid.budget.steps as f64, "online fine-tuning starts"));
    for (d, series) in curves {
        let name = folder(&grid.datasets[d].name).display().to_string().replace('/', "-");
        let x_label = if switch.is_some() { "gradient step (offline, then online)" } else { "gradient step" };
        crate::plot::curves(
            &to.join(format!("curves-{name}.png")),
            &format!("{} (mean ± std over seeds)", grid.datasets[d].name),
            [x_label, "evaluation return"],
            &series,
            switch,
        )?;
    }
    for metric in &grid.report.metrics {
        metric_figures(grid, cells, to, metric)?;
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
                // A graph cell run with `log_every = 0`, or by a build whose learner logged
                // nothing, has no metrics.csv: left out, like an algorithm without the metric.
                .filter(|c| c.dir.join(crate::train::METRICS_FILE).exists())
                .filter_map(|c| crate::train::metric_series(&c.dir, metric).transpose())
                .collect::<Result<_>>()?;
            let points = seed_band(&runs);
            if !points.is_empty() {
                series.push((algo.name.clone(), points));
            }
        }
        if !series.is_empty() {
            leave_off_scale(&mut series);
            let name = folder(&ds.name).display().to_string().replace('/', "-");
            let switch = grid
                .budget
                .online
                .is_some()
                .then_some((grid.budget.steps as f64, "online fine-tuning starts"));
            crate::plot::curves(
                &out.join(format!("metric-{name}-{metric}.png")),
                &format!("{} on {} (mean ± std over seeds)", metric, ds.name),
                ["gradient step", metric],
                &series,
                switch,
            )?;
        }
    }
    Ok(())
}

/// How far above the other series' peaks (the median of their largest |mean|) a series
/// must reach to be left off a metric figure's scale.
const OFF_SCALE: f64 = 100.0;

/// Empties the series of a metric figure that would flatten the others (a diverging
/// critic's Q, 10^7 beside 10^2) and says so in its legend label, with how far it went:
/// the figure is for comparing the others, and the numbers are in the cells' metrics.csv.
fn leave_off_scale(series: &mut [crate::plot::Curve]) {
    let peak = |c: &crate::plot::Curve| c.1.iter().map(|p| p.1.abs()).fold(0.0, f64::max);
    let peaks: Vec<f64> = series.iter().map(peak).collect();
    for (i, c) in series.iter_mut().enumerate() {
        let mut others: Vec<f64> =
            peaks.iter().enumerate().filter(|&(j, _)| j != i).map(|(_, &p)| p).collect();
        if others.is_empty() {
            return;
        }
        others.sort_by(f64::total_cmp);
        let median = others[others.len() / 2];
        if peaks[i] > OFF_SCALE * median && median > 0.0 {
            c.0 = format!("{} (off the scale: up to {:.1e})", c.0, peaks[i]);
            c.1.clear();
        }
    }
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
        "final_eval_mean",
        "final_eval_two_std",
        "final_eval_normalized_mean",
        "final_eval_normalized_two_std",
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
            f(e.final_eval.as_ref().and_then(|n| n.mean)),
            f(e.final_eval.as_ref().and_then(|n| n.two_std)),
            f(e.final_eval_normalized.as_ref().and_then(|n| n.mean)),
            f(e.final_eval_normalized.as_ref().and_then(|n| n.two_std)),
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
/// second; an unfinished entry says how far its seeds are, with the figures of those done
/// (so a sweep that is still running shows what it has).
fn score_cell(e: &Entry, scores: &Scores, among: &[Option<f64>]) -> String {
    match (scores.mean, scores.two_std) {
        (Some(m), Some(t)) => {
            let dagger = if e.f32_fallback_seeds > 0 { " †" } else { "" };
            emphasize(format!("{m:.1} ± {t:.1}{dagger}"), m, among)
        }
        _ => {
            let failed = e.status.values().filter(|s| matches!(s, CellStatus::Failed { .. })).count();
            let done = e.status.values().filter(|s| **s == CellStatus::Done).count();
            let so_far: Vec<String> = scores.seeds.values().flatten().map(|v| format!("{v:.1}")).collect();
            let so_far = if so_far.is_empty() { String::new() } else { format!(": {}", so_far.join(", ")) };
            if failed > 0 {
                format!("failed ({failed} of {}{so_far})", e.status.len())
            } else if done == e.status.len() {
                "not evaluated".into()
            } else {
                format!("running ({done} of {} done{so_far})", e.status.len())
            }
        }
    }
}

/// `text` in bold if `m` is the best of `among`, underlined if the second.
fn emphasize(text: String, m: f64, among: &[Option<f64>]) -> String {
    let mut ranked: Vec<f64> = among.iter().flatten().copied().collect();
    ranked.sort_by(|x, y| y.total_cmp(x));
    if ranked.first() == Some(&m) {
        format!("**{text}**")
    } else if ranked.get(1) == Some(&m) {
        format!("<u>{text}</u>")
    } else {
        text
    }
}

fn machines_line(r: &Results) -> String {
    let mut s = String::new();
    if r.sweeps.len() > 1 {
        let parts: Vec<String> = r
            .sweeps
            .iter()
            .map(|w| {
                let on =
                    if w.machines.is_empty() { "nothing finished".into() } else { w.machines.join("; ") };
                format!("`{}` (columns {}; trained on {on})", w.out.display(), w.columns.join(", "))
            })
            .collect();
        s.push_str(&format!(
            "\nMerged from {} sweeps over the same data, seeds and budget: {}.\n",
            r.sweeps.len(),
            parts.join(", ")
        ));
    }
    s += &if r.machines.is_empty() {
        String::new()
    } else {
        let graphs = if r.budget.online.is_some() {
            "; a process graph continued with `macflow run --resume` counts its last launch"
        } else {
            ""
        };
        format!(
            "\nTrained on: {}. The {} finished cells took {:.1} h of wall time in all, added up over cells \
             (cells that ran side by side count each{graphs}).\n",
            r.machines.join("; "),
            r.cells_done,
            r.cell_seconds / 3600.0
        )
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
    s.push_str(&table(r, false, |e| Scores { seeds: e.scores.clone(), mean: e.mean, two_std: e.two_std }));
    s.push_str(&format!(
        "\nThe mean of each seed's last three evaluations ({} episodes over its last three checkpoints), \
         mean ± two standard deviations over seeds.\n\n",
        3 * r.budget.eval_episodes
    ));
    s.push_str(&table(r, false, |e| Scores {
        seeds: e.scores_last3.clone(),
        mean: e.mean_last3,
        two_std: e.two_std_last3,
    }));
    let normalized_text = |of: &str| {
        let episodes: BTreeSet<usize> =
            r.datasets.iter().filter_map(|d| d.reference.map(|r| r.episodes)).collect();
        let over = match episodes.iter().collect::<Vec<_>>()[..] {
            [&0] => "on the behaviour run's evaluation episodes".to_string(),
            [&n] => format!("over {n} evaluation episodes"),
            _ => format!("over {episodes:?} evaluation episodes (by dataset; 0: the behaviour run's)"),
        };
        format!(
            "\nNormalized score 100 × (S − S_random) / (S_expert − S_random) of {of}, mean ± two standard \
             deviations over seeds; S_random is the uniform random policy's mean return and S_expert the \
             Expert checkpoint's (exploration off), {over} (`references` in datasets.json).\n\n"
        )
    };
    let scores = |x: &Option<Scores>| x.clone().unwrap_or_else(Scores::none);
    if r.entries.iter().any(|e| e.normalized.is_some()) {
        s.push_str(&normalized_text("the final evaluation"));
        s.push_str(&table(r, true, |e| scores(&e.normalized)));
    }
    if r.final_episodes > 0 {
        s.push_str(&format!(
            "\nThe final checkpoints evaluated again over {} episodes, the same for every cell \
             (`final_eval.json`): mean return, mean ± two standard deviations over seeds.\n\n",
            r.final_episodes
        ));
        s.push_str(&table(r, false, |e| scores(&e.final_eval)));
        if r.entries.iter().any(|e| e.final_eval_normalized.is_some()) {
            s.push_str(&normalized_text(&format!(
                "the final checkpoints over {} episodes",
                r.final_episodes
            )));
            s.push_str(&table(r, true, |e| scores(&e.final_eval_normalized)));
        }
    }
    if let Some(paper) = &r.paper {
        s.push_str(&paper_md(r, paper));
    }
    let final_eval = |e: &Entry| e.final_eval.as_ref().map(|f| f.seeds.clone()).unwrap_or_default();
    let mut columns: Vec<SeedColumn> = vec![
        ("final evaluation".into(), &|e| e.scores.clone()),
        ("last three evaluations".into(), &|e| e.scores_last3.clone()),
    ];
    if r.final_episodes > 0 {
        columns.push((format!("{} episodes", r.final_episodes), &final_eval));
    }
    s.push_str(&seeds_md(r, "Each seed's return", &columns, |v| format!("{v:.1}")));
    s + &metrics_md(r) + &machines_line(r)
}

/// A column of [`seeds_md`]: its header, and each seed's figure of an entry.
type SeedColumn<'a> = (String, &'a dyn Fn(&Entry) -> BTreeMap<u64, Option<f64>>);

/// Each seed's figures behind the tables' means (`what`, e.g. "Each seed's return"), a row
/// per dataset and algorithm and a column per `(header, figures)` (– for a seed not done),
/// so a mean can be checked by hand and one seed's outlier seen.
fn seeds_md(r: &Results, what: &str, columns: &[SeedColumn], digits: fn(f64) -> String) -> String {
    let seeds = |x: BTreeMap<u64, Option<f64>>| {
        let v: Vec<String> = x.values().map(|v| v.map_or_else(|| "–".to_string(), digits)).collect();
        v.join(", ")
    };
    let headers: Vec<&str> = columns.iter().map(|(h, _)| h.as_str()).collect();
    let mut s = format!(
        "\n{what}, seeds {:?} in that order.\n\n| dataset | algorithm | {} |\n| --- | --- |{}\n",
        r.seeds,
        headers.join(" | "),
        " --- |".repeat(columns.len())
    );
    for ds in &r.datasets {
        for e in row(r, ds) {
            let cells: Vec<String> = columns.iter().map(|(_, pick)| seeds(pick(e))).collect();
            s.push_str(&format!("| {} | {} | {} |\n", ds.name, e.algo, cells.join(" | ")));
        }
    }
    s
}

/// Per `[report] metrics` statistic, each seed's value at the last logged update and its
/// least and greatest over training: where the critics settle (the figures show the
/// means over seeds, these the seeds).
fn metrics_md(r: &Results) -> String {
    let mut s = String::new();
    for metric in &r.metrics {
        let pick = |f: fn(&MetricSeeds) -> &BTreeMap<u64, Option<f64>>| {
            move |e: &Entry| e.metrics.get(metric).map(|m| f(m).clone()).unwrap_or_default()
        };
        let (last, least, greatest) = (pick(|m| &m.last), pick(|m| &m.least), pick(|m| &m.greatest));
        s.push_str(&seeds_md(
            r,
            &format!(
                "Each seed's `{metric}` from its metrics.csv (–: not done, or not logged by the algorithm): \
                 at the last logged update, and the least and the greatest over training"
            ),
            &[("last".into(), &last), ("least".into(), &least), ("greatest".into(), &greatest)],
            four_digits,
        ));
    }
    s
}

/// `v` to four significant digits (a statistic's scale differs by orders of magnitude
/// between algorithms: a critic loss of 0.03 beside a diverged one of 10^7).
fn four_digits(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let magnitude = v.abs().log10().floor() as i32;
    if magnitude < -3 {
        return format!("{v:.3e}");
    }
    let decimals = (3 - magnitude).max(0) as usize;
    format!("{v:.decimals$}")
}

/// A row per dataset (its mean return, or with `references` its S_random and S_expert), a
/// column per algorithm with `pick`'s mean ± 2std, best in bold, second underlined.
fn table(r: &Results, references: bool, pick: impl Fn(&Entry) -> Scores) -> String {
    let mut s = if references {
        format!("| dataset | S_random | S_expert | {} |\n| --- | --- | --- |", r.algos.join(" | "))
    } else {
        format!("| dataset | dataset return | {} |\n| --- | --- |", r.algos.join(" | "))
    };
    s.push_str(&format!("{}\n", " --- |".repeat(r.algos.len())));
    for ds in &r.datasets {
        let row = row(r, ds);
        let means: Vec<Option<f64>> = row.iter().map(|e| pick(e).mean).collect();
        let cells: Vec<String> = row.iter().map(|e| score_cell(e, &pick(e), &means)).collect();
        let lead = match (references, ds.reference) {
            (true, Some(reference)) => format!("{:.1} | {:.1}", reference.random, reference.expert),
            _ => format!("{:.1}", ds.mean_return),
        };
        s.push_str(&format!("| {} | {lead} | {} |\n", ds.name, cells.join(" | ")));
    }
    s
}

/// `[report.paper]` as a table laid out as the sweep's (– where the paper has no figure),
/// its best in bold and second underlined.
fn paper_md(r: &Results, paper: &PaperTable) -> String {
    let mut s = format!(
        "
For reference, {}. The datasets and the budget differ from this sweep's, so only the \
         ordering of the algorithms compares.\n\n",
        paper.source
    );
    s.push_str(&format!("| dataset | {} |\n", r.algos.join(" | ")));
    s.push_str(&format!("| --- |{}\n", " --- |".repeat(r.algos.len())));
    for ds in &r.datasets {
        let Some(row) = paper.scores.get(&ds.name) else { continue };
        let figures: Vec<Option<[f64; 2]>> = r.algos.iter().map(|a| row.get(a).copied()).collect();
        let means: Vec<Option<f64>> = figures.iter().map(|f| f.map(|[m, _]| m)).collect();
        let cells: Vec<String> = figures
            .iter()
            .map(|f| match f {
                None => "–".into(),
                Some([m, two]) => emphasize(format!("{m:.1} ± {two:.1}"), *m, &means),
            })
            .collect();
        s.push_str(&format!("| {} | {} |\n", ds.name, cells.join(" | ")));
    }
    s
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
            e.o2o.as_ref().map(pick).cloned().unwrap_or_else(Scores::none)
        };
        let online_ends: Vec<Option<f64>> = row.iter().map(|e| scores(e, |o| &o.online_end).mean).collect();
        let gains: Vec<Option<f64>> = row.iter().map(|e| scores(e, |o| &o.improvement).mean).collect();
        for e in &row {
            let offline = score_cell(e, &scores(e, |o| &o.offline_end), &[]);
            let online = score_cell(e, &scores(e, |o| &o.online_end), &online_ends);
            let gain = score_cell(e, &scores(e, |o| &o.improvement), &gains);
            s.push_str(&format!(
                "| {} | {:.1} | {} | {offline} | {online} | {gain} |\n",
                ds.name, ds.mean_return, e.algo
            ));
        }
    }
    let phase = |pick: fn(&O2oEntry) -> &Scores| {
        move |e: &Entry| e.o2o.as_ref().map(|o| pick(o).seeds.clone()).unwrap_or_default()
    };
    let (offline, online, gain) =
        (phase(|o| &o.offline_end), phase(|o| &o.online_end), phase(|o| &o.improvement));
    s.push_str(&seeds_md(
        r,
        "Each seed's return",
        &[
            ("offline end".into(), &offline),
            ("online end".into(), &online),
            ("online − offline".into(), &gain),
        ],
        |v| format!("{v:.1}"),
    ));
    s + &metrics_md(r) + &machines_line(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::Reference;

    #[test]
    fn a_diverging_series_is_left_off_a_metric_figure_by_name() {
        let curve = |name: &str, ys: &[f64]| -> crate::plot::Curve {
            (name.into(), ys.iter().enumerate().map(|(i, &y)| (i as f64, y, 1.0)).collect())
        };
        let mut series = vec![
            curve("macflow", &[150.0, 282.0]),
            curve("matd3bc", &[80.0, -154.0]),
            curve("icq", &[200.0, 6.2e7]),
        ];
        leave_off_scale(&mut series);
        assert_eq!(series[2].0, "icq (off the scale: up to 6.2e7)");
        assert!(series[2].1.is_empty());
        assert_eq!((series[0].1.len(), series[1].1.len()), (2, 2), "the others stay");
        // 100 times the others' median peak (282) is the line: 28,000 stays.
        let mut close = vec![curve("a", &[282.0]), curve("b", &[154.0]), curve("c", &[28_000.0])];
        leave_off_scale(&mut close);
        assert!(close.iter().all(|c| c.1.len() == 1 && !c.0.contains("off the scale")));
    }

    #[test]
    fn the_table_ranks_normalized_entries_and_names_the_references() {
        let reference = Reference { random: -20.0, expert: -10.0, episodes: 100 };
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
                // The last three evaluations: 0.5 above the final one.
                scores_last3: scores.iter().map(|(&k, v)| (k, v.map(|v| v + 0.5))).collect(),
                status: [(0, CellStatus::Done), (1, CellStatus::Done)].into(),
                mean: s.mean,
                two_std: s.two_std,
                mean_last3: s.mean.map(|m| m + 0.5),
                two_std_last3: s.two_std,
                normalized: Some(Scores::of(
                    scores.iter().map(|(&k, v)| (k, v.map(|v| reference.normalize(v)))).collect(),
                )),
                // a: not evaluated again; b and c: 1 below their final evaluations.
                final_eval: Some(Scores::of(
                    scores.iter().map(|(&k, v)| (k, v.filter(|_| algo != "a").map(|v| v - 1.0))).collect(),
                )),
                final_eval_normalized: None,
                scores,
                o2o: None,
                // q_mean: seed 0 ends at 31.94 after rising to 32.5; seed 1 not logged.
                metrics: [(
                    "q_mean".into(),
                    MetricSeeds {
                        last: [(0, Some(31.94)), (1, None)].into(),
                        least: [(0, Some(-0.004217)), (1, None)].into(),
                        greatest: [(0, Some(32.5)), (1, None)].into(),
                    },
                )]
                .into(),
            }
        };
        let r = Results {
            sweeps: vec![],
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
            cell_seconds: 0.0,
            cells_done: 0,
            final_episodes: 1000,
            paper: Some(PaperTable {
                source: "Table 9 of a paper".into(),
                scores: [(
                    "mpe-spread/medium".into(),
                    [("a".into(), [29.3, 4.8]), ("c".into(), [80.1, 20.6])].into(),
                )]
                .into(),
            }),
            metrics: vec!["q_mean".into()],
        };
        let md = results_md(&r);
        assert!(md.contains("For reference, Table 9 of a paper."), "{md}");
        assert!(md.contains("| mpe-spread/medium | <u>29.3 ± 4.8</u> | – | **80.1 ± 20.6** |"), "{md}");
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
        assert!(md.contains("(exploration off), over 100 evaluation episodes (`references`"), "{md}");
        assert!(md.contains("evaluated again over 1000 episodes, the same for every cell"), "{md}");
        assert!(
            md.contains(
                "| mpe-spread/medium | -21.0 | not evaluated | **-13.0 ± 0.0** | <u>-19.0 ± 2.0 †</u> |"
            ),
            "{md}"
        );
        assert!(
            md.contains(
                "| mpe-spread/medium | -21.0 | <u>-13.5 ± 2.0</u> | **-11.5 ± 0.0** | -17.5 ± 2.0 † |"
            ),
            "the last three evaluations' table: {md}"
        );
        assert!(md.contains("Each seed's return, seeds [0, 1] in that order."), "{md}");
        assert!(
            md.contains("| mpe-spread/medium | a | -15.0, -13.0 | -14.5, -12.5 | –, – |"),
            "a's seeds, not evaluated again: {md}"
        );
        assert!(
            md.contains("| mpe-spread/medium | c | -19.0, -17.0 | -18.5, -16.5 | -20.0, -18.0 |"),
            "{md}"
        );
        assert!(md.contains("Each seed's `q_mean` from its metrics.csv"), "{md}");
        assert!(md.contains("| mpe-spread/medium | b | 31.94, – | -0.004217, – | 32.50, – |"), "{md}");
        let csv = results_csv(&r).unwrap();
        assert!(csv.lines().nth(2).unwrap().ends_with(",80,0,-13,0,,"), "{csv}");
    }

    #[test]
    fn a_statistic_is_written_to_four_significant_digits() {
        let f: Vec<String> = [219.347, 2.0346, -0.03125, 1.3e5, 6.2e-5, 0.0].map(four_digits).into();
        assert_eq!(f, ["219.3", "2.035", "-0.03125", "130000", "6.200e-5", "0"]);
    }

    #[test]
    fn an_unfinished_entry_shows_the_seeds_done_so_far() {
        let scores: BTreeMap<u64, Option<f64>> = [(0, Some(-15.04)), (1, None), (2, Some(-13.0))].into();
        let s = Scores::of(scores.clone());
        assert_eq!((s.mean, s.two_std), (None, None));
        let mut e = Entry {
            dataset: "d".into(),
            algo: "a".into(),
            scores: scores.clone(),
            scores_last3: scores,
            status: [(0, CellStatus::Done), (1, CellStatus::Running), (2, CellStatus::Done)].into(),
            mean: None,
            two_std: None,
            mean_last3: None,
            two_std_last3: None,
            f32_fallback_seeds: 0,
            normalized: None,
            final_eval: None,
            final_eval_normalized: None,
            o2o: None,
            metrics: BTreeMap::new(),
        };
        assert_eq!(score_cell(&e, &s, &[]), "running (2 of 3 done: -15.0, -13.0)");
        assert_eq!(score_cell(&e, &Scores::none(), &[]), "running (2 of 3 done)");
        e.status.insert(1, CellStatus::Failed { error: "diverged".into() });
        assert_eq!(score_cell(&e, &s, &[]), "failed (1 of 3: -15.0, -13.0)");
    }
}
