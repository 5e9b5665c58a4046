//! A graph split across two hosts, both on this machine: `macflow host` for the learner's
//! host and for the env and actors' host, each in its own run directory and its own share
//! of the shared-memory service names, so the only way between them is the zenoh link
//! of their bridges (on loopback). Transitions are counted end to end; the bridges are
//! killed mid-run; a lockstep graph split across hosts repeats the one-machine run.
mod common;
use common::pids;
use macflow::runtime::env_node::EnvFiles;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A TCP port nothing listens on right now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The runtime test's tiny MAC-Flow graph, learner | env + actors; `extra` goes at the end
/// of `[phases]` (and may open `[runtime]`).
fn split_graph(dir: &Path, online_steps: usize, extra: &str) -> PathBuf {
    let ds = dir.join("hc.safetensors");
    let mut env = macflow::env::make_env("halfcheetah-6x1", &Default::default()).unwrap();
    let mut policy = macflow::env::RandomPolicy;
    macflow::data::collect::collect(env.as_mut(), &mut policy, 2, 0, 1, |_, _| {})
        .unwrap()
        .save(&ds)
        .unwrap();
    let port = free_port();
    let text = format!(
        r#"name = "split"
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

[[hosts]]
name = "learner"
processes = ["learner"]
listen = ["tcp/127.0.0.1:{port}"]

[[hosts]]
name = "sim"
processes = ["env", "actors"]
connect = ["tcp/127.0.0.1:{port}"]
"#,
        out = dir.join("runs").display(),
        ds = ds.display()
    );
    let path = dir.join("split.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn host(graph: &Path, name: &str, run_dir: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["host", "--quiet", "--name", name, "--run-dir"])
        .arg(run_dir)
        .arg(graph)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn finish(child: Child, what: &str) -> String {
    let out = child.wait_with_output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "macflow host {what} failed:\n{text}");
    text
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
        .unwrap()
}

/// Waits (generously: not a timing assertion) until the sim host's env has journaled
/// `rows` online steps.
fn wait_rows(sim: &Path, rows: u64) {
    let spec = macflow::env::make_env("halfcheetah-6x1", &Default::default()).unwrap().spec().clone();
    let deadline = Instant::now() + Duration::from_secs(300);
    let journal = sim.join(macflow::runtime::env_node::JOURNAL);
    while (macflow::data::collect::journal_rows(&spec, &journal).unwrap() as u64) < rows {
        assert!(Instant::now() < deadline, "the env never reached step {rows}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The TCP ports the one process whose command line holds every piece of `pattern`
/// listens on (its sockets' inodes matched against /proc/net/tcp{,6} in LISTEN state).
fn listening_ports(pattern: &[&str]) -> Vec<u16> {
    let victims = pids(pattern);
    assert_eq!(victims.len(), 1, "{pattern:?}: {victims:?}");
    let mut inodes = std::collections::BTreeSet::new();
    for fd in std::fs::read_dir(format!("/proc/{}/fd", victims[0])).unwrap().flatten() {
        if let Ok(link) = std::fs::read_link(fd.path())
            && let Some(inode) =
                link.to_string_lossy().strip_prefix("socket:[").and_then(|s| s.strip_suffix(']'))
        {
            inodes.insert(inode.to_string());
        }
    }
    let mut ports = vec![];
    for table in ["/proc/net/tcp", "/proc/net/tcp6"] {
        for line in std::fs::read_to_string(table).unwrap_or_default().lines().skip(1) {
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() > 9 && f[3] == "0A" && inodes.contains(f[9]) {
                let port = f[1].rsplit(':').next().unwrap();
                ports.push(u16::from_str_radix(port, 16).unwrap());
            }
        }
    }
    ports.sort();
    ports
}

/// Every transition crossed once, the actors acted with weights from the other host, and
/// both hosts' reports hold the cross-host round trip.
fn assert_split_run(learner: &Path, sim: &Path, online_steps: u64) -> (Value, Value) {
    let env = json(&sim.join("env_report.json"));
    let learned = json(&learner.join("learner_report.json"));
    assert_eq!(env["transitions_published"], online_steps, "{env}");
    assert_eq!(learned["transitions_received"], online_steps, "{learned}");
    assert_eq!(learned["interrupted"], false, "{learned}");
    let rollouts = macflow::data::Dataset::load(&sim.join("rollouts.safetensors")).unwrap();
    assert_eq!(rollouts.meta.transitions as u64, online_steps);
    let weights_version = learned["weights_version"].as_u64().unwrap();
    assert!(weights_version > 2, "{learned}");
    for i in 0..6 {
        let actor = json(&sim.join(format!("actor_{i}_report.json")));
        assert!(actor["weights_versions_used"].as_u64().unwrap() > 1, "{actor}");
        assert!(actor["last_weights_version"].as_u64().unwrap() > 1, "{actor}");
    }
    let (lr, sr) = (json(&learner.join("report.json")), json(&sim.join("report.json")));
    assert!(lr["bridge_latency"]["weights_round_trip"]["count"].as_u64().unwrap() > 0, "{lr}");
    assert!(sr["bridge_latency"]["rows_round_trip"]["count"].as_u64().unwrap() > 0, "{sr}");
    assert_eq!(lr["bridge_report"]["finished"], true, "{lr}");
    assert_eq!(sr["bridge_report"]["finished"], true, "{sr}");
    // Each host's processes used its own share of the run's services.
    assert_eq!(json(&learner.join("run.json"))["host"], "learner");
    assert_eq!(json(&sim.join("run.json"))["host"], "sim");
    (lr, sr)
}

#[test]
fn a_graph_split_across_two_hosts_runs_to_the_end_over_zenoh() {
    let dir = tempfile::tempdir().unwrap();
    let graph = split_graph(dir.path(), 300, "");
    let (learner, sim) = (dir.path().join("learner"), dir.path().join("sim"));
    // The sim host first: it waits for the learner host's run.
    let sim_host = host(&graph, "sim", &sim);
    std::thread::sleep(Duration::from_millis(500));
    let learner_host = host(&graph, "learner", &learner);
    wait_rows(&sim, 50);
    // Only the graph's endpoint listens: the learner host's bridge on its port, nothing
    // on the sim host.
    let port: u16 = std::fs::read_to_string(&graph).unwrap().split("127.0.0.1:").nth(1).unwrap()[..5]
        .trim_end_matches(|c: char| !c.is_ascii_digit())
        .parse()
        .unwrap();
    assert_eq!(listening_ports(&["macflow-bridge", &learner.display().to_string()]), vec![port]);
    assert_eq!(listening_ports(&["macflow-bridge", &sim.display().to_string()]), Vec::<u16>::new());
    let out = finish(learner_host, "learner");
    finish(sim_host, "sim");
    let (lr, sr) = assert_split_run(&learner, &sim, 300);
    assert_eq!(lr["restarts"].as_array().unwrap().len(), 0, "{lr}");
    // Without a restart, one bridge took every row, in order, once.
    let bridge = &lr["bridge_report"];
    assert_eq!(bridge["rows"], 300, "{lr}");
    assert_eq!((&bridge["rows_repeated"], &bridge["rows_out_of_order"]), (&0.into(), &0.into()), "{lr}");
    assert_eq!(sr["restarts"].as_array().unwrap().len(), 0, "{sr}");
    assert!(out.contains("cross-host weights_round_trip"), "{out}");
    assert_eq!(json(&learner.join("run.json"))["run_id"], json(&sim.join("run.json"))["run_id"]);
    assert!(pids(&[&dir.path().display().to_string()]).is_empty());
}

/// Two env instances on the sim host: each instance's journal crosses as its own row
/// stream, the learner host keeps a copy of each, and every transition arrives once.
#[test]
fn two_env_instances_on_the_sim_host_each_cross_to_the_learner_host() {
    let dir = tempfile::tempdir().unwrap();
    let graph = split_graph(dir.path(), 300, "");
    let text = std::fs::read_to_string(&graph).unwrap().replace("seed = 3", "seed = 3\nenv_instances = 2");
    std::fs::write(&graph, text).unwrap();
    let (learner, sim) = (dir.path().join("learner"), dir.path().join("sim"));
    let learner_host = host(&graph, "learner", &learner);
    let sim_host = host(&graph, "sim", &sim);
    finish(learner_host, "learner");
    let out = finish(sim_host, "sim");
    let learned = json(&learner.join("learner_report.json"));
    assert_eq!(learned["transitions_received"], 300, "{learned}");
    assert_eq!(learned["duplicate_transitions"], 0, "{learned}");
    assert_eq!(learned["interrupted"], false, "{learned}");
    for j in 0..2 {
        let (on_sim, on_learner) = (EnvFiles::of(&sim, j), EnvFiles::of(&learner, j));
        assert_eq!(json(&on_sim.report)["transitions_published"], 150, "instance {j}");
        let rollouts = macflow::data::Dataset::load(&on_sim.rollouts).unwrap();
        assert_eq!(rollouts.meta.transitions, 150, "instance {j}");
        // The learner host's copy of each journal goes once the run is complete.
        assert!(!on_learner.journal.exists(), "instance {j}");
    }
    let lr = json(&learner.join("report.json"));
    assert_eq!(lr["bridge_report"]["rows"], 300, "{lr}");
    assert!(out.contains("env instance 1: 150 steps"), "{out}");
    assert!(pids(&[&dir.path().display().to_string()]).is_empty());
}

#[test]
fn killed_bridges_are_restarted_and_every_transition_still_arrives_once() {
    let dir = tempfile::tempdir().unwrap();
    let graph = split_graph(dir.path(), 600, "");
    let (learner, sim) = (dir.path().join("learner"), dir.path().join("sim"));
    let learner_host = host(&graph, "learner", &learner);
    let sim_host = host(&graph, "sim", &sim);
    let kill = |run: &Path| {
        let victims = pids(&["macflow-bridge", &run.display().to_string()]);
        assert_eq!(victims.len(), 1, "{victims:?}");
        assert_eq!(unsafe { libc::kill(victims[0], libc::SIGKILL) }, 0);
    };
    wait_rows(&sim, 150);
    kill(&sim);
    wait_rows(&sim, 350);
    kill(&learner);
    finish(learner_host, "learner");
    finish(sim_host, "sim");
    let (lr, sr) = assert_split_run(&learner, &sim, 600);
    for r in [&lr, &sr] {
        let restarts = r["restarts"].as_array().unwrap();
        assert_eq!(restarts.len(), 1, "{r}");
        assert_eq!(restarts[0]["process"], "bridge");
    }
    // A row the killed learner-host bridge had published but not yet journaled comes
    // again after the resend; the learner counts it as a repeat and skips it (each step
    // enters its replay once: `transitions_received` above is distinct steps).
    let learned = json(&learner.join("learner_report.json"));
    assert!(learned["duplicate_transitions"].as_u64().unwrap() <= 256, "{learned}");
    assert!(pids(&[&dir.path().display().to_string()]).is_empty());
}

#[test]
fn a_graph_with_hosts_is_refused_by_macflow_run_and_bad_placements_name_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let graph = split_graph(dir.path(), 10, "");
    let out =
        Command::new(env!("CARGO_BIN_EXE_macflow")).args(["run", "--quiet"]).arg(&graph).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("macflow host") && err.contains("split.toml"), "{err}");
    assert!(!dir.path().join("runs").exists(), "nothing is written");
    let text = std::fs::read_to_string(&graph).unwrap();
    let sim = r#"processes = ["env", "actors"]"#;
    let cases: [(&[(&str, &str)], &str); 5] = [
        (&[(sim, r#"processes = ["env"]"#)], "the actors must be placed"),
        (&[(r#"processes = ["learner"]"#, r#"processes = ["learner", "actors"]"#)], "exactly one host"),
        (
            &[
                (r#"processes = ["learner"]"#, r#"processes = ["learner", "actors"]"#),
                (sim, r#"processes = ["env"]"#),
            ],
            "must share a host",
        ),
        (&[(r#"name = "sim""#, r#"name = "Sim!""#)], "hosts.name"),
        (&[("listen = [\"tcp/127.0.0.1:", "listen = [\"udp/127.0.0.1:")], "only tcp"),
    ];
    for (edits, says) in cases {
        let bad = dir.path().join("bad.toml");
        let to = edits.iter().fold(text.clone(), |t, (from, to)| t.replacen(from, to, 1));
        std::fs::write(&bad, &to).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_macflow"))
            .args(["host", "--quiet", "--name", "learner"])
            .arg(&bad)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("bad.toml") && err.contains(says), "{edits:?}: {err}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["host", "--quiet", "--name", "nowhere"])
        .arg(&graph)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--name nowhere") && err.contains("learner"), "{err}");
}

#[test]
fn a_killed_learner_on_its_host_resumes_from_that_hosts_journal() {
    let dir = tempfile::tempdir().unwrap();
    let graph = split_graph(dir.path(), 600, "");
    let (learner, sim) = (dir.path().join("learner"), dir.path().join("sim"));
    let learner_host = host(&graph, "learner", &learner);
    let sim_host = host(&graph, "sim", &sim);
    // Past the first online checkpoint (every 50 updates), so the restarted learner
    // takes its replay back from the learner host's journal.
    wait_rows(&sim, 250);
    let victims = pids(&["macflow-learner", &learner.display().to_string()]);
    assert_eq!(victims.len(), 1, "{victims:?}");
    assert_eq!(unsafe { libc::kill(victims[0], libc::SIGKILL) }, 0);
    finish(learner_host, "learner");
    finish(sim_host, "sim");
    let (lr, _) = assert_split_run(&learner, &sim, 600);
    let restarts = lr["restarts"].as_array().unwrap();
    assert_eq!((restarts.len(), &restarts[0]["process"]), (1, &Value::from("learner")), "{lr}");
    let learned = json(&learner.join("learner_report.json"));
    assert_eq!(learned["resumed"], true, "{learned}");
    assert!(learned["transitions_refilled"].as_u64().unwrap() >= 50, "{learned}");
}

/// kill -9 of a host's supervisor (its processes stop on their parent-death signal), then
/// `macflow host --resume` of its run directory.
fn kill_and_resume(mut supervisor: Child, run: &Path) -> Child {
    supervisor.kill().unwrap();
    supervisor.wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while !pids(&[&run.display().to_string()]).is_empty() {
        assert!(Instant::now() < deadline, "{}: processes outlived their supervisor", run.display());
        std::thread::sleep(Duration::from_millis(20));
    }
    Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["host", "--quiet", "--resume"])
        .arg(run)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

#[test]
fn each_host_whose_supervisor_died_is_resumed_while_the_other_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let graph = split_graph(dir.path(), 600, "");
    let (learner, sim) = (dir.path().join("learner"), dir.path().join("sim"));
    let learner_host = host(&graph, "learner", &learner);
    let sim_host = host(&graph, "sim", &sim);
    wait_rows(&sim, 200);
    let sim_host = kill_and_resume(sim_host, &sim);
    wait_rows(&sim, 400);
    let learner_host = kill_and_resume(learner_host, &learner);
    finish(learner_host, "learner (resumed)");
    finish(sim_host, "sim (resumed)");
    let (lr, sr) = assert_split_run(&learner, &sim, 600);
    for r in [&lr, &sr] {
        assert_eq!((r["resumed"].clone(), r["restarts"].as_array().unwrap().len()), (true.into(), 0), "{r}");
    }
    let learned = json(&learner.join("learner_report.json"));
    assert!(learned["transitions_refilled"].as_u64().unwrap() >= 200, "{learned}");
    assert!(pids(&[&dir.path().display().to_string()]).is_empty());
}

/// The tensors of a safetensors file by name, without its header (burn's parameter ids
/// are new in every process).
fn tensors(path: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors().into_iter().map(|(k, v)| (k, v.data().to_vec())).collect()
}

#[test]
fn a_lockstep_graph_split_across_hosts_repeats_the_one_machine_run_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let lockstep = "lockstep = true\n[runtime]\naction_deadline_ms = 60000";
    let split = split_graph(dir.path(), 150, lockstep);
    let (learner, sim) = (dir.path().join("learner"), dir.path().join("sim"));
    let learner_host = host(&split, "learner", &learner);
    let sim_host = host(&split, "sim", &sim);
    finish(learner_host, "learner");
    finish(sim_host, "sim");
    assert_split_run(&learner, &sim, 150);
    // The same graph on one machine.
    let text = std::fs::read_to_string(&split).unwrap();
    let one = dir.path().join("one.toml");
    std::fs::write(&one, &text[..text.find("[[hosts]]").unwrap()]).unwrap();
    let whole = dir.path().join("whole");
    let out = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["run", "--quiet", "--run-dir"])
        .arg(&whole)
        .arg(&one)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (a, b) = (
        macflow::data::Dataset::load(&sim.join("rollouts.safetensors")).unwrap(),
        macflow::data::Dataset::load(&whole.join("rollouts.safetensors")).unwrap(),
    );
    assert!(a.actions == b.actions, "the actors took the same actions on either side of the link");
    assert!(a.observations == b.observations && a.rewards == b.rewards);
    let ckpt = "checkpoint.safetensors";
    assert!(
        tensors(&learner.join(ckpt)) == tensors(&whole.join(ckpt)),
        "the learner ended with the same weights"
    );
    let (x, y) = (json(&learner.join("learner_report.json")), json(&whole.join("learner_report.json")));
    for key in ["online_updates", "weights_version", "eval_before", "eval_after"] {
        assert_eq!(x[key], y[key], "{key}");
    }
    for i in 0..6 {
        let actor =
            |d: &Path| json(&d.join(format!("actor_{i}_report.json")))["last_weights_version"].clone();
        assert_eq!(actor(&sim), actor(&whole));
    }
}
