//! `macflow run <graph.toml>`: checks the graph, makes the dataset if it is absent,
//! cleans what crashed runs left in shared memory, launches the learner, the env and one
//! actor per agent as separate processes, restarts the ones that crash (an actor as it
//! was; the learner from its last checkpoint; the env from its rollout journal), streams
//! a status line, and ends with the
//! per-agent latency table and the evaluation returns before and after fine-tuning.
//!
//! Every process is told only the run directory; `run.json` there holds the run id
//! (which namespaces every service name) and the graph.
use super::env_node::EnvFiles;
use super::graph::{Graph, RunInfo, Side};
use super::latency;
use super::messages::{EnvStatus, LearnerStatus, Topics, phase};
use super::ports::{self, ix};
use crate::data::collect::collect;
use crate::env::{EnvOptions, make_env};
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// How often children are checked; a crash is noticed within this (≤ 200 ms).
const POLL: Duration = Duration::from_millis(20);
/// How often the status line is appended to `<run>/status.log`.
const STATUS_LOG_EVERY: Duration = Duration::from_secs(30);
/// How long a stopping process may take before it is killed.
const STOP_GRACE: Duration = Duration::from_secs(30);

#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct Restart {
    pub process: String,
    /// From the last check that saw it alive to the new process being spawned.
    pub detected_within_ms: f64,
    pub exit: String,
}

/// `report.json` of a run.
#[derive(Debug, Serialize, serde::Deserialize)]
pub struct RunReport {
    pub run_id: String,
    pub run_dir: PathBuf,
    pub graph_file: PathBuf,
    pub env: String,
    pub algo: String,
    pub latency: std::collections::BTreeMap<String, latency::AgentProfile>,
    pub learner_latency: std::collections::BTreeMap<String, latency::Summary>,
    /// A host of a multi-host graph: the cross-host round trips its bridge measured.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub bridge_latency: std::collections::BTreeMap<String, latency::Summary>,
    /// Per env instance: its online steps and their rate.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub env_throughput: Vec<latency::EnvThroughput>,
    /// A host of a multi-host graph: `bridge_report.json`.
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub bridge_report: serde_json::Value,
    pub eval_return_before: Option<f64>,
    pub eval_return_after: Option<f64>,
    /// Env instance 0's `env_report.json` (the run's one env, unless `env_instances` > 1).
    pub env_report: serde_json::Value,
    /// With `env_instances` > 1: every instance's report, instance 0 first.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub env_reports: Vec<serde_json::Value>,
    pub learner_report: serde_json::Value,
    pub restarts: Vec<Restart>,
    pub dead_nodes_cleaned: usize,
    pub interrupted: bool,
    /// Continued with `macflow run --resume` (this report covers the last launch).
    #[serde(default)]
    pub resumed: bool,
    pub seconds: f64,
    /// The CPU the learner trained on ([`crate::bench::machine`]).
    #[serde(default)]
    pub machine: String,
    /// Its bf16 engine (`amx`, `avx512-bf16` or `none`: with none, a `matmul = "bf16"`
    /// learner ran f32 products).
    #[serde(default)]
    pub bf16_engine: String,
    /// From `evals.csv`: the return at the end of the offline phase, the best and the last
    /// online one.
    #[serde(default)]
    pub evals: crate::eval::PhaseEnds,
}

struct Proc {
    name: String,
    args: Vec<String>,
    child: Child,
    /// Exited successfully: not restarted.
    done: bool,
    restarts: usize,
}

/// A run directory ready for its processes.
pub struct Prepared {
    pub info: RunInfo,
    pub run_dir: PathBuf,
    pub bin_dir: PathBuf,
    pub n_agents: usize,
    pub dead_nodes_cleaned: usize,
    /// In a graph that spans hosts: this host's side (its processes and a bridge).
    pub side: Option<Side>,
}

impl Prepared {
    /// The command lines that start the run's processes by hand (what `run` spawns).
    pub fn commands(&self) -> Vec<String> {
        let (b, d) = (self.bin_dir.display(), self.run_dir.display());
        let mut c =
            vec![format!("{b}/macflow-learner --run-dir {d}"), format!("{b}/macflow-env --run-dir {d}")];
        c.extend((0..self.n_agents).map(|i| format!("{b}/macflow-actor --run-dir {d} --agent {i}")));
        c
    }
}

/// Everything before the first process starts: the graph is checked, the dataset made if
/// absent, stale shared memory cleaned, the run directory and its `run.json` written.
pub fn prepare(graph_file: &Path, progress: bool) -> Result<Prepared> {
    prepare_in(graph_file, None, progress)
}

/// [`prepare`], in `run_dir` if given (which must not hold a run yet) instead of a new
/// `<out>/<name>-<run id>/`.
pub fn prepare_in(graph_file: &Path, run_dir: Option<&Path>, progress: bool) -> Result<Prepared> {
    let graph = Graph::load(graph_file)?;
    graph.validate(graph_file)?;
    if !graph.hosts.is_empty() {
        let names: Vec<&str> = graph.hosts.iter().map(|h| h.name.as_str()).collect();
        bail!(
            "{}: the graph places its processes on the hosts {names:?}: start each with \
             macflow host {} --name <host>",
            graph_file.display(),
            graph_file.display()
        );
    }
    let bin_dir = binaries()?;
    let dataset = ensure_dataset(&graph, progress)?;
    let dead_nodes_cleaned = clean_stale();
    let run_id: u64 = rand::random::<u64>() ^ std::process::id() as u64;
    let run_dir = match run_dir {
        Some(d) => {
            if RunInfo::path(d).exists() {
                bail!("{} already holds a run (resume it with macflow run --resume)", d.display());
            }
            d.to_path_buf()
        }
        None => graph.out.join(format!("{}-{run_id:016x}", graph.name)),
    };
    std::fs::create_dir_all(run_dir.join("logs")).with_context(|| format!("create {}", run_dir.display()))?;
    let info =
        RunInfo { run_id, graph_file: graph_file.to_path_buf(), graph: graph.clone(), dataset, host: None };
    info.save(&run_dir)?;
    let n = graph.env_spec()?.n_agents();
    Ok(Prepared { info, run_dir, bin_dir, n_agents: n, dead_nodes_cleaned, side: None })
}

/// `macflow host <graph> --name <host>`: this machine's share of a graph that spans
/// hosts. The learner's host makes the run (its id, dataset and `run.json`) and answers
/// the other host's query for it over zenoh; the other host waits for that answer, so the
/// two may start in either order. Each host writes `<out>/<name>-<run id>/<host>/` (or
/// `run_dir`), launches its processes and its bridge, restarts them as `macflow run`
/// does, and ends once its own work is done: the learner host when the learner has
/// finished and the other host knows, the sim host when the env and the bridge have.
pub fn host(graph_file: &Path, name: &str, run_dir: Option<&Path>, progress: bool) -> Result<RunReport> {
    let graph = Graph::load(graph_file)?;
    let spec = graph.validate(graph_file)?;
    anyhow::ensure!(
        !graph.hosts.is_empty(),
        "{}: the graph names no [[hosts]]; run it on one machine with macflow run",
        graph_file.display()
    );
    let (h, side) = graph.host(name).with_context(|| format!("{}", graph_file.display()))?;
    let bin_dir = binaries()?;
    anyhow::ensure!(
        bin_dir.join("macflow-bridge").exists(),
        "macflow-bridge is missing next to {} (build all binaries: cargo build --release --bins)",
        bin_dir.display()
    );
    let info = match side {
        Side::Learner => {
            let dataset = ensure_dataset(&graph, progress)?;
            let run_id: u64 = rand::random::<u64>() ^ std::process::id() as u64;
            RunInfo {
                run_id,
                graph_file: graph_file.to_path_buf(),
                graph: graph.clone(),
                dataset,
                host: None,
            }
        }
        Side::Sim => {
            let learner_host = graph.hosts.iter().find(|o| o.name != name).map_or("", |o| o.name.as_str());
            if progress {
                let via: Vec<&String> = h.connect.iter().chain(&h.listen).collect();
                eprintln!("host {name}: asking host {learner_host} for its run (zenoh on {via:?})");
            }
            let mut told = 0;
            let theirs = super::bridge::query_run_info(h, &graph.name, |waited| {
                if progress && waited.as_secs() >= told + 10 {
                    told = waited.as_secs();
                    eprintln!("host {name}: still waiting for host {learner_host} ({told} s)");
                }
            })?;
            anyhow::ensure!(
                serde_json::to_value(&theirs.graph)? == serde_json::to_value(&graph)?,
                "{}: host {learner_host} runs a different graph (compare its run.json with this file)",
                graph_file.display()
            );
            RunInfo { dataset: None, graph_file: graph_file.to_path_buf(), ..theirs }
        }
    };
    let info = RunInfo { host: Some(name.to_string()), ..info };
    let dead_nodes_cleaned = clean_stale();
    let run_dir = match run_dir {
        Some(d) => {
            if RunInfo::path(d).exists() {
                bail!("{} already holds a run", d.display());
            }
            d.to_path_buf()
        }
        None => graph.out.join(format!("{}-{:016x}", graph.name, info.run_id)).join(name),
    };
    std::fs::create_dir_all(run_dir.join("logs")).with_context(|| format!("create {}", run_dir.display()))?;
    info.save(&run_dir)?;
    let prepared =
        Prepared { info, run_dir, bin_dir, n_agents: spec.n_agents(), dead_nodes_cleaned, side: Some(side) };
    launch(prepared, false, progress)
}

/// The directory of the runtime's binaries (next to this one), checked.
fn binaries() -> Result<PathBuf> {
    let bin_dir = std::env::current_exe()?.parent().context("executable directory")?.to_path_buf();
    for b in ["macflow-env", "macflow-actor", "macflow-learner"] {
        if !bin_dir.join(b).exists() {
            bail!(
                "{} is missing next to {} (build all binaries: cargo build --release --bins)",
                b,
                bin_dir.display()
            );
        }
    }
    Ok(bin_dir)
}

/// Removes what crashed runs left in shared memory; returns the dead nodes cleaned.
fn clean_stale() -> usize {
    let cleaned = ports::cleanup_dead_nodes();
    // Wake-up words no live process holds are a crashed run's (see `futex`).
    super::futex::remove_stale();
    cleaned
}

/// Checks everything before any process starts, then runs the graph to completion.
pub fn run(graph_file: &Path, progress: bool) -> Result<RunReport> {
    launch(prepare(graph_file, progress)?, false, progress)
}

/// [`run`] in a given run directory (see [`prepare_in`]).
pub fn run_in(graph_file: &Path, run_dir: &Path, progress: bool) -> Result<RunReport> {
    launch(prepare_in(graph_file, Some(run_dir), progress)?, false, progress)
}

/// Whether the run in `run_dir` completed (its learner finished uninterrupted; on the
/// sim host of a multi-host graph, its env).
pub fn is_complete(run_dir: &Path) -> bool {
    let finished = |file: &str| {
        read_json(&run_dir.join(file)).get("interrupted").and_then(|v| v.as_bool()) == Some(false)
    };
    let info = RunInfo::load(run_dir).ok();
    let sim_host = info.as_ref().is_some_and(|i| {
        i.host.as_deref().is_some_and(|h| i.graph.host(h).is_ok_and(|(_, side)| side == Side::Sim))
    });
    let done = match &info {
        Some(i) if sim_host => EnvFiles::all(run_dir, &i.graph)
            .iter()
            .all(|f| f.report.file_name().and_then(|n| n.to_str()).is_some_and(finished)),
        _ => finished("learner_report.json"),
    };
    done && run_dir.join("report.json").exists()
}

/// `macflow run --resume <run dir>`: continues a run whose processes all died (a killed
/// supervisor, a machine restart) under the same run id. The learner resumes from its
/// last checkpoint; the rollout journal is cut to the transitions that checkpoint had
/// seen, so the env continues from there and the learner refills its replay buffer from
/// it; evaluations after the checkpoint are made again. A complete run is left as it is.
/// In lockstep, the resumed run ends as the uninterrupted one would (see `learner_node`).
pub fn resume(run_dir: &Path, progress: bool) -> Result<RunReport> {
    let info = RunInfo::load(run_dir)?;
    if is_complete(run_dir) {
        return serde_json::from_value(read_json(&run_dir.join("report.json")))
            .with_context(|| format!("{}", run_dir.join("report.json").display()));
    }
    // The processes of a supervisor that was just killed stop on their own (their
    // parent-death signal); wait for them before touching their files.
    let until = Instant::now() + STOP_GRACE;
    while ports::live_nodes_of(&info) > 0 {
        if Instant::now() > until {
            bail!(
                "run {:016x} in {} is still running; stop it before resuming",
                info.run_id,
                run_dir.display()
            );
        }
        std::thread::sleep(POLL);
    }
    let spec = info.graph.env_spec()?;
    let state = super::learner_node::LearnerState::load(run_dir)?;
    if let Some(host) = info.host.clone() {
        return resume_host(run_dir, info, &host, progress);
    }
    let files = EnvFiles::all(run_dir, &info.graph);
    for (j, f) in files.iter().enumerate() {
        let journal = &f.journal;
        match &state {
            Some(s) if journal.exists() => {
                crate::data::collect::truncate_journal(&spec, journal, s.transitions_of(j) as usize)
                    .with_context(|| {
                        format!("resume: {} is behind the learner's checkpoint", journal.display())
                    })?
            }
            Some(s) if s.transitions_of(j) > 0 => bail!(
                "resume: {} is missing, but the learner's checkpoint has seen {} of its transitions",
                journal.display(),
                s.transitions_of(j)
            ),
            // No online data behind the checkpoint: the online phase starts afresh.
            _ => remove_if_present(journal)?,
        }
        remove_if_present(&f.rollouts)?;
        remove_if_present(&f.report)?;
    }
    for stale in ["learner_report.json", "report.json"] {
        remove_if_present(&run_dir.join(stale))?;
    }
    let dead_nodes_cleaned = clean_stale();
    let prepared = Prepared {
        n_agents: spec.n_agents(),
        info,
        run_dir: run_dir.to_path_buf(),
        bin_dir: binaries()?,
        dead_nodes_cleaned,
        side: None,
    };
    launch(prepared, state.is_some(), progress)
}

/// [`resume`] of one host's share of a multi-host run, while the other host goes on (or
/// is resumed too). Nothing is cut: the learner refills from its host's whole journal,
/// the env continues its own, and the sim host's bridge sends the learner host whatever
/// its ack lacks.
fn resume_host(run_dir: &Path, info: RunInfo, host: &str, progress: bool) -> Result<RunReport> {
    let (_, side) = info.graph.host(host)?;
    for f in EnvFiles::all(run_dir, &info.graph) {
        remove_if_present(&f.rollouts)?;
        remove_if_present(&f.report)?;
    }
    for stale in ["learner_report.json", "bridge_report.json", "report.json"] {
        remove_if_present(&run_dir.join(stale))?;
    }
    let dead_nodes_cleaned = clean_stale();
    let prepared = Prepared {
        n_agents: info.graph.env_spec()?.n_agents(),
        info,
        run_dir: run_dir.to_path_buf(),
        bin_dir: binaries()?,
        dead_nodes_cleaned,
        side: Some(side),
    };
    // A learner without a checkpoint starts afresh under --resume too.
    launch(prepared, true, progress)
}

fn remove_if_present(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            Err(e).with_context(|| format!("remove {}", path.display()))
        }
        _ => Ok(()),
    }
}

/// Launches the run's processes (the learner resuming from the run's checkpoint when
/// `resumed`, the env from its journal when there is one) and supervises them to the end.
fn launch(prepared: Prepared, resumed: bool, progress: bool) -> Result<RunReport> {
    let start = Instant::now();
    let Prepared { info, run_dir, bin_dir, n_agents: n, dead_nodes_cleaned, side } = prepared;
    let (graph, run_id) = (info.graph.clone(), info.run_id);
    if progress {
        eprintln!(
            "run {run_id:016x}: {} with {} ({n} agents), {} offline updates then {} online env steps → {}{}",
            graph.env,
            graph.algo,
            graph.phases.offline_steps,
            graph.phases.online_steps,
            run_dir.display(),
            if resumed { " (resumed)" } else { "" }
        );
        if dead_nodes_cleaned > 0 {
            eprintln!("cleaned the shared-memory resources of {dead_nodes_cleaned} dead iceoryx2 node(s)");
        }
    }

    let node = ports::node(&ports::node_name(&info, "supervisor"))?;
    let topics = Topics::of(&info);
    let env_files = EnvFiles::all(&run_dir, &graph);
    let env_status = (0..graph.env_instances)
        .map(|j| ix(ports::env_status(&node, &topics, j)?.subscriber_builder().create(), "env status"))
        .collect::<Result<Vec<_>>>()?;
    let learner_status =
        ix(ports::learner_status(&node, &topics)?.subscriber_builder().create(), "learner status")?;
    let dir = run_dir.display().to_string();
    let with_resume = |mut args: Vec<String>, yes: bool| {
        if yes {
            args.push("--resume".into());
        }
        args
    };
    let (learner_here, sim_here) = match side {
        None => (true, true),
        Some(Side::Learner) => (true, false),
        Some(Side::Sim) => (false, true),
    };
    let mut procs = Vec::new();
    if learner_here {
        let args = with_resume(vec!["--run-dir".into(), dir.clone()], resumed);
        procs.push(spawn(&bin_dir, &run_dir, "learner", "macflow-learner", args)?);
    }
    if sim_here {
        for (j, f) in env_files.iter().enumerate() {
            let args = vec!["--run-dir".into(), dir.clone(), "--instance".into(), j.to_string()];
            // An instance whose journal exists continues it.
            let args = with_resume(args, f.journal.exists());
            procs.push(spawn(&bin_dir, &run_dir, &f.process, "macflow-env", args)?);
        }
        for i in 0..n {
            let args = vec!["--run-dir".into(), dir.clone(), "--agent".into(), i.to_string()];
            procs.push(spawn(&bin_dir, &run_dir, &format!("actor_{i}"), "macflow-actor", args)?);
        }
    }
    if side.is_some() {
        procs.push(spawn(
            &bin_dir,
            &run_dir,
            "bridge",
            "macflow-bridge",
            vec!["--run-dir".into(), dir.clone()],
        )?);
    }
    // The run (this host's share of it) is over once these have finished: the learner on
    // one machine; on a host, its learner or its envs, and its bridge.
    let finishers: Vec<&str> = match side {
        None => vec!["learner"],
        Some(Side::Learner) => vec!["learner", "bridge"],
        Some(Side::Sim) => env_files.iter().map(|f| f.process.as_str()).chain(["bridge"]).collect(),
    };
    let bar = if progress {
        indicatif::ProgressBar::new_spinner()
            .with_style(indicatif::ProgressStyle::with_template("{spinner} {msg}").expect("template"))
    } else {
        indicatif::ProgressBar::hidden()
    };
    let (mut es, mut ls) = (vec![EnvStatus::default(); env_status.len()], LearnerStatus::default());
    let mut restarts = Vec::new();
    let mut interrupted = false;
    let mut last_seen = Instant::now();
    let mut rate = Rates::new();
    let mut status_log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(run_dir.join("status.log"))
        .with_context(|| format!("open {}", run_dir.join("status.log").display()))?;
    let mut last_logged = Instant::now() - STATUS_LOG_EVERY;
    let failure: Option<anyhow::Error> = loop {
        if ports::stop_requested(&node, POLL) {
            interrupted = true;
            break None;
        }
        for (e, sub) in es.iter_mut().zip(&env_status) {
            *e = ports::newest(sub, "env status")?.unwrap_or(*e);
        }
        ls = ports::newest(&learner_status, "learner status")?.unwrap_or(ls);
        let mut fatal = None;
        for p in procs.iter_mut().filter(|p| !p.done) {
            let Some(status) = p.child.try_wait()? else { continue };
            if status.success() {
                p.done = true;
                continue;
            }
            let exit = format!("{status}");
            if restarts.len() >= graph.runtime.max_restarts {
                fatal = Some(anyhow::anyhow!(
                    "{} failed ({exit}) after {} restarts; see {}/logs",
                    p.name,
                    restarts.len(),
                    run_dir.display()
                ));
                break;
            }
            // The learner resumes from its checkpoint, an env from its rollout journal.
            let is_env = env_files.iter().any(|f| f.process == p.name);
            let mut args = p.args.clone();
            if (p.name == "learner" || is_env) && !args.contains(&"--resume".to_string()) {
                args.push("--resume".into());
            }
            let bin = match p.name.as_str() {
                "learner" => "macflow-learner",
                _ if is_env => "macflow-env",
                "bridge" => "macflow-bridge",
                _ => "macflow-actor",
            };
            let times = p.restarts + 1;
            *p = spawn(&bin_dir, &run_dir, &p.name, bin, args)?;
            p.restarts = times;
            restarts.push(Restart {
                process: p.name.clone(),
                detected_within_ms: last_seen.elapsed().as_secs_f64() * 1e3,
                exit,
            });
            bar.println(format!("{} exited abnormally; restarted", p.name));
        }
        last_seen = Instant::now();
        if let Some(e) = fatal {
            break Some(e);
        }
        if finishers.iter().all(|f| procs.iter().any(|p| p.name == *f && p.done)) {
            break None; // the run (this host's share) is complete
        }
        if let Some(msg) = rate.line(&combined(&es), &ls) {
            // Long runs outlive terminals: the line also goes to the run's status.log.
            if last_logged.elapsed() >= STATUS_LOG_EVERY {
                status_log
                    .write_all(format!("{:>8.0} s  {msg}\n", start.elapsed().as_secs_f64()).as_bytes())?;
                last_logged = Instant::now();
            }
            bar.set_message(msg);
            bar.tick();
        }
    };
    bar.finish_and_clear();
    // Stop whoever is left (actors wait for observations forever; the env may be paced).
    stop_all(&mut procs);
    super::futex::remove_run(Topics::of(&info).prefix());
    if let Some(e) = failure {
        return Err(e);
    }
    let report = summarize(&run_dir, &info, restarts, dead_nodes_cleaned, interrupted, resumed, start)?;
    if !report.interrupted {
        // Complete: the rollouts files hold every journaled row.
        for f in &env_files {
            remove_if_present(&f.journal)?;
        }
    }
    Ok(report)
}

/// The env instances' statuses as one: steps, episodes and fallbacks summed, the last
/// return instance 0's.
fn combined(statuses: &[EnvStatus]) -> EnvStatus {
    let mut all = statuses[0];
    for s in &statuses[1..] {
        all.env_steps += s.env_steps;
        all.episodes += s.episodes;
        all.fallback_actions += s.fallback_actions;
        all.stale_actions += s.stale_actions;
    }
    all
}

/// Status line state: rates over the last interval.
struct Rates {
    at: Instant,
    steps: u64,
    updates: u64,
    printed: Instant,
}

impl Rates {
    fn new() -> Self {
        Rates { at: Instant::now(), steps: 0, updates: 0, printed: Instant::now() - Duration::from_secs(1) }
    }

    fn line(&mut self, es: &EnvStatus, ls: &LearnerStatus) -> Option<String> {
        if self.printed.elapsed() < Duration::from_millis(500) {
            return None;
        }
        self.printed = Instant::now();
        let dt = self.at.elapsed().as_secs_f64().max(1e-6);
        let phase_name = match ls.phase {
            phase::OFFLINE => "offline",
            phase::ONLINE => "online",
            phase::DONE => "done",
            _ => "starting",
        };
        let updates = if ls.phase == phase::OFFLINE { ls.transitions_received } else { ls.updates };
        let sps = es.env_steps.saturating_sub(self.steps) as f64 / dt;
        let ups = updates.saturating_sub(self.updates) as f64 / dt;
        (self.at, self.steps, self.updates) = (Instant::now(), es.env_steps, updates);
        let evaluated = ls.phase != phase::STARTING && ls.eval_return.is_finite();
        let eval = if evaluated { format!("{:.1}", ls.eval_return) } else { "-".into() };
        Some(format!(
            "{phase_name:<8} updates {updates:>7} ({ups:>6.0}/s)  eval {eval}  env steps {:>7} ({sps:>6.0}/s)  episodes {}  last return {:.1}  weights v{}  fallbacks {}",
            es.env_steps, es.episodes, es.last_episode_return, ls.weights_version, es.fallback_actions
        ))
    }
}

fn spawn(bin_dir: &Path, run_dir: &Path, name: &str, bin: &str, args: Vec<String>) -> Result<Proc> {
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(run_dir.join("logs").join(format!("{name}.log")))
        .with_context(|| format!("open the log of {name}"))?;
    let mut cmd = Command::new(bin_dir.join(bin));
    cmd.args(&args).stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
    // SAFETY: prctl is async-signal-safe; it only sets this child's parent-death signal,
    // so no process outlives a supervisor that was killed.
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let child = cmd.spawn().with_context(|| format!("start {bin}"))?;
    Ok(Proc { name: name.to_string(), args, child, done: false, restarts: 0 })
}

/// SIGTERM to every live child (iceoryx2 turns it into a termination request each loop
/// checks), then SIGKILL after the grace period.
fn stop_all(procs: &mut [Proc]) {
    for p in procs.iter_mut() {
        if p.child.try_wait().ok().flatten().is_none() {
            // SAFETY: kill(2) on our own child's pid.
            unsafe { libc::kill(p.child.id() as i32, libc::SIGTERM) };
        }
    }
    let until = Instant::now() + STOP_GRACE;
    for p in procs.iter_mut() {
        while p.child.try_wait().ok().flatten().is_none() {
            if Instant::now() > until {
                let _ = p.child.kill();
                let _ = p.child.wait();
                break;
            }
            std::thread::sleep(POLL);
        }
    }
}

/// The dataset of the graph: the file if present, else collected as `[dataset.collect]`
/// says (written atomically).
fn ensure_dataset(g: &Graph, progress: bool) -> Result<Option<PathBuf>> {
    let Some(src) = &g.dataset else { return Ok(None) };
    if src.path.exists() {
        return Ok(Some(src.path.clone()));
    }
    let c = src.collect.as_ref().expect("validate checked [dataset.collect]");
    let mut env = make_env(&g.env, &EnvOptions { agent_obsk: g.agent_obsk })?;
    let mut policy = crate::env::registry::behaviour_policy(&g.env, &c.policy)?;
    if progress {
        eprintln!(
            "collecting {} episodes of '{}' on {} into {}",
            c.episodes,
            c.policy,
            g.env,
            src.path.display()
        );
    }
    let ds = collect(env.as_mut(), policy.as_mut(), c.episodes, c.seed, g.agent_obsk, |_, _| {})?;
    if let Some(parent) = src.path.parent() {
        std::fs::create_dir_all(parent)?;
    }
    ds.save(&src.path)?;
    Ok(Some(src.path.clone()))
}

fn read_json(path: &Path) -> serde_json::Value {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null)
}

fn summarize(
    run_dir: &Path,
    info: &RunInfo,
    restarts: Vec<Restart>,
    dead_nodes_cleaned: usize,
    interrupted: bool,
    resumed: bool,
    start: Instant,
) -> Result<RunReport> {
    let env_reports: Vec<serde_json::Value> =
        EnvFiles::all(run_dir, &info.graph).iter().map(|f| read_json(&f.report)).collect();
    let env_report = env_reports[0].clone();
    let learner_report = read_json(&run_dir.join("learner_report.json"));
    // A run stopped in its offline phase (Ctrl-C, or a learner sent SIGTERM) has no
    // histograms yet: its report has empty latency tables and no profile.json.
    let prof =
        if !latency::has_histograms(run_dir) { latency::Profile::default() } else { write_profile(run_dir)? };
    let eval = |k: &str| learner_report.get(k).and_then(|e| e.get("mean_return")).and_then(|v| v.as_f64());
    let report = RunReport {
        run_id: format!("{:016x}", info.run_id),
        run_dir: run_dir.to_path_buf(),
        graph_file: info.graph_file.clone(),
        env: info.graph.env.clone(),
        algo: info.graph.algo.clone(),
        latency: prof.latency,
        learner_latency: prof.learner,
        bridge_latency: prof.bridge,
        env_throughput: prof.env_throughput,
        bridge_report: read_json(&run_dir.join("bridge_report.json")),
        eval_return_before: eval("eval_before"),
        eval_return_after: eval("eval_after"),
        // A host without the learner (a multi-host graph's sim host) judges by its envs.
        interrupted: interrupted
            || match info.host.is_some() && learner_report.is_null() {
                true => {
                    env_reports.iter().any(|r| r.get("interrupted").and_then(|v| v.as_bool()).unwrap_or(true))
                }
                false => learner_report.get("interrupted").and_then(|v| v.as_bool()).unwrap_or(true),
            },
        env_report,
        env_reports: if env_reports.len() > 1 { env_reports } else { vec![] },
        learner_report,
        restarts,
        dead_nodes_cleaned,
        resumed,
        seconds: start.elapsed().as_secs_f64(),
        machine: crate::bench::machine(),
        bf16_engine: crate::nn::bf16_matmul::engine_name().into(),
        evals: crate::eval::PhaseEnds::of(crate::eval::EvalLog::open(run_dir)?.rows()),
    };
    crate::fsutil::atomic_write(
        &run_dir.join("report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    Ok(report)
}

/// `macflow profile <run dir>`: `profile.json` and `latency.png` from the run's
/// histograms and timelines (no `latency.png` on a learner-only host); returns the profile.
pub fn write_profile(run_dir: &Path) -> Result<latency::Profile> {
    let prof = latency::profile(run_dir)?;
    crate::fsutil::atomic_write(
        &run_dir.join("profile.json"),
        serde_json::to_string_pretty(&prof)?.as_bytes(),
    )?;
    let info = RunInfo::load(run_dir).ok();
    // The learner host of a multi-host graph runs no decision loop: the figure is the
    // other host's.
    if info.as_ref().is_some_and(|i| i.host.is_some()) && prof.latency.is_empty() {
        return Ok(prof);
    }
    let what = "Decision round trip (observation sent → action back)";
    let title = match info {
        Some(info) => format!("{what} · {} on {} · {}", info.graph.algo, info.graph.env, info.graph.name),
        None => what.to_string(),
    };
    crate::plot::latency(&run_dir.join("latency.png"), &latency_figure(&prof, title))?;
    Ok(prof)
}

/// What `latency.png` draws of a profile.
fn latency_figure(prof: &latency::Profile, title: String) -> crate::plot::LatencyFigure {
    let mut agents: Vec<_> = prof.latency.iter().collect();
    agents.sort_by_key(|(name, _)| name.strip_prefix("agent_").and_then(|i| i.parse::<usize>().ok()));
    let agents = agents
        .into_iter()
        .map(|(name, a)| {
            let b = &a.breakdown;
            crate::plot::AgentLatency {
                label: name.strip_prefix("agent_").unwrap_or(name).to_string(),
                p50_us: a.p50_us,
                p90_us: a.p90_us,
                p99_us: a.p99_us,
                mean_parts_us: [b.observation_hop_us, b.inference_us, b.action_hop_us, b.waiting_us],
            }
        })
        .collect();
    let t = &prof.timeline;
    crate::plot::LatencyFigure {
        title,
        agents,
        seconds: t
            .round_trip
            .iter()
            .map(|s| crate::plot::SecondLatency { t_s: s.t_s, p50_us: s.p50_us, p99_us: s.p99_us })
            .collect(),
        publishes_s: t.weights_publishes_s.clone(),
        updates_per_second: t.updates_per_second.iter().map(|u| (u.t_s, u.updates as f64)).collect(),
        checkpoints_s: t.checkpoints_s.clone(),
        evaluations_s: t.evaluations_s.clone(),
    }
}

/// The child dies with its parent (kill -9 included): SIGKILL on the parent's death, so a
/// rerun never finds the work still being done by an orphan.
pub fn die_with_parent(cmd: &mut Command) {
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
