//! The runtime through real processes and real shared memory, at small size: a full
//! offline-to-online run, kill -9 of an actor and of the learner (counting transitions
//! end to end), Ctrl-C, two concurrent graphs, stale resources of a crashed run, config
//! errors; and the actor's in-place policy equal to the algorithm's own `act`.
mod common;
use common::pids;
use macflow::algo::{self, deploy::AgentPolicy};
use macflow::data::Dataset;
use macflow::env::{Action, EnvOptions, RandomPolicy, make_env};
use macflow::nn::DeviceKind;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The multi-process tests run one at a time: each launches eight processes on a
/// 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn dataset(dir: &Path) -> PathBuf {
    let path = dir.join("hc.safetensors");
    let mut env = make_env("halfcheetah-6x1", &EnvOptions::default()).unwrap();
    let ds = macflow::data::collect::collect(env.as_mut(), &mut RandomPolicy, 2, 0, 1, |_, _| {}).unwrap();
    ds.save(&path).unwrap();
    path
}

/// A tiny graph in `dir`, writing runs under `dir/runs`.
fn graph(dir: &Path, name: &str, online_steps: usize, extra: &str) -> PathBuf {
    let ds = dataset(dir);
    let text = format!(
        r#"name = "{name}"
env = "halfcheetah-6x1"
algo = "macflow"
seed = 3
out = "{out}"
[algo_config]
hidden = [32, 32]
flow_steps = 2
[dataset]
path = "{ds}"
[phases]
offline_steps = 20
online_steps = {online_steps}
batch_size = 16
publish_every = 25
eval_episodes = 1
checkpoint_every = 50
{extra}
"#,
        out = dir.join("runs").display(),
        ds = ds.display()
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn launch(graph: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["run", "--quiet"])
        .arg(graph)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn finish(child: Child) -> String {
    let out = child.wait_with_output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "macflow run failed:\n{text}");
    text
}

fn run_dir(dir: &Path) -> PathBuf {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        if let Ok(mut e) = std::fs::read_dir(dir.join("runs"))
            && let Some(Ok(d)) = e.next()
        {
            return d.path();
        }
        assert!(Instant::now() < deadline, "no run directory appeared");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Waits (generously: this is not a timing assertion) until the learner is online.
fn wait_online(run: &Path) {
    let deadline = Instant::now() + Duration::from_secs(300);
    let online = || {
        let state = std::fs::read_to_string(run.join("learner_state.json")).ok();
        state
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            .is_some_and(|v| !v["eval_before"].is_null())
    };
    while !online() {
        assert!(Instant::now() < deadline, "the learner never went online");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(300));
}

fn kill9(pid: i32) {
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
}

/// Transitions counted end to end: the env published exactly `online_steps`, the learner
/// received each once, the rollouts file holds them all.
fn assert_transitions(run: &Path, online_steps: u64) -> (Value, Value) {
    let env = json(&run.join("env_report.json"));
    let learner = json(&run.join("learner_report.json"));
    assert_eq!(env["transitions_published"], online_steps, "{env}");
    assert_eq!(learner["transitions_received"], online_steps, "{learner}");
    assert_eq!(learner["duplicate_transitions"], 0, "{learner}");
    let rollouts = Dataset::load(&run.join("rollouts.safetensors")).unwrap();
    assert_eq!(rollouts.meta.transitions as u64, online_steps);
    (env, learner)
}

#[test]
fn offline_then_online_through_real_processes() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // A deadline no loaded machine misses: "every actor answered" must not depend on load.
    let g = graph(dir.path(), "full", 150, "[runtime]\naction_deadline_ms = 60000");
    let text = finish(launch(&g));
    let run = run_dir(dir.path());
    let report = json(&run.join("report.json"));
    let (env, learner) = assert_transitions(&run, 150);
    assert_eq!(learner["offline_updates"], 20);
    assert_eq!(learner["online_updates"], 150, "one update per env step");
    assert!(learner["weights_version"].as_u64().unwrap() >= 150 / 25);
    assert_eq!(env["fallback_actions"], serde_json::json!([0, 0, 0, 0, 0, 0]), "every actor answered");
    for i in 0..6 {
        let a = &report["latency"][format!("agent_{i}")];
        assert_eq!(a["decisions"], 150, "{a}");
        assert!(
            a["p50_us"].as_f64().unwrap() > 0.0
                && a["p99_us"].as_f64().unwrap() >= a["p50_us"].as_f64().unwrap()
        );
        assert!(a["parts"]["inference"]["count"].as_u64().unwrap() >= 150);
        let actor = json(&run.join(format!("actor_{i}_report.json")));
        assert_eq!(actor["decisions"], 150);
        assert!(actor["last_weights_version"].as_u64().unwrap() >= 2, "actors took newer weights");
    }
    assert!(report["eval_return_before"].is_f64() && report["eval_return_after"].is_f64());
    assert!(run.join("profile.json").exists() && run.join("latency.png").exists());
    // The timeline holds every round trip, each publish, update and online checkpoint.
    let timeline = &json(&run.join("profile.json"))["timeline"];
    let sum = |key: &str, field: &str| -> u64 {
        timeline[key].as_array().unwrap().iter().map(|x| x[field].as_u64().unwrap()).sum()
    };
    assert_eq!(sum("round_trip", "count"), 6 * 150, "{timeline}");
    assert_eq!(sum("updates_per_second", "updates"), 150, "{timeline}");
    assert_eq!(timeline["weights_publishes_s"].as_array().unwrap().len(), 1 + 150 / 25, "{timeline}");
    // Online checkpoints at 50 and 100 updates, at 150 unless the run ended first, and the last.
    let checkpoints = timeline["checkpoints_s"].as_array().unwrap().len();
    assert!((3..=4).contains(&checkpoints), "{timeline}");
    assert!(report["latency"]["agent_0"]["breakdown"]["round_trip_us"].as_f64().unwrap() > 0.0);
    assert!(text.contains("agent_5") && text.contains("eval return at the end of offline"));
    // `macflow profile` rebuilds the same table from the histograms.
    let out = Command::new(env!("CARGO_BIN_EXE_macflow")).arg("profile").arg(&run).output().unwrap();
    assert!(out.status.success() && String::from_utf8_lossy(&out.stdout).contains("agent_0"));
    assert!(pids(&[&run.display().to_string()]).is_empty(), "no process outlives the run");
}

/// The offline MARL baselines run the same offline-to-online graph: their deployed actors
/// act for every agent from shared memory and the learner fine-tunes them on the rollouts.
#[test]
fn baselines_fine_tune_through_real_processes() {
    let _g = serial();
    for algo in ["macql", "omar", "omiga", "icq"] {
        let dir = tempfile::tempdir().unwrap();
        // A deadline no loaded machine misses: the test is about what the actors run.
        let g = graph(dir.path(), algo, 60, "[runtime]\naction_deadline_ms = 60000");
        let settings =
            if matches!(algo, "omiga" | "icq") { "mixer_hidden = [8]\n" } else { "cql_samples = 2\n" };
        let text = std::fs::read_to_string(&g)
            .unwrap()
            .replace("algo = \"macflow\"", &format!("algo = \"{algo}\""))
            .replace("flow_steps = 2\n", settings);
        std::fs::write(&g, text).unwrap();
        finish(launch(&g));
        let run = run_dir(dir.path());
        let (env, learner) = assert_transitions(&run, 60);
        assert_eq!(
            (learner["offline_updates"].clone(), learner["online_updates"].clone()),
            (20.into(), 60.into())
        );
        assert_eq!(
            env["fallback_actions"],
            serde_json::json!([0, 0, 0, 0, 0, 0]),
            "{algo}: every actor answered"
        );
        let report = json(&run.join("report.json"));
        assert!(report["eval_return_before"].is_f64() && report["eval_return_after"].is_f64(), "{algo}");
        let header = macflow::algo::checkpoint::read_header(
            &std::fs::read(run.join("checkpoint.safetensors")).unwrap(),
        )
        .unwrap();
        assert_eq!(header.algo, algo);
    }
}

/// What a lockstep run computed: its online rollouts, the learner's final parameters and
/// report, and the weights version each actor ended with.
fn lockstep_run() -> (Dataset, Vec<u8>, Value, Vec<Value>) {
    let dir = tempfile::tempdir().unwrap();
    let g = graph(dir.path(), "lockstep", 150, "lockstep = true\n[runtime]\naction_deadline_ms = 60000");
    finish(launch(&g));
    let run = run_dir(dir.path());
    let (env, learner) = assert_transitions(&run, 150);
    assert_eq!(env["fallback_actions"], serde_json::json!([0, 0, 0, 0, 0, 0]), "{env}");
    let rollouts = Dataset::load(&run.join("rollouts.safetensors")).unwrap();
    // The tensors' bytes, after the safetensors header (whose metadata holds burn's
    // parameter ids, new in every process).
    let file = std::fs::read(run.join("checkpoint.safetensors")).unwrap();
    let header = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    let weights = file[8 + header..].to_vec();
    let actors =
        (0..6).map(|i| json(&run.join(format!("actor_{i}_report.json")))["last_weights_version"].clone());
    (rollouts, weights, learner, actors.collect())
}

#[test]
fn lockstep_runs_of_one_seed_repeat_exactly() {
    let _g = serial();
    let (a, b) = (lockstep_run(), lockstep_run());
    // Six weights versions act during the 150 steps (those of updates 0, 25, ..., 125;
    // step 149 acts with version 6), so the actions depend on the updates.
    assert_eq!(a.3, vec![serde_json::json!(6); 6]);
    assert!(a.0.actions == b.0.actions, "the actors took the same actions");
    assert!(a.0.observations == b.0.observations && a.0.rewards == b.0.rewards);
    assert!(a.1 == b.1, "the learner ended with the same weights");
    for key in ["online_updates", "weights_version", "eval_before", "eval_after"] {
        assert_eq!(a.2[key], b.2[key], "{key}");
    }
    assert_eq!(a.3, b.3);
}

/// [`graph`] on Hopper, whose early episodes end within tens of steps (so that episodes
/// finish, and lockstep checkpoints happen, within a short online phase).
fn hopper_graph(dir: &Path, name: &str, online_steps: usize, extra: &str) -> PathBuf {
    let ds = dir.join("hopper.safetensors");
    let mut env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    macflow::data::collect::collect(env.as_mut(), &mut RandomPolicy, 5, 0, 1, |_, _| {})
        .unwrap()
        .save(&ds)
        .unwrap();
    let text = std::fs::read_to_string(graph(dir, name, online_steps, extra))
        .unwrap()
        .replace("halfcheetah-6x1", "hopper-3x1")
        .replace(&dir.join("hc.safetensors").display().to_string(), &ds.display().to_string());
    let g = dir.join(format!("{name}-hopper.toml"));
    std::fs::write(&g, text).unwrap();
    g
}

/// A safetensors file's tensors by name, without its header (burn's parameter ids are new
/// in every process).
fn tensors(path: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors().into_iter().map(|(k, v)| (k, v.data().to_vec())).collect()
}

#[test]
fn a_run_whose_processes_were_all_killed_resumes_to_the_uninterrupted_result() {
    use std::os::unix::process::CommandExt;
    let _g = serial();
    let extra = "lockstep = true\neval_every = 50";
    // The uninterrupted run.
    let a = tempfile::tempdir().unwrap();
    finish(launch(&hopper_graph(a.path(), "whole", 400, extra)));
    let run_a = run_dir(a.path());
    // The same graph, its whole process group killed with SIGKILL once the learner has an
    // online checkpoint (waiting is not a timing assertion), then resumed.
    let b = tempfile::tempdir().unwrap();
    let g = hopper_graph(b.path(), "whole", 400, extra);
    let child = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["run", "--quiet"])
        .arg(&g)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    let run_b = run_dir(b.path());
    let deadline = Instant::now() + Duration::from_secs(300);
    let online_checkpoint = || {
        std::fs::read_to_string(run_b.join("learner_state.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            .is_some_and(|v| v["transitions"].as_u64().unwrap_or(0) > 0)
    };
    while !online_checkpoint() {
        assert!(Instant::now() < deadline, "no online checkpoint");
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) }, 0);
    let _ = child.wait_with_output();
    let deadline = Instant::now() + Duration::from_secs(60);
    while !pids(&[&run_b.display().to_string()]).is_empty() {
        assert!(Instant::now() < deadline, "processes outlived SIGKILL");
        std::thread::sleep(Duration::from_millis(10));
    }
    let state = json(&run_b.join("learner_state.json"));
    let out = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["run", "--quiet", "--resume"])
        .arg(&run_b)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // It completed; every env step is in the rollouts once; the learner went on from its
    // checkpoint; no evaluation is logged twice.
    let report = json(&run_b.join("report.json"));
    assert_eq!(report["resumed"], true);
    let (_, learner) = assert_transitions(&run_b, 400);
    assert_eq!(learner["resumed"], true);
    assert_eq!(learner["transitions_refilled"], state["transitions"], "{learner}");
    assert_eq!(learner["online_updates"], json(&run_a.join("learner_report.json"))["online_updates"]);
    let evals = |run: &Path| std::fs::read_to_string(macflow::eval::EvalLog::path(run)).unwrap();
    let rows: Vec<String> = evals(&run_b).lines().map(String::from).collect();
    let mut unique = rows.clone();
    unique.dedup();
    assert_eq!(rows, unique, "no evaluation twice");
    // In lockstep, the very result of the uninterrupted run.
    assert_eq!(evals(&run_a), evals(&run_b));
    let ra = Dataset::load(&run_a.join("rollouts.safetensors")).unwrap();
    let rb = Dataset::load(&run_b.join("rollouts.safetensors")).unwrap();
    assert!(ra.actions == rb.actions && ra.observations == rb.observations && ra.rewards == rb.rewards);
    assert!(ra.terminals == rb.terminals && ra.truncations == rb.truncations);
    assert_eq!(
        tensors(&run_a.join("checkpoint.safetensors")),
        tensors(&run_b.join("checkpoint.safetensors"))
    );
    assert!(!run_b.join(macflow::runtime::env_node::JOURNAL).exists(), "a complete run drops its journal");
}

#[test]
fn evaluations_in_both_phases_and_online_episodes_are_logged() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let g = hopper_graph(dir.path(), "evals", 300, "lockstep = true\neval_every = 100");
    finish(launch(&g));
    let run = run_dir(dir.path());
    let rows = macflow::eval::EvalLog::read(&macflow::eval::EvalLog::path(&run)).unwrap();
    let at: Vec<(String, u64, u64)> = rows
        .iter()
        .map(|r| {
            (serde_json::to_value(r.phase).unwrap().as_str().unwrap().to_string(), r.updates, r.env_steps)
        })
        .collect();
    // The initial policy, the end of the 20 offline updates, every 100 updates over both
    // phases, and the end; in lockstep with one update per step, update u online has seen
    // u − 20 env steps.
    let want: Vec<(String, u64, u64)> = [
        ("offline", 0, 0),
        ("offline", 20, 0),
        ("online", 100, 80),
        ("online", 200, 180),
        ("online", 300, 280),
        ("online", 320, 300),
    ]
    .iter()
    .map(|&(p, u, s)| (p.to_string(), u, s))
    .collect();
    assert_eq!(at, want);
    for r in &rows {
        let pool = macflow::runtime::learner_node::pool_checkpoint(&run, r.updates);
        assert!(pool.exists(), "{}", pool.display());
    }
    let learner = json(&run.join("learner_report.json"));
    assert_eq!(learner["eval_after"]["mean_return"].as_f64().unwrap(), rows[5].mean_return);
    assert!(run.join("learning_curve.png").exists());

    // One row per finished online episode, with the returns the rollouts hold.
    let rollouts = Dataset::load(&run.join("rollouts.safetensors")).unwrap();
    let mut reader = csv::Reader::from_path(run.join("online_episodes.csv")).unwrap();
    let logged: Vec<macflow::runtime::env_node::OnlineEpisode> =
        reader.deserialize().map(|r| r.unwrap()).collect();
    let finished: Vec<usize> = (0..rollouts.meta.transitions)
        .filter(|&t| rollouts.terminals[t] == 1 || rollouts.truncations[t] == 1)
        .collect();
    let returns = rollouts.episode_returns();
    // The rollouts end with the episode the end of the online phase cut off, which did not finish.
    assert!(logged.len() >= 3, "{logged:?}");
    assert!(logged.len() + 1 == finished.len() || logged.len() == finished.len(), "{logged:?}");
    for (i, row) in logged.iter().enumerate() {
        assert_eq!(row.end_step as usize, finished[i] + 1);
        assert!(
            (row.return_ - returns[i]).abs() <= 1e-3 * returns[i].abs().max(1.0),
            "{row:?} vs {}",
            returns[i]
        );
    }
}

/// An `online_steps = 600` graph named `name`, launched and in its online phase: the
/// supervisor and the run directory.
fn launch_online(dir: &Path, name: &str) -> (Child, PathBuf) {
    let child = launch(&graph(dir, name, 600, ""));
    let run = run_dir(dir);
    wait_online(&run);
    (child, run)
}

/// kill -9 of the one process whose command line holds every piece of `pattern`.
fn kill_the_one(pattern: &[&str]) {
    let victims = pids(pattern);
    assert_eq!(victims.len(), 1, "{pattern:?}: {victims:?}");
    kill9(victims[0]);
}

#[test]
fn a_killed_actor_is_restarted_and_no_transition_is_lost_or_duplicated() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (child, run) = launch_online(dir.path(), "kill-actor");
    kill_the_one(&["macflow-actor", &run.display().to_string(), "--agent 2"]);
    finish(child);
    let report = json(&run.join("report.json"));
    let restarts = report["restarts"].as_array().unwrap();
    assert_eq!(restarts.len(), 1, "{report}");
    assert_eq!(restarts[0]["process"], "actor_2");
    let (env, _) = assert_transitions(&run, 600);
    // The restarted actor answers the round in flight from the observation topic's
    // history; at most that one round can have fallen back.
    let fallbacks: u64 =
        env["fallback_actions"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).sum();
    assert!(fallbacks <= 1, "{env}");
    assert!(pids(&[&run.display().to_string()]).is_empty());
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (child, run) = launch_online(dir.path(), "kill-learner");
    kill_the_one(&["macflow-learner", &run.display().to_string()]);
    finish(child);
    let report = json(&run.join("report.json"));
    assert_eq!(report["restarts"][0]["process"], "learner", "{report}");
    let (_, learner) = assert_transitions(&run, 600);
    assert_eq!(learner["resumed"], true);
    assert_eq!(learner["optimizer_state_restored"], true, "Adam moments survive the restart");
    assert_eq!(learner["offline_updates"], 20, "the offline phase is not repeated");
    assert!(learner["eval_before"].is_object(), "the pre-fine-tuning evaluation survives the restart");
}

#[test]
fn a_killed_env_resumes_from_its_journal_and_loses_no_rollout() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (child, run) = launch_online(dir.path(), "kill-env");
    // Kill it once it has journaled some steps (not a timing assertion: it just waits).
    let journal = run.join(macflow::runtime::env_node::JOURNAL);
    let deadline = Instant::now() + Duration::from_secs(300);
    while std::fs::metadata(&journal).map_or(0, |m| m.len()) == 0 {
        assert!(Instant::now() < deadline, "the env never journaled a step");
        std::thread::sleep(Duration::from_millis(5));
    }
    kill_the_one(&["macflow-env", &run.display().to_string()]);
    finish(child);
    let report = json(&run.join("report.json"));
    assert_eq!(report["restarts"][0]["process"], "env", "{report}");
    let env = json(&run.join("env_report.json"));
    let learner = json(&run.join("learner_report.json"));
    // Every step number reached the learner once; the step in flight at the kill may have
    // been sent twice (the repeat is dropped and counted).
    assert_eq!(env["transitions_published"], 600, "{env}");
    assert_eq!(learner["transitions_received"], 600, "{learner}");
    assert!(learner["duplicate_transitions"].as_u64().unwrap() <= 1, "{learner}");
    // The rollouts hold every step, the episode the kill cut off marked truncated.
    let rollouts = Dataset::load(&run.join("rollouts.safetensors")).unwrap();
    assert_eq!(rollouts.meta.transitions, 600);
    let cut_rows = rollouts.truncations.iter().filter(|&&t| t == 1).count();
    assert!(cut_rows >= 2, "the kill's cut and the end's: {cut_rows}");
    assert!(!journal.exists(), "the journal goes once the rollouts file is written");
    assert!(pids(&[&run.display().to_string()]).is_empty());
}

/// A graph of MAC-Flow online from scratch on MPE Spread with `instances` env instances.
fn instances_graph(dir: &Path, instances: usize, online_steps: usize, extra: &str) -> PathBuf {
    let text = format!(
        r#"name = "instances"
env = "mpe-spread"
env_instances = {instances}
algo = "macflow"
seed = 3
out = "{out}"
[algo_config]
hidden = [32, 32]
flow_steps = 2
[phases]
offline_steps = 0
online_steps = {online_steps}
batch_size = 16
learning_starts = 16
publish_every = 25
eval_episodes = 1
checkpoint_every = 50
[runtime]
action_deadline_ms = 60000
{extra}
"#,
        out = dir.join("runs").display()
    );
    let g = dir.join("instances.toml");
    std::fs::write(&g, text).unwrap();
    g
}

/// A killed env instance restarts from its own journal; the others go on, and every step
/// number of every instance reaches the learner.
#[test]
fn a_killed_env_instance_resumes_from_its_own_journal() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let child = launch(&instances_graph(dir.path(), 2, 1200, ""));
    let run = run_dir(dir.path());
    let second = macflow::runtime::env_node::EnvFiles::of(&run, 1);
    let deadline = Instant::now() + Duration::from_secs(300);
    while std::fs::metadata(&second.journal).map_or(0, |m| m.len()) == 0 {
        assert!(Instant::now() < deadline, "instance 1 never journaled a step");
        std::thread::sleep(Duration::from_millis(5));
    }
    kill_the_one(&["macflow-env", "--instance 1", &run.display().to_string()]);
    finish(child);
    let report = json(&run.join("report.json"));
    assert_eq!(report["restarts"][0]["process"], "env_1", "{report}");
    let learner = json(&run.join("learner_report.json"));
    assert_eq!(learner["transitions_received"], 1200, "{learner}");
    assert!(learner["duplicate_transitions"].as_u64().unwrap() <= 1, "{learner}");
    for j in 0..2 {
        let f = macflow::runtime::env_node::EnvFiles::of(&run, j);
        let env = json(&f.report);
        assert_eq!(env["transitions_published"], 600, "instance {j}");
        // A step the restarted env sends again is answered anew (not taken for a repeat
        // of the one answered before the kill), so no round waits for the deadline.
        assert_eq!(env["fallback_actions"], serde_json::json!([0, 0, 0]), "instance {j}: {env}");
        assert_eq!(Dataset::load(&f.rollouts).unwrap().meta.transitions, 600, "instance {j}");
    }
    assert!(pids(&[&run.display().to_string()]).is_empty());
}

/// `env_instances = 3`: three env processes share the online steps (each its own
/// episodes, seeds, journal and rollouts), the six actors serve all three, and every
/// transition reaches the learner once.
#[test]
fn three_env_instances_share_the_online_steps_and_each_actor_serves_them_all() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // MPE Spread: 25-step episodes, so each instance ends two of its own in 50 steps.
    let g = instances_graph(dir.path(), 3, 150, "");
    let out = finish(launch(&g));
    let run = run_dir(dir.path());
    let learner = json(&run.join("learner_report.json"));
    assert_eq!(learner["transitions_received"], 150, "{learner}");
    assert_eq!(learner["duplicate_transitions"], 0, "{learner}");
    assert_eq!(learner["online_updates"], 150 - 16, "the ratio holds over all instances");
    let mut first_returns = Vec::new();
    for j in 0..3 {
        let f = macflow::runtime::env_node::EnvFiles::of(&run, j);
        let env = json(&f.report);
        assert_eq!(env["instance"], j, "{env}");
        assert_eq!(env["transitions_published"], 50, "{env}");
        assert_eq!(
            env["fallback_actions"],
            serde_json::json!([0, 0, 0]),
            "every actor answered instance {j}"
        );
        let rollouts = Dataset::load(&f.rollouts).unwrap();
        assert_eq!(rollouts.meta.transitions, 50);
        assert!(
            rollouts.meta.behaviour_policy.contains(&format!("env instance {j} of 3")),
            "{}",
            rollouts.meta.behaviour_policy
        );
        let episodes = std::fs::read_to_string(&f.online_episodes).unwrap();
        let rows: Vec<&str> = episodes.lines().skip(1).collect();
        assert_eq!(rows.len(), 2, "instance {j}'s own two episodes:\n{episodes}");
        first_returns.push(rows[0].split(',').nth(3).unwrap().to_string());
        assert!(!f.journal.exists(), "the journals go once the rollouts are written");
    }
    first_returns.dedup();
    assert_eq!(first_returns.len(), 3, "the instances are seeded apart: {first_returns:?}");
    for i in 0..3 {
        let actor = json(&run.join(format!("actor_{i}_report.json")));
        assert_eq!(actor["decisions"], 150, "agent {i} answered every instance's rounds: {actor}");
        let passes = actor["passes"].as_u64().unwrap();
        assert!((50..=150).contains(&passes), "one pass answers one to three instances: {actor}");
    }
    let report = json(&run.join("report.json"));
    assert_eq!(report["env_reports"].as_array().unwrap().len(), 3, "{report}");
    assert_eq!(report["latency"]["agent_0"]["decisions"], 150, "round trips of all instances");
    let profile = json(&run.join("profile.json"));
    let throughput = profile["env_throughput"].as_array().unwrap();
    assert_eq!(throughput.len(), 3, "{profile}");
    assert!(throughput.iter().all(|t| t["steps_per_second"].as_f64().unwrap() > 0.0));
    assert!(out.contains("env instance 2: 50 steps"), "{out}");
    assert!(pids(&[&run.display().to_string()]).is_empty(), "no process outlives the run");
}

#[test]
fn ctrl_c_stops_the_graph_cleanly() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let g = graph(dir.path(), "ctrl-c", 100_000, "");
    let child = launch(&g);
    let run = run_dir(dir.path());
    wait_online(&run);
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report = json(&run.join("report.json"));
    assert_eq!(report["interrupted"], true);
    assert_eq!(json(&run.join("learner_report.json"))["interrupted"], true);
    assert!(run.join("checkpoint.safetensors").exists());
    let env = json(&run.join("env_report.json"));
    let published = env["transitions_published"].as_u64().unwrap();
    assert!(published > 0 && published < 100_000);
    assert!(pids(&[&run.display().to_string()]).is_empty(), "no orphan processes");
    let run_id = json(&run.join("run.json"))["run_id"].as_u64().unwrap();
    let ours = format!("macflow-wake.macflow.{run_id:016x}.");
    let left: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&ours))
        .collect();
    assert!(left.is_empty(), "the run's wake-up words were left behind: {left:?}");
}

#[test]
fn ctrl_c_in_the_offline_phase_stops_the_graph_cleanly() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let g = graph(dir.path(), "ctrl-c-offline", 100, "");
    let text = std::fs::read_to_string(&g).unwrap().replace("offline_steps = 20", "offline_steps = 10000000");
    std::fs::write(&g, text).unwrap();
    let child = launch(&g);
    let run = run_dir(dir.path());
    // The supervisor's first status line: its processes are launched.
    let deadline = Instant::now() + Duration::from_secs(120);
    while std::fs::read_to_string(run.join("status.log")).map_or(true, |s| s.is_empty()) {
        assert!(Instant::now() < deadline, "no status line");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report = json(&run.join("report.json"));
    assert_eq!(report["interrupted"], true, "{report}");
    assert!(report["eval_return_after"].is_null(), "{report}");
    assert!(pids(&[&run.display().to_string()]).is_empty(), "no orphan processes");
}

/// SIGSTOP and SIGCONT (a paused job, `kill -STOP`), and SIGUSR1, interrupt every
/// process's sleep through iceoryx2's signal handlers; none of them is a stop request.
#[test]
fn a_run_paused_and_continued_goes_on_to_its_end() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // Five times the online steps of the kill tests: the signals must land before the end.
    let child = launch(&graph(dir.path(), "stop-cont", 3000, ""));
    let run = run_dir(dir.path());
    wait_online(&run);
    let mut graph = pids(&[&run.display().to_string()]);
    graph.push(child.id() as i32);
    // SIGUSR1 only where iceoryx2's handlers are surely installed (without them it
    // terminates): the supervisor and the learner, which is online.
    let learner = pids(&["macflow-learner", &run.display().to_string()]);
    let send = |signal: i32, pids: &[i32]| {
        for &pid in pids {
            assert_eq!(unsafe { libc::kill(pid, signal) }, 0, "signal {signal} to {pid}");
        }
    };
    send(libc::SIGSTOP, &graph);
    std::thread::sleep(Duration::from_millis(200)); // stopped: nothing advances meanwhile
    send(libc::SIGCONT, &graph);
    send(libc::SIGUSR1, &[&learner[..], &[child.id() as i32]].concat());
    finish(child);
    let report = json(&run.join("report.json"));
    assert_eq!(report["interrupted"], false, "{report}");
    assert!(report["restarts"].as_array().unwrap().is_empty(), "{report}");
    assert_transitions(&run, 3000);
}

#[test]
fn two_graphs_on_one_machine_never_cross() {
    let _g = serial();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    // The second graph's actors also evaluate int8 copies of the weights.
    let int8 = "[runtime]\nactor_precision = \"int8\"";
    let (ga, gb) = (graph(a.path(), "left", 120, ""), graph(b.path(), "right", 80, int8));
    let (ca, cb) = (launch(&ga), launch(&gb));
    finish(ca);
    finish(cb);
    let (ea, _) = assert_transitions(&run_dir(a.path()), 120);
    let (eb, _) = assert_transitions(&run_dir(b.path()), 80);
    assert_eq!(ea["stale_actions"], 0);
    assert_eq!(eb["stale_actions"], 0);
    for (dir, precision) in [(a.path(), "f32"), (b.path(), "int8")] {
        let actor = json(&run_dir(dir).join("actor_0_report.json"));
        assert_eq!(actor["precision"], precision);
        assert!(
            actor["decisions"].as_u64().unwrap() > 0 && actor["weights_versions_used"].as_u64().unwrap() > 0
        );
    }
}

#[test]
fn resources_of_a_crashed_run_are_cleaned_at_the_next_launch() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let g = graph(dir.path(), "crashed", 50, "");
    // A crashed run: an actor process holding iceoryx2 resources, killed by SIGKILL.
    let fake = dir.path().join("fake-run");
    std::fs::create_dir_all(&fake).unwrap();
    let graph = macflow::runtime::graph::Graph::load(&g).unwrap();
    let info = macflow::runtime::graph::RunInfo {
        run_id: 0xdead,
        graph_file: g.clone(),
        graph,
        dataset: None,
        host: None,
    };
    info.save(&fake).unwrap();
    let mut actor = Command::new(env!("CARGO_BIN_EXE_macflow-actor"))
        .arg("--run-dir")
        .arg(&fake)
        .args(["--agent", "0"])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    actor.kill().unwrap();
    actor.wait().unwrap();
    // The futex wait strategy's wake-up word, in /dev/shm, outlives the actor too.
    let words = || {
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with("macflow-wake.macflow.000000000000dead."))
            .count()
    };
    assert!(words() >= 1, "the crashed actor left no wake-up word to clean");
    finish(launch(&g));
    let report = json(&run_dir(dir.path()).join("report.json"));
    assert!(report["dead_nodes_cleaned"].as_u64().unwrap() >= 1, "{report}");
    assert_eq!(words(), 0, "the crashed run's wake-up words survived the next launch");
}

#[test]
fn every_shipped_graph_is_valid() {
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut checked = 0;
    for e in std::fs::read_dir(&configs).unwrap().flatten() {
        let path = e.path();
        if path.extension().is_some_and(|x| x == "toml") {
            let g = macflow::runtime::graph::Graph::load(&path).unwrap();
            match g.validate(&path) {
                Ok(_) => {}
                // A graded dataset `scripts/datasets` makes: the dataset check is the last
                // one, so everything else has been checked.
                Err(err)
                    if g.dataset
                        .as_ref()
                        .is_some_and(|d| d.path.starts_with("data/") && d.collect.is_none())
                        && format!("{err:#}").contains("does not exist and [dataset.collect] is absent") => {}
                Err(err) => panic!("{}: {err:#}", path.display()),
            }
            checked += 1;
        }
    }
    assert!(checked >= 7, "{checked} graphs in {}", configs.display());
}

#[test]
fn config_errors_name_the_file_and_field_before_any_process_starts() {
    let dir = tempfile::tempdir().unwrap();
    let g = graph(dir.path(), "bad", 10, "");
    let text = std::fs::read_to_string(&g).unwrap();
    let cases = [
        (text.replace("online_steps", "onlin_steps"), "onlin_steps"),
        (text.replace("algo = \"macflow\"", "algo = \"macflow-typo\""), "unknown algorithm"),
        (text.replace("hidden = [32, 32]", "hiden = [32, 32]"), "hiden"),
        (text.replace("hc.safetensors", "missing.safetensors"), "does not exist"),
        // A graded dataset of a shipped recipe that has not been made: say how to make it.
        (
            text.replace(
                &dataset(dir.path()).display().to_string(),
                "data/halfcheetah-6x1/never-made.safetensors",
            ),
            "make it with `scripts/datasets halfcheetah-6x1`",
        ),
        (text.replace("env = \"halfcheetah-6x1\"", "env = \"hopper-3x1\""), "dataset"),
        (text.replace("seed = 3", "seed = 3\nenv_instances = 0"), "env_instances must be 1 to"),
        (
            text.replace("seed = 3", "seed = 3\nenv_instances = 2")
                .replace("[phases]", "[phases]\nlockstep = true"),
            "lockstep orders one env's steps",
        ),
    ];
    for (i, (bad, expect)) in cases.iter().enumerate() {
        let path = dir.path().join(format!("bad{i}.toml"));
        std::fs::write(&path, bad).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_macflow")).arg("run").arg(&path).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success());
        assert!(err.contains(expect), "case {i}: expected '{expect}' in:\n{err}");
        assert!(err.contains(&format!("bad{i}.toml")), "case {i}: the file is named:\n{err}");
        assert!(!dir.path().join("runs").exists(), "case {i}: nothing was launched");
    }
}

/// The actor's policy (weights read in place from the flat buffer) acts exactly as the
/// algorithm's own `act` given the same noise.
#[test]
fn deployed_weights_act_as_the_algorithm_does() {
    let over = serde_json::json!({"hidden": [16, 16]});
    for (name, env_id) in [
        ("macflow", "halfcheetah-6x1"),
        ("matd3", "halfcheetah-6x1"),
        // Actions in [0, 1]: the tanh actor is mapped onto the box.
        ("matd3", "mpe-spread"),
        ("ma-fql", "hopper-3x1"),
        ("bc", "mpe-spread-discrete"),
        ("omiga", "mpe-spread"),
        ("omar", "hopper-3x1"),
    ] {
        let mut env = make_env(env_id, &EnvOptions::default()).unwrap();
        let spec = env.spec().clone();
        let algo = algo::make(name, &spec, DeviceKind::Flex, 7, Some(&over)).unwrap();
        let w = algo.deployed_weights().unwrap();
        let obs = env.reset(5);
        for (agent, obs_i) in obs.iter().enumerate() {
            let mut policy = AgentPolicy::new(&w.spec, &spec, agent).unwrap();
            let o: Vec<f32> = obs_i.iter().map(|&x| x as f32).collect();
            let legal = env.legal_actions(agent);
            let got = policy.act(&w.flat, &o, legal.as_deref(), &mut ChaCha8Rng::seed_from_u64(11)).unwrap();
            let noise =
                macflow::algo::nets::normal(&mut ChaCha8Rng::seed_from_u64(11), algo.noise_dim(agent));
            let want = algo.act(agent, &o, &noise, legal.as_deref()).unwrap();
            match (got, want) {
                (Action::Continuous(g), Action::Continuous(w)) => {
                    let macflow::env::ActionSpace::Continuous { low, high, .. } = spec.agents[agent].action
                    else {
                        unreachable!()
                    };
                    for (x, y) in g.iter().zip(&w) {
                        assert!((x - y).abs() < 1e-5, "{name} agent {agent}: {g:?} vs {w:?}");
                        assert!((low..=high).contains(x), "{name} on {env_id}: {x} outside [{low}, {high}]");
                    }
                }
                (g, w) => assert_eq!(g, w, "{name} agent {agent}"),
            }
        }
    }
}

/// An actor in f16 or int8 acts from its own reduced copy, made by `load_weights`, and
/// stays close to the f32 policy given the same noise.
#[test]
fn reduced_precision_actors_act_close_to_f32() {
    use macflow::nn::Precision;
    let over = serde_json::json!({"hidden": [64, 64, 64]});
    let mut env = make_env("halfcheetah-6x1", &EnvOptions::default()).unwrap();
    let spec = env.spec().clone();
    let algo = algo::make("macflow", &spec, DeviceKind::Flex, 7, Some(&over)).unwrap();
    let w = algo.deployed_weights().unwrap();
    let obs = env.reset(5);
    let o: Vec<f32> = obs[2].iter().map(|&x| x as f32).collect();
    let act =
        |p: &mut AgentPolicy| match p.act(&w.flat, &o, None, &mut ChaCha8Rng::seed_from_u64(11)).unwrap() {
            Action::Continuous(v) => v,
            a => panic!("{a:?}"),
        };
    let want = act(&mut AgentPolicy::new(&w.spec, &spec, 2).unwrap());
    for precision in [Precision::F16, Precision::Int8] {
        let mut policy = AgentPolicy::new(&w.spec, &spec, 2).unwrap().with_precision(precision);
        let err = policy.act(&w.flat, &o, None, &mut ChaCha8Rng::seed_from_u64(11)).unwrap_err();
        assert!(err.to_string().contains("load_weights"), "{err}");
        policy.load_weights(&w.flat).unwrap();
        let got = act(&mut policy);
        for (g, x) in got.iter().zip(&want) {
            assert!((g - x).abs() < 0.03, "{precision:?}: {got:?} vs {want:?}");
        }
        assert!(policy.load_weights(&w.flat[1..]).is_err(), "a wrong-sized version is refused");
    }
}
