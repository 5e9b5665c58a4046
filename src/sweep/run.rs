//! Training a grid's cells: each a `macflow train` (or `macflow run`) child process,
//! `jobs` at a time, with a progress bar over the grid and a line per finished cell. Without
//! a terminal (a sweep logging to a file) there is no bar: a line says when each cell
//! starts, and each finished cell's line carries the grid's count and ETA.
use super::{Cell, CellStatus, FAILED, Grid};
use crate::eval::{EvalLog, PhaseEnds};
use crate::fsutil::atomic_write;
use anyhow::{Context, Result, ensure};
use std::path::Path;

/// The compute threads each of `jobs` concurrent cells gets on a machine of `cores`
/// cores: an equal share, at least one, so that cells side by side do not oversubscribe
/// the cores. `None` where the user has set
/// `RAYON_NUM_THREADS` (the cells inherit it) or where one cell has every core.
pub fn threads_per_cell(jobs: usize, cores: usize, user_set: bool) -> Option<usize> {
    (!user_set && jobs > 1).then(|| (cores / jobs).max(1))
}

/// Runs the grid's unfinished cells, `jobs` at a time, as child processes of `exe`
/// (`macflow`), each on its share of the cores ([`threads_per_cell`]); the thread count
/// does not change a cell's numbers, since no product splits its sums across threads.
/// Returns the number of cells that failed.
pub fn run(grid: &Grid, out: &Path, exe: &Path, jobs: usize) -> Result<usize> {
    ensure!(jobs >= 1, "--jobs must be at least 1");
    let threads = threads_per_cell(
        jobs,
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        std::env::var_os("RAYON_NUM_THREADS").is_some(),
    );
    // Made, and held until the grid is through: a second sweep into `out` would train its
    // cells twice.
    let _claim = crate::fsutil::lock_dir(out, "macflow sweep")?;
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
    let (mut trained, mut trained_seconds) = (0usize, 0.0);
    let (mut queue, mut failed) = (todo.into_iter(), 0usize);
    // A finished cell's final evaluation (`[report] final_episodes`) takes a job slot as soon
    // as the cell ends, before the next cell starts, so a sweep stopped halfway has it for
    // every cell it finished; the cells found done start the queue (one evaluated by an
    // earlier run is skipped by `evaluate_cell`). An evaluation that fails stops the sweep
    // once the grid is through.
    let evaluating = grid.report.final_episodes > 0;
    let mut to_evaluate: std::collections::VecDeque<&Cell> =
        cells.iter().filter(|c| evaluating && c.status() == CellStatus::Done).collect();
    let mut eval_error = None;
    std::thread::scope(|scope| -> Result<()> {
        let mut running: Vec<Job> = Vec::new();
        loop {
            while running.len() < jobs {
                if let Some(cell) = to_evaluate.pop_front() {
                    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads.unwrap_or(0)).build()?;
                    let eval =
                        scope.spawn(move || pool.install(|| super::final_eval::evaluate_cell(grid, cell)));
                    running.push(Job::Evaluate(cell, eval));
                    continue;
                }
                let Some(cell) = queue.next() else { break };
                if bar.is_hidden() {
                    say(&bar, format!("start  {}", label(grid, cell)));
                }
                running.push(Job::Train(
                    cell,
                    spawn_cell(grid, cell, exe, threads)?,
                    std::time::Instant::now(),
                ));
            }
            if running.is_empty() {
                return Ok(());
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
            let mut i = 0;
            while i < running.len() {
                let finished = match &mut running[i] {
                    Job::Train(_, child, _) => child.try_wait()?.is_some(),
                    Job::Evaluate(_, eval) => eval.is_finished(),
                };
                if !finished {
                    i += 1;
                    continue;
                }
                match running.swap_remove(i) {
                    Job::Evaluate(cell, eval) => {
                        let outcome =
                            eval.join().unwrap_or_else(|_| Err(anyhow::anyhow!("the evaluation panicked")));
                        match outcome {
                            Ok(Some(line)) => say(&bar, line),
                            Ok(None) => {}
                            Err(e) => {
                                say(&bar, format!("final  {}: {e:#}", label(grid, cell)));
                                eval_error.get_or_insert(e);
                            }
                        }
                    }
                    Job::Train(cell, mut child, t0) => {
                        let status = child.wait()?;
                        let seconds = cell_seconds(cell, t0);
                        trained += 1;
                        trained_seconds += seconds;
                        bar.inc(1);
                        let count = progress(&bar, trained_seconds / trained as f64, jobs);
                        if status.success() {
                            say(&bar, format!("{}; {count}", done_line(grid, cell, seconds)));
                            if evaluating {
                                to_evaluate.push_back(cell);
                            }
                        } else {
                            failed += 1;
                            say(
                                &bar,
                                format!("{}; {count}", record_failure(cell, status, &label(grid, cell))?),
                            );
                        }
                        bar.set_message(format!("{:.0} min so far", started.elapsed().as_secs_f64() / 60.0));
                    }
                }
            }
        }
    })?;
    bar.finish_and_clear();
    eval_error.map_or(Ok(failed), Err)
}

/// Where the grid stands, for the finished cells' lines: `k/N cells, eta …` from the bar's
/// count; the ETA is the cells left times `cell_seconds` (the mean wall time of the cells
/// this call has finished, each over all its pieces), over the `jobs` that run them side by
/// side.
fn progress(bar: &indicatif::ProgressBar, cell_seconds: f64, jobs: usize) -> String {
    let (done, total) = (bar.position(), bar.length().unwrap_or(0));
    let mut line = format!("{done}/{total} cells");
    if done < total {
        let eta = eta_seconds(cell_seconds, (total - done) as usize, jobs);
        line += &format!(", eta {}", indicatif::HumanDuration(std::time::Duration::from_secs_f64(eta)));
    }
    line
}

/// `left` cells of `cell_seconds` each, `jobs` at a time (fewer once fewer are left).
fn eta_seconds(cell_seconds: f64, left: usize, jobs: usize) -> f64 {
    cell_seconds * left as f64 / jobs.min(left).max(1) as f64
}

/// A job slot's occupant: a cell being trained, or a finished cell's final evaluation.
enum Job<'s, 'c> {
    Train(&'c Cell, std::process::Child, std::time::Instant),
    Evaluate(&'c Cell, std::thread::ScopedJoinHandle<'s, Result<Option<String>>>),
}

fn label(grid: &Grid, cell: &Cell) -> String {
    format!("{} {} seed{}", grid.datasets[cell.dataset].name, grid.algos[cell.algo].name, cell.seed)
}

/// Starts the cell's `macflow train` (or `macflow run`) child, its output in the cell's log.
fn spawn_cell(grid: &Grid, cell: &Cell, exe: &Path, threads: Option<usize>) -> Result<std::process::Child> {
    std::fs::create_dir_all(&cell.dir)?;
    let _ = std::fs::remove_file(cell.dir.join(FAILED));
    let log = std::fs::File::create(cell.log())?;
    let mut cmd = std::process::Command::new(exe);
    // The error line, not a backtrace, is what failed.json keeps.
    cmd.args(cell.args(grid)?).env("RUST_LIB_BACKTRACE", "0").stdout(log.try_clone()?).stderr(log);
    if let Some(t) = threads {
        cmd.env("RAYON_NUM_THREADS", t.to_string());
    }
    crate::runtime::supervisor::die_with_parent(&mut cmd);
    cmd.spawn().with_context(|| format!("cannot start {}", exe.display()))
}

/// A finished cell's wall time: its run's own record (`seconds` in `report.json`), which
/// adds up every piece of a cell resumed after an interruption, or else the time since this
/// call started it.
fn cell_seconds(cell: &Cell, t0: std::time::Instant) -> f64 {
    std::fs::read_to_string(cell.dir.join("report.json"))
        .ok()
        .and_then(|text| serde_json::from_str::<serde_json::Value>(&text).ok())
        .and_then(|v| v["seconds"].as_f64())
        .unwrap_or_else(|| t0.elapsed().as_secs_f64())
}

/// The line for a cell that finished: its final return (a graph's: at the end of each phase).
fn done_line(grid: &Grid, cell: &Cell, seconds: f64) -> String {
    let rows = EvalLog::open(&cell.dir).map(|l| l.rows().to_vec()).unwrap_or_default();
    let f = |x: Option<f64>| x.map(|s| format!("{s:.2}")).unwrap_or_else(|| "?".into());
    let score = if cell.graph {
        let e = PhaseEnds::of(&rows);
        format!("return {} at the end of offline, {} at the end of online", f(e.offline_end), f(e.online_end))
    } else {
        format!("final return {}", f(rows.last().map(|r| r.mean_return)))
    };
    format!("done   {}: {score} ({:.1} min)", label(grid, cell), seconds / 60.0)
}

/// Writes the failed cell's `failed.json` (its error line and exit status) and returns the
/// line to show.
fn record_failure(cell: &Cell, status: std::process::ExitStatus, label: &str) -> Result<String> {
    let log = std::fs::read_to_string(cell.log()).unwrap_or_default();
    let error = log
        .lines()
        .find_map(|l| l.strip_prefix("Error: "))
        .or_else(|| log.lines().rev().find(|l| !l.trim().is_empty()))
        .unwrap_or("exited without a message")
        .to_string();
    atomic_write(
        &cell.dir.join(FAILED),
        serde_json::to_string_pretty(&serde_json::json!({ "error": error, "exit": status.to_string() }))?
            .as_bytes(),
    )?;
    Ok(format!("failed {label}: {error}"))
}

/// A line above the bar, or on stdout when there is no terminal (and so no bar).
fn say(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() { println!("{line}") } else { bar.println(line) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn concurrent_cells_share_the_cores() {
        assert_eq!(threads_per_cell(1, 2, false), None, "one cell has every core");
        assert_eq!(threads_per_cell(2, 2, false), Some(1));
        assert_eq!(threads_per_cell(2, 16, false), Some(8));
        assert_eq!(threads_per_cell(3, 2, false), Some(1), "at least one thread");
        assert_eq!(threads_per_cell(2, 2, true), None, "the user's RAYON_NUM_THREADS stands");
    }

    #[test]
    fn the_eta_spreads_the_cells_left_over_the_jobs() {
        // 23 cells of 30 minutes left, two at a time: 5.75 hours (not 11.5, as the time
        // since the start over one finished cell would say while its twin is nearly done).
        assert_eq!(eta_seconds(1800.0, 23, 2), 1800.0 * 11.5);
        assert_eq!(eta_seconds(1800.0, 1, 2), 1800.0, "the last cell runs alone");
        assert_eq!(eta_seconds(1800.0, 4, 1), 7200.0);
    }
}
