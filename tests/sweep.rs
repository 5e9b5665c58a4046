//! Resumable training runs and the sweeps built on them, with real processes.
mod common;

use std::path::Path;
use std::process::{Command, Stdio};

fn macflow(args: &[&str], cwd: &Path) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_macflow")).args(args).current_dir(cwd).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Starts `macflow args` in `cwd` and kills it (SIGKILL) as soon as `file` exists; panics if
/// the process ends first.
fn kill_when_written(args: &[&str], cwd: &Path, file: &Path) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(args)
        .current_dir(cwd)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !file.exists() {
        assert!(child.try_wait().unwrap().is_none(), "{args:?} ended before writing {}", file.display());
        assert!(t0.elapsed().as_secs() < 300, "no {} after 300 s", file.display());
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
}

/// The tensors of two safetensors files (names, shapes and values; not the metadata, which
/// holds per-process parameter ids).
fn tensors(path: &Path) -> Vec<(String, Vec<usize>, Vec<u8>)> {
    let bytes = read(path);
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<_> =
        file.tensors().into_iter().map(|(name, t)| (name, t.shape().to_vec(), t.data().to_vec())).collect();
    out.sort();
    out
}

/// The training options of the resume test, writing to `out`.
fn train_args(out: &str) -> Vec<String> {
    let args = "train --algo macflow --env hopper-3x1 --dataset d.safetensors --steps 600 --eval-every 100 \
                --eval-episodes 1 --log-every 10 --hidden 16,16 --batch-size 8 --resume --out";
    args.split_whitespace().map(String::from).chain([out.to_string()]).collect()
}

#[test]
fn a_killed_training_run_resumes_to_the_uninterrupted_result() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) =
        macflow(&["collect", "--env", "hopper-3x1", "--episodes", "3", "--out", "d.safetensors"], dir.path());
    assert!(ok, "{err}");
    let whole = train_args("whole");
    let (ok, _, err) = macflow(&whole.iter().map(String::as_str).collect::<Vec<_>>(), dir.path());
    assert!(ok, "{err}");
    assert!(!dir.path().join("whole/resume").exists() && !dir.path().join("whole/train_state.json").exists());

    // Kill -9 once the first resume point is committed, then resume with the same command.
    let cut = train_args("cut");
    let state = dir.path().join("cut/train_state.json");
    kill_when_written(&cut.iter().map(String::as_str).collect::<Vec<_>>(), dir.path(), &state);
    assert!(!dir.path().join("cut/report.json").exists(), "killed before the end");
    // Other options on the killed run's directory are refused, and change nothing.
    let mut other = cut.clone();
    other[8] = "700".into(); // the value of --steps
    let (ok, _, err) = macflow(&other.iter().map(String::as_str).collect::<Vec<_>>(), dir.path());
    assert!(!ok && err.contains("other options"), "{err}");
    let (ok, _, err) = macflow(&cut.iter().map(String::as_str).collect::<Vec<_>>(), dir.path());
    assert!(ok, "{err}");
    for f in ["evals.csv", "metrics.csv"] {
        assert!(
            read(&dir.path().join("whole").join(f)) == read(&dir.path().join("cut").join(f)),
            "{f} differs"
        );
    }
    let net = |run: &str| tensors(&dir.path().join(run).join("checkpoint.safetensors"));
    assert!(!net("whole").is_empty() && net("whole") == net("cut"), "the final networks differ");
    // A finished run is not run again.
    let (ok, _, err) = macflow(&cut.iter().map(String::as_str).collect::<Vec<_>>(), dir.path());
    assert!(!ok && err.contains("finished"), "{err}");
}

/// `macflow sweep --jobs N` gives each of its N cells 1/N of the cores
/// (`RAYON_NUM_THREADS`), which is sound only if a run's numbers do not depend on its
/// thread count: here at a size where the matrix products and the critic heads do split
/// across threads, in f32 and in bf16.
#[test]
fn a_training_run_gives_the_same_numbers_on_one_thread_and_on_two() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) = macflow(
        &["collect", "--env", "hopper-3x1", "--episodes", "30", "--out", "d.safetensors"],
        dir.path(),
    );
    assert!(ok, "{err}");
    for matmul in ["f32", "bf16"] {
        let run = |threads: &str| {
            let out = format!("{matmul}-{threads}");
            let config = format!(r#"{{"matmul":"{matmul}"}}"#);
            let o = Command::new(env!("CARGO_BIN_EXE_macflow"))
                .args(["train", "--algo", "macflow", "--env", "hopper-3x1", "--dataset", "d.safetensors"])
                .args(["--steps", "6", "--eval-every", "3", "--eval-episodes", "1", "--log-every", "1"])
                .args(["--hidden", "512,512", "--batch-size", "256", "--config", &config, "--out", &out])
                .env("RAYON_NUM_THREADS", threads)
                .current_dir(dir.path())
                .output()
                .unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            let run = dir.path().join(out);
            (
                read(&run.join("metrics.csv")),
                read(&run.join("evals.csv")),
                tensors(&run.join("checkpoint.safetensors")),
            )
        };
        assert!(run("1") == run("2"), "{matmul}: one thread and two threads trained differently");
    }
}

const SWEEP: &str = r#"
out = "OUT"
seeds = [0, 1]
datasets = ["d.safetensors"]

[budget]
steps = 60
eval_every = 20
eval_episodes = 1
batch_size = 8
hidden = [16, 16]
log_every = 10

[[algos]]
algo = "bc"

[[algos]]
algo = "flow-bc"

[[algos]]
algo = "bc"
name = "bc-diverging"
config = { adam = { lr = 1e30 } }

[report]
metrics = ["bc_loss"]
final_episodes = 3
"#;

fn write_sweep(dir: &Path, name: &str, out: &str) {
    std::fs::write(dir.join(name), SWEEP.replace("OUT", out)).unwrap();
}

fn results(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&read(path)).unwrap()
}

/// The last evaluation's mean return of each seed of a cell, from its evals.csv.
fn final_returns(out: &Path, algo: &str) -> Vec<f64> {
    (0..2)
        .map(|seed| {
            let text = std::fs::read_to_string(out.join(format!("d/{algo}/seed{seed}/evals.csv"))).unwrap();
            let last = text.lines().last().unwrap();
            // phase,updates,env_steps,episodes,mean,...
            last.split(',').nth(4).unwrap().parse().unwrap()
        })
        .collect()
}

#[test]
fn a_sweep_trains_its_grid_reports_seed_statistics_and_resumes_after_kill_9() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) =
        macflow(&["collect", "--env", "hopper-3x1", "--episodes", "3", "--out", "d.safetensors"], dir.path());
    assert!(ok, "{err}");
    write_sweep(dir.path(), "whole.toml", "whole");
    let (ok, out, err) = macflow(&["sweep", "whole.toml"], dir.path());
    // One column always diverges: the sweep says so, and finishes the other cells.
    assert!(!ok && err.contains("2 cell(s) failed"), "{err}");
    assert!(
        out.contains("done   d.safetensors bc seed0")
            && out.contains("failed d.safetensors bc-diverging seed1"),
        "{out}"
    );
    // Without a terminal there is no bar: each cell's start has a line, and each finished
    // cell's line counts the grid (seed-major order: bc-diverging seed1 is the sixth).
    let line = |prefix: &str| out.lines().find(|l| l.starts_with(prefix)).unwrap_or_else(|| panic!("{out}"));
    let at = |l: &str| out.find(l).unwrap_or_else(|| panic!("no '{l}' in {out}"));
    assert!(at("start  d.safetensors bc seed0") < at("done   d.safetensors bc seed0"), "{out}");
    assert!(line("done   d.safetensors bc seed0").contains("; 1/6 cells, eta "), "{out}");
    assert!(line("failed d.safetensors bc-diverging seed1").ends_with("; 6/6 cells"), "{out}");
    let whole = dir.path().join("whole");
    let r = results(&whole.join("results.json"));
    for (i, algo) in ["bc", "flow-bc"].iter().enumerate() {
        let xs = final_returns(&whole, algo);
        let mean = (xs[0] + xs[1]) / 2.0;
        let two_std = 2.0 * ((xs[0] - mean).powi(2) / 2.0 + (xs[1] - mean).powi(2) / 2.0).sqrt();
        let e = &r["entries"][i];
        assert_eq!(e["algo"], *algo);
        assert!((e["mean"].as_f64().unwrap() - mean).abs() < 1e-9, "{e}");
        assert!((e["two_std"].as_f64().unwrap() - two_std).abs() < 1e-9, "{e}");
    }
    // The machine time is the finished cells' recorded wall times added up.
    let seconds: f64 = ["bc", "flow-bc"]
        .iter()
        .flat_map(|a| (0..2).map(move |k| format!("d/{a}/seed{k}/report.json")))
        .map(|f| results(&whole.join(f))["seconds"].as_f64().unwrap())
        .sum();
    assert_eq!(r["cells_done"], 4);
    // Every finished cell's final checkpoint, evaluated again over the same 3 episodes.
    for (i, algo) in ["bc", "flow-bc"].iter().enumerate() {
        let again: Vec<f64> = (0..2)
            .map(|k| {
                let dir = whole.join(format!("d/{algo}/seed{k}"));
                let e = results(&dir.join("final_eval.json"));
                let want = macflow::train::eval_checkpoint(
                    &dir.join("checkpoint.safetensors"),
                    "hopper-3x1",
                    3,
                    macflow::sweep::final_eval::episodes_seed(),
                    macflow::nn::DeviceKind::Flex,
                    1,
                )
                .unwrap();
                assert_eq!(
                    (e["episodes"].as_u64(), e["mean_return"].as_f64()),
                    (Some(3), Some(want.mean_return))
                );
                want.mean_return
            })
            .collect();
        let mean = r["entries"][i]["final_eval"]["mean"].as_f64().unwrap();
        assert!((mean - (again[0] + again[1]) / 2.0).abs() < 1e-9, "{}", r["entries"][i]);
    }
    assert!(!whole.join("d/bc-diverging/seed0/final_eval.json").exists(), "a failed cell is not evaluated");
    // Each cell is evaluated as it finishes (a sweep stopped halfway has its finished cells'
    // final evaluations), not all at the end: with one job, the first cell's evaluation
    // comes before the next cell ends.
    assert!(at("final  d.safetensors bc seed0") < at("done   d.safetensors bc seed1"), "{out}");
    assert!((r["cell_seconds"].as_f64().unwrap() - seconds).abs() < 1e-9, "{}", r["cell_seconds"]);
    let failed = &r["entries"][2];
    assert!(failed["mean"].is_null() && failed["status"]["0"]["status"] == "failed", "{failed}");
    assert!(failed["status"]["0"]["error"].as_str().unwrap().contains("diverged"), "{failed}");
    let md = std::fs::read_to_string(whole.join("results.md")).unwrap();
    assert!(md.contains("failed (2 of 2)") && md.contains("**") && md.contains("<u>"), "{md}");
    assert!(whole.join("results.csv").is_file() && whole.join("curves-d.png").is_file());
    assert!(whole.join("metric-d-bc_loss.png").is_file(), "the [report] metrics figure");
    // And each seed's bc_loss at the last logged update, least and greatest, as its
    // metrics.csv has them.
    for seed in 0..2 {
        let text = std::fs::read_to_string(whole.join(format!("d/bc/seed{seed}/metrics.csv"))).unwrap();
        let mut lines = text.lines();
        let col = lines.next().unwrap().split(',').position(|h| h == "bc_loss").unwrap();
        let xs: Vec<f64> = lines.map(|l| l.split(',').nth(col).unwrap().parse().unwrap()).collect();
        let m = &r["entries"][0]["metrics"]["bc_loss"];
        let k = seed.to_string();
        assert_eq!(m["last"][&k].as_f64(), xs.last().copied(), "{m}");
        assert_eq!(m["least"][&k].as_f64(), xs.iter().copied().reduce(f64::min), "{m}");
        assert_eq!(m["greatest"][&k].as_f64(), xs.iter().copied().reduce(f64::max), "{m}");
    }
    assert!(md.contains("Each seed's `bc_loss` from its metrics.csv"), "{md}");
    assert!(r["entries"][2]["metrics"]["bc_loss"]["last"]["0"].is_null(), "a failed cell has none");
    // A statistic the sweep file does not name, asked for by the report's --metrics.
    let (ok, out, err) = macflow(&["sweep", "report", "whole", "--metrics", "flow_loss"], dir.path());
    assert!(ok && out.contains("Each seed's `flow_loss` from its metrics.csv"), "{out}{err}");
    assert!(whole.join("metric-d-flow_loss.png").is_file());
    let with_flow = results(&whole.join("results.json"));
    assert_eq!(with_flow["metrics"], serde_json::json!(["bc_loss", "flow_loss"]));
    assert!(with_flow["entries"][1]["metrics"]["flow_loss"]["last"]["1"].is_f64(), "flow-bc logs it");
    assert!(with_flow["entries"][0]["metrics"]["flow_loss"]["last"]["0"].is_null(), "bc does not");

    // The same sweep, killed -9 once its first cell is done, then run again.
    write_sweep(dir.path(), "cut.toml", "cut");
    let first = dir.path().join("cut/d/bc/seed0/report.json");
    kill_when_written(&["sweep", "cut.toml"], dir.path(), &first);
    let done_then = std::fs::metadata(&first).unwrap().modified().unwrap();
    assert!(!dir.path().join("cut/d/flow-bc/seed1/report.json").exists(), "killed mid-sweep");
    // Resumed two cells at a time, each on its share of the cores.
    let (ok, out, err) = macflow(&["sweep", "cut.toml", "--jobs", "2"], dir.path());
    assert!(!ok && err.contains("2 cell(s) failed"), "{err}");
    assert!(!out.contains("done   d.safetensors bc seed0"), "the finished cell ran again: {out}");
    assert_eq!(std::fs::metadata(&first).unwrap().modified().unwrap(), done_then);
    let cut = results(&dir.path().join("cut/results.json"));
    assert_eq!(cut["entries"], r["entries"], "the resumed sweep's results differ");

    // Each cell names the data it trained on; a sweep folder refuses a dataset remade
    // since (other transitions under the same name), and leaves its cells as they were.
    let grid = results(&whole.join("sweep.json"));
    let sha = grid["datasets"][0]["data_sha256"].as_str().unwrap().to_string();
    assert_eq!(sha.len(), 64, "{grid}");
    assert_eq!(results(&whole.join("d/bc/seed0/report.json"))["data_sha256"], sha.as_str());
    let (ok, _, err) = macflow(
        &["collect", "--env", "hopper-3x1", "--episodes", "4", "--out", "d.safetensors", "--force"],
        dir.path(),
    );
    assert!(ok, "{err}");
    let (ok, _, err) = macflow(&["sweep", "whole.toml"], dir.path());
    assert!(
        !ok && err.contains("was swept on other data under d.safetensors") && err.contains(&sha),
        "{err}"
    );
    assert_eq!(results(&whole.join("sweep.json"))["datasets"][0]["data_sha256"], sha.as_str());
}

/// `sweep` made offline-to-online: its budget followed by 60 online env steps with `phases`.
fn online(sweep: &str, phases: &str) -> String {
    sweep.replace("\n[report]\nmetrics = [\"bc_loss\"]\nfinal_episodes = 3\n", "").replace(
        "log_every = 10\n",
        &format!("log_every = 10\n\n[budget.online]\nsteps = 60\nphases = {{ {phases} }}\n"),
    )
}

const O2O_SWEEP: &str = r#"
out = "OUT"
seeds = [0]
datasets = ["d.safetensors"]

[budget]
steps = 40
eval_every = 20
eval_episodes = 1
batch_size = 8
hidden = [16, 16]
log_every = 10

[budget.online]
steps = 60
phases = { lockstep = true, learning_starts = 10, publish_every = 5 }

[[algos]]
algo = "macflow"

[[algos]]
algo = "matd3bc"

[report]
metrics = ["critic_loss"]
"#;

/// An offline-to-online sweep runs its cells as process graphs; the report's returns at
/// the end of each phase are the cells' evaluations, and a sweep killed -9 inside a cell
/// resumes that run (in lockstep) to the same report.
#[test]
fn an_o2o_sweep_reports_each_phase_end_from_its_graphs_and_resumes_after_kill_9() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) =
        macflow(&["collect", "--env", "hopper-3x1", "--episodes", "3", "--out", "d.safetensors"], dir.path());
    assert!(ok, "{err}");
    std::fs::write(dir.path().join("whole.toml"), O2O_SWEEP.replace("OUT", "whole")).unwrap();
    let (ok, out, err) = macflow(&["sweep", "whole.toml"], dir.path());
    assert!(ok, "{out}\n{err}");
    assert!(out.contains("at the end of offline") && out.contains("online − offline"), "{out}");
    let whole = dir.path().join("whole");
    let r = results(&whole.join("results.json"));
    for (i, algo) in ["macflow", "matd3bc"].iter().enumerate() {
        let cell = whole.join(format!("d/{algo}/seed0"));
        assert!(cell.join("graph.toml").is_file() && cell.join("rollouts.safetensors").is_file());
        // phase, updates, mean return of each evaluation: offline every 20 updates, then
        // online every 20 updates in all and after the last (50 online updates: 60 env
        // steps, the first 10 before learning starts).
        let rows: Vec<(String, u64, f64)> = std::fs::read_to_string(cell.join("evals.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                (f[0].to_string(), f[1].parse().unwrap(), f[4].parse().unwrap())
            })
            .collect();
        let phases: Vec<(&str, u64)> = rows.iter().map(|(p, u, _)| (p.as_str(), *u)).collect();
        assert_eq!(
            phases,
            [
                ("offline", 0),
                ("offline", 20),
                ("offline", 40),
                ("online", 60),
                ("online", 80),
                ("online", 90)
            ],
            "{algo}"
        );
        let o2o = &r["entries"][i]["o2o"];
        let (offline_end, online_end) = (rows[2].2, rows[5].2);
        assert_eq!(o2o["offline_end"]["mean"].as_f64().unwrap(), offline_end, "{algo}: {o2o}");
        assert_eq!(o2o["online_end"]["mean"].as_f64().unwrap(), online_end, "{algo}: {o2o}");
        assert_eq!(o2o["improvement"]["seeds"]["0"].as_f64().unwrap(), online_end - offline_end);
        assert_eq!(o2o["improvement"]["two_std"].as_f64().unwrap(), 0.0, "one seed");
        // results.md's table of seeds: each phase end of seed 0, and their difference.
        let md = std::fs::read_to_string(whole.join("results.md")).unwrap();
        let seed_row = format!(
            "| d.safetensors | {algo} | {offline_end:.1} | {online_end:.1} | {:.1} |",
            online_end - offline_end
        );
        assert!(md.contains(&seed_row), "{seed_row} in {md}");
        // The learner's statistics every 10 updates over both phases (40 offline, 50 online).
        let steps: Vec<u64> = std::fs::read_to_string(cell.join("metrics.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').next().unwrap().parse().unwrap())
            .collect();
        assert_eq!(steps, (1..=9).map(|k| 10 * k).collect::<Vec<u64>>(), "{algo}");
    }
    assert!(whole.join("curves-d.png").is_file() && whole.join("metric-d-critic_loss.png").is_file());

    // Killed -9 once the first cell's learner has checkpointed, then run again.
    std::fs::write(dir.path().join("cut.toml"), O2O_SWEEP.replace("OUT", "cut")).unwrap();
    let first = dir.path().join("cut/d/macflow/seed0");
    kill_when_written(&["sweep", "cut.toml"], dir.path(), &first.join("learner_state.json"));
    assert!(!first.join("learner_report.json").exists(), "killed before the cell ended");
    let (ok, out, err) = macflow(&["sweep", "cut.toml"], dir.path());
    assert!(ok, "{out}\n{err}");
    let cut = results(&dir.path().join("cut/results.json"));
    assert_eq!(cut["entries"], r["entries"], "the resumed sweep's results differ");
    let report = results(&first.join("report.json"));
    assert_eq!(report["resumed"], true, "{report}");
    // The resumed learner kept the rows up to its checkpoint and made the rest again.
    let metrics = |run: &Path| std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(metrics(&first), metrics(&whole.join("d/macflow/seed0")));
}

#[test]
fn bad_sweep_files_are_refused_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) =
        macflow(&["collect", "--env", "hopper-3x1", "--episodes", "1", "--out", "d.safetensors"], dir.path());
    assert!(ok, "{err}");
    let good = SWEEP.replace("OUT", "out");
    for (what, text, needle) in [
        ("an unknown key", good.replace("seeds = [0, 1]", "seeds = [0, 1]\nsed = 3"), "sed"),
        ("an unknown algorithm", good.replace("algo = \"flow-bc\"", "algo = \"flow-bcx\""), "flow-bcx"),
        (
            "an unknown dataset",
            good.replace("\"d.safetensors\"", "\"hopper-3x1/expert\""),
            "hopper-3x1/expert",
        ),
        ("an unknown override key", good.replace("lr = 1e30", "learning_rate = 1e30"), "learning_rate"),
        ("an empty seed list", good.replace("seeds = [0, 1]", "seeds = []"), "seeds"),
        (
            "a phases key the budget sets",
            online(&good, "batch_size = 4"),
            "budget.online.phases.batch_size is set by [budget]",
        ),
        ("an unknown phases key", online(&good, "lockstp = true"), "lockstp"),
        (
            "final evaluations of graph cells",
            online(&good, "lockstep = true") + "\n[report]\nfinal_episodes = 3\n",
            "report.final_episodes: offline-to-online cells",
        ),
        (
            "normalized scores of a dataset without reference returns",
            good.replace("[report]", "[report]\nnormalize = true"),
            "report.normalize: dataset \"d.safetensors\" has no reference returns",
        ),
        (
            "a paper figure of a dataset the sweep does not have",
            format!(
                "{good}\n[report.paper]\nsource = \"x\"\nscores = {{ \"e.safetensors\" = {{ bc = [1.0, 0.1] }} }}\n"
            ),
            "report.paper.scores.\"e.safetensors\": not one of the sweep's datasets",
        ),
        (
            "a paper figure of a column the sweep does not have",
            format!(
                "{good}\n[report.paper]\nsource = \"x\"\nscores = {{ \"d.safetensors\" = {{ omar = [1.0, 0.1] }} }}\n"
            ),
            "report.paper.scores.\"d.safetensors\".omar: not one of the sweep's columns",
        ),
    ] {
        std::fs::write(dir.path().join("bad.toml"), text).unwrap();
        let (ok, _, err) = macflow(&["sweep", "bad.toml"], dir.path());
        assert!(!ok, "{what}: accepted");
        assert!(err.contains("bad.toml") && err.contains(needle), "{what}: {err}");
        assert!(!dir.path().join("out").exists(), "{what}: wrote out/");
    }
    // A second sweep into a folder a running one holds would train its cells twice.
    let held = macflow::fsutil::lock_dir(&dir.path().join("out"), "test").unwrap();
    std::fs::write(dir.path().join("good.toml"), &good).unwrap();
    let (ok, _, err) = macflow(&["sweep", "good.toml"], dir.path());
    assert!(!ok && err.contains("out is in use by another macflow process"), "{err}");
    assert!(!dir.path().join("out/sweep.json").exists(), "no cell or grid written");
    drop(held);
    let (ok, _, err) = macflow(&["sweep", "report", "nowhere"], dir.path());
    assert!(!ok && err.contains("no sweep.json"), "{err}");
}

/// Every sweep file in configs/sweeps/ parses (no unknown key at any level), and an
/// offline-to-online one's `[budget.online]` phases make a valid graph `[phases]` table.
#[test]
fn every_shipped_sweep_file_parses() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/sweeps");
    let mut checked = 0;
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let path = e.path();
        let text = std::fs::read_to_string(&path).unwrap();
        let file: macflow::sweep::SweepFile =
            toml::from_str(&text).unwrap_or_else(|err| panic!("{}: {err}", path.display()));
        if let Some(online) = &file.budget.online {
            let mut phases = online.phases.clone();
            phases.insert("offline_steps".into(), (file.budget.steps as i64).into());
            phases.insert("online_steps".into(), (online.steps as i64).into());
            let parsed: Result<macflow::runtime::graph::Phases, _> = toml::Value::Table(phases).try_into();
            parsed.unwrap_or_else(|err| panic!("{}: budget.online.phases: {err}", path.display()));
        }
        // What Grid::load checks of `[report.paper]`, which needs no dataset file.
        file.check_paper(&path.display().to_string()).unwrap_or_else(|err| panic!("{err}"));
        checked += 1;
    }
    assert!(checked >= 5, "{checked} sweep files in {}", dir.display());
}

/// A sweep of one column, `algo`, over `d.safetensors` at a tiny budget, writing to `out`.
fn one_column_sweep(out: &str, algo: &str) -> String {
    format!(
        "out = \"{out}\"\nseeds = [0, 1]\ndatasets = [\"d.safetensors\"]\n\n[budget]\nsteps = 40\neval_every = 20\n\
         eval_episodes = 1\nbatch_size = 8\nhidden = [16, 16]\nlog_every = 10\n\n[[algos]]\nalgo = \"{algo}\"\n"
    )
}

#[test]
fn sweeps_over_the_same_data_and_budget_report_as_one_table() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) =
        macflow(&["collect", "--env", "hopper-3x1", "--episodes", "2", "--out", "d.safetensors"], dir.path());
    assert!(ok, "{err}");
    for (file, out, algo) in [("a.toml", "a", "bc"), ("b.toml", "b", "flow-bc")] {
        std::fs::write(dir.path().join(file), one_column_sweep(out, algo)).unwrap();
        let (ok, _, err) = macflow(&["sweep", file], dir.path());
        assert!(ok, "{file}: {err}");
    }
    let a_md = read(&dir.path().join("a/results.md"));
    let (ok, out, err) = macflow(&["sweep", "report", "a", "--with", "b", "--to", "merged"], dir.path());
    assert!(ok, "{err}");
    assert_eq!(read(&dir.path().join("a/results.md")), a_md, "a sweep's own report is left as it was");
    let (a, b) = (results(&dir.path().join("a/results.json")), results(&dir.path().join("b/results.json")));
    let m = results(&dir.path().join("merged/results.json"));
    assert_eq!(m["algos"], serde_json::json!(["bc", "flow-bc"]));
    assert_eq!(m["entries"][0], a["entries"][0]);
    assert_eq!(m["entries"][1], b["entries"][0]);
    assert_eq!(m["cells_done"], 4);
    let seconds = a["cell_seconds"].as_f64().unwrap() + b["cell_seconds"].as_f64().unwrap();
    assert!((m["cell_seconds"].as_f64().unwrap() - seconds).abs() < 1e-9, "{m}");
    assert_eq!(m["sweeps"][1]["out"], "b");
    assert_eq!(m["sweeps"][1]["columns"], serde_json::json!(["flow-bc"]));
    // The row holds each column's figure as its own sweep reports it, ranked together.
    let figure = |r: &serde_json::Value| {
        let e = &r["entries"][0];
        format!("{:.1} ± {:.1}", e["mean"].as_f64().unwrap(), e["two_std"].as_f64().unwrap())
    };
    let row = out.lines().find(|l| l.starts_with("| d.safetensors |")).unwrap_or_else(|| panic!("{out}"));
    assert!(row.contains(&figure(&a)) && row.contains(&figure(&b)) && row.contains("**"), "{row}");
    assert!(
        out.contains("Merged from 2 sweeps over the same data, seeds and budget: `a` (columns bc;"),
        "{out}"
    );
    assert!(
        dir.path().join("merged/curves-d.png").is_file() && dir.path().join("merged/results.csv").is_file()
    );

    // Folders that do not make one table: each refused by name, before anything is written.
    let grid = results(&dir.path().join("b/sweep.json"));
    let variant = |name: &str, edit: &dyn Fn(&mut serde_json::Value)| {
        let mut g = grid.clone();
        edit(&mut g);
        std::fs::create_dir_all(dir.path().join(name)).unwrap();
        std::fs::write(dir.path().join(name).join("sweep.json"), g.to_string()).unwrap();
    };
    variant("longer", &|g| g["budget"]["steps"] = 80.into());
    variant("remade", &|g| g["datasets"][0]["data_sha256"] = "0".repeat(64).into());
    variant("seeds", &|g| g["seeds"] = serde_json::json!([0, 1, 2]));
    for (args, needle) in [
        (
            vec!["b", "--with", "a", "--with", "a", "--to", "x"],
            "a: column bc is also one of the columns before it",
        ),
        (vec!["a", "--with", "longer", "--to", "x"], "longer: its [budget] is Budget { steps: 80"),
        (vec!["a", "--with", "remade", "--to", "x"], "remade: its d.safetensors data sha256 is 0000"),
        (
            vec!["a", "--with", "seeds", "--to", "x"],
            "seeds: its seeds is [0, 1, 2], a's is [0, 1]: they are not one table",
        ),
        (vec!["a", "--with", "b", "--to", "b"], "--to b: that is the sweep folder b"),
        (vec!["a", "--with", "b"], "--with needs --to"),
        (vec!["a", "--with", "nowhere", "--to", "x"], "nowhere is not a sweep (no sweep.json)"),
    ] {
        let (ok, _, err) = macflow(&[&["sweep", "report"][..], &args].concat(), dir.path());
        assert!(!ok && err.contains(needle), "{args:?}: {err}");
        assert!(!dir.path().join("x").exists(), "{args:?}: wrote x/");
    }
}
