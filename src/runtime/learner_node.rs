//! Learner process: the offline phase on the dataset (the algorithm's own update, e.g.
//! MAC-Flow's Algorithm 1), then the online phase with the same update on a replay buffer
//! the env's transitions fill (paper appendix E; offline data can be mixed in), publishing
//! weights every `publish_every` updates and evaluating every `eval_every`.
//!
//! A receiver thread (its own iceoryx2 node) moves transitions into a crossbeam channel,
//! so the trainer never waits on IPC.
//!
//! **Checkpoints and resumption.** The learner checkpoints atomically every
//! `checkpoint_every` updates: the networks, the optimizers' state, the last published
//! weights and [`LearnerState`], which records how many online transitions the updates
//! had seen. Its random stream is reseeded from the update count at every checkpoint, so
//! a learner resumed from one draws what an uninterrupted one would. A resumed learner
//! refills its replay buffer from the env's rollout journal, which holds every transition
//! as published. In lockstep, online checkpoints are taken only where an episode has just
//! ended and every update owed has been made, and only once the journal holds every
//! transition seen: a run resumed there (`macflow run --resume`) repeats the
//! uninterrupted run exactly.
use super::env_node::EnvFiles;
use super::graph::{Phases, RunInfo};
use super::latency::{LearnerEvents, Recorder as Latency};
use super::messages::{EnvStatus, LearnerStatus, Topics, TransitionHeader, TransitionLayout, now_ns, phase};
use super::ports::{self, CONNECT_EVERY, Ipc, ix};
use super::replay::ReplayBuffer;
use super::weights::{Published, WeightsPublisher};
use crate::algo::{self, Algorithm, Metrics, checkpoint};
use crate::data::Dataset;
use crate::data::batch::{Batch, DatasetSampler};
use crate::data::collect::{journal_rows, read_journal};
use crate::env::{EnvOptions, MultiAgentEnv, make_env};
use crate::eval::{EvalLog, EvalPhase, EvalResult, EvalRow, evaluate_greedy};
use crate::fsutil::atomic_write;
use crate::seeds::{self, Stream};
use crate::train::MetricsLog;
use anyhow::{Context, Result, bail, ensure};
use crossbeam::channel::{Receiver, RecvTimeoutError, bounded};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Progress that survives a learner restart (`<run>/learner_state.json`, written right
/// after the checkpoint it describes).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct LearnerState {
    pub offline_updates: usize,
    pub online_updates: usize,
    pub weights_version: u64,
    pub eval_before: Option<EvalResult>,
    /// Online transitions the updates so far have seen.
    #[serde(default)]
    pub transitions: u64,
    /// Per env instance, how many of its transitions `transitions` counts: each instance's
    /// are the first rows of its rollout journal. Empty in a state written before env
    /// instances existed (one instance: `transitions`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub instance_transitions: Vec<u64>,
}

impl LearnerState {
    pub fn path(run_dir: &Path) -> PathBuf {
        run_dir.join("learner_state.json")
    }

    /// The state of the run's last checkpoint, if it has one.
    pub fn load(run_dir: &Path) -> Result<Option<Self>> {
        let p = Self::path(run_dir);
        if !p.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&p).with_context(|| format!("read {}", p.display()))?;
        Ok(Some(serde_json::from_str(&text).with_context(|| format!("{}", p.display()))?))
    }

    pub fn updates(&self) -> u64 {
        (self.offline_updates + self.online_updates) as u64
    }

    /// Env instance `instance`'s transitions the checkpoint has seen.
    pub fn transitions_of(&self, instance: usize) -> u64 {
        match self.instance_transitions.get(instance) {
            Some(&t) => t,
            None if instance == 0 && self.instance_transitions.is_empty() => self.transitions,
            None => 0,
        }
    }
}

#[derive(Debug, Serialize)]
pub struct LearnerReport {
    pub offline_updates: usize,
    pub online_updates: usize,
    pub weights_version: u64,
    pub eval_before: Option<EvalResult>,
    pub eval_after: Option<EvalResult>,
    /// Distinct online transitions received (by env sequence number).
    pub transitions_received: u64,
    /// Transitions that arrived more than once (dropped).
    pub duplicate_transitions: u64,
    pub updates_per_second_online: f64,
    pub interrupted: bool,
    pub resumed: bool,
    /// Whether a resumed learner found the optimizers' state of its checkpoint.
    pub optimizer_state_restored: bool,
    /// Transitions a resumed learner took back from the rollout journal.
    pub transitions_refilled: u64,
}

/// The policy pool: the networks at every periodic evaluation, `policies/update_<u>.safetensors`.
pub fn pool_checkpoint(run_dir: &Path, updates: u64) -> PathBuf {
    run_dir.join("policies").join(format!("update_{updates:09}.safetensors"))
}

/// The learner's algorithm, progress and files.
struct Learner<'a> {
    run_dir: &'a Path,
    p: &'a Phases,
    seed: u64,
    algo: Box<dyn Algorithm>,
    state: LearnerState,
    rng: ChaCha8Rng,
    eval_env: Box<dyn MultiAgentEnv>,
    evals: EvalLog,
    /// The last weights published (saved with every checkpoint).
    published: Option<Published>,
    lat: Latency,
    /// Online weights publishes, updates per second, checkpoints and evaluations, on the
    /// clock messages carry.
    events: LearnerEvents,
    /// The latest evaluation's mean return (for the status line).
    last_eval: Option<f64>,
    /// `<run>/metrics.csv`, a row every `phases.log_every` updates.
    metrics: MetricsLog,
    /// The statistics of the latest update, logged by [`Learner::after_update`].
    last_metrics: Metrics,
    /// The learning curve's title: the graph's algorithm and env.
    title: String,
}

impl Learner<'_> {
    fn updates(&self) -> u64 {
        self.state.updates()
    }

    /// One update on `batch`; an error if any statistic is not finite.
    fn update(&mut self, batch: &Batch, what: &str) -> Result<()> {
        let t0 = Instant::now();
        let (algo, rng) = (&mut self.algo, &mut self.rng);
        let m = crate::nn::on_compute_pool(|| algo.update(batch, rng))?;
        self.lat.record_ns(what, t0.elapsed().as_nanos() as u64);
        algo::ensure_finite(&m, what, self.updates() + 1)?;
        self.last_metrics = m;
        Ok(())
    }

    /// Networks, optimizers and published weights into files named by the update count
    /// (`<run>/resume/`), then the state that names them, the commit point: a crash at
    /// any moment leaves the previous checkpoint whole. Then `checkpoint.safetensors`
    /// (the networks, for users) and the older files. The random stream restarts from the
    /// update count, as a learner resumed here starts it.
    fn checkpoint(&mut self) -> Result<()> {
        if self.state.online_updates > 0 {
            self.events.checkpoint(now_ns());
        }
        let updates = self.updates();
        let files = CheckpointFiles::of(self.run_dir, updates);
        checkpoint::save_optimizers(&self.algo.optimizers(), updates, &files.optimizers)?;
        self.algo.save(&files.networks)?;
        if let Some(w) = &self.published {
            w.save(&files.published)?;
        }
        atomic_write(
            &LearnerState::path(self.run_dir),
            serde_json::to_string_pretty(&self.state)?.as_bytes(),
        )?;
        self.events.save()?;
        let copy = self.run_dir.join(".checkpoint.safetensors.link");
        let _ = std::fs::remove_file(&copy);
        std::fs::hard_link(&files.networks, &copy).context("link checkpoint.safetensors")?;
        std::fs::rename(&copy, self.run_dir.join(CHECKPOINT)).context("replace checkpoint.safetensors")?;
        for e in std::fs::read_dir(self.run_dir.join(RESUME_DIR))?.flatten() {
            if !files.holds(&e.path()) {
                let _ = std::fs::remove_file(e.path());
            }
        }
        self.rng = seeds::rng(self.seed, Stream::Learner, updates);
        Ok(())
    }

    fn evaluate(&mut self) -> Result<EvalResult> {
        let seed = seeds::seed_of(self.seed, Stream::Evaluation, 0);
        evaluate_greedy(self.algo.as_mut(), self.eval_env.as_mut(), self.p.eval_episodes, seed)
    }

    /// An evaluation logged to `evals.csv` and drawn in `learning_curve.png`, with the
    /// networks kept in the policy pool.
    fn evaluate_and_log(&mut self, phase: EvalPhase) -> Result<EvalResult> {
        let t0 = now_ns();
        let r = self.evaluate()?;
        if phase == EvalPhase::Online {
            self.events.evaluation(t0, now_ns());
        }
        let updates = self.updates();
        if self.evals.rows().last().is_none_or(|row| row.updates != updates) {
            self.algo.save(&pool_checkpoint(self.run_dir, updates))?;
            self.evals.push(EvalRow::new(phase, updates, self.state.transitions, &r))?;
            let switch = (self.p.offline_steps > 0 && self.p.online_steps > 0)
                .then_some((self.p.offline_steps as f64, "online fine-tuning starts"));
            crate::plot::learning_curve(
                &self.run_dir.join("learning_curve.png"),
                &self.title,
                "updates",
                &self.evals.curve(),
                switch,
            )?;
        }
        self.last_eval = Some(r.mean_return);
        Ok(r)
    }

    /// After each update: its statistics and the periodic evaluation, if they are due.
    fn after_update(&mut self, phase: EvalPhase) -> Result<()> {
        let updates = self.updates();
        if self.p.log_every > 0 && updates.is_multiple_of(self.p.log_every as u64) {
            self.metrics.push(updates as usize, std::mem::take(&mut self.last_metrics))?;
        }
        if self.p.eval_every > 0 && updates.is_multiple_of(self.p.eval_every as u64) {
            self.evaluate_and_log(phase)?;
        }
        Ok(())
    }
}

const CHECKPOINT: &str = "checkpoint.safetensors";
const RESUME_DIR: &str = "resume";

/// The files of the resumable checkpoint taken after `updates` updates.
struct CheckpointFiles {
    networks: PathBuf,
    optimizers: PathBuf,
    published: PathBuf,
}

impl CheckpointFiles {
    fn of(run_dir: &Path, updates: u64) -> Self {
        let f = |what: &str| run_dir.join(RESUME_DIR).join(format!("{what}-{updates:09}.safetensors"));
        CheckpointFiles { networks: f("networks"), optimizers: f("optimizers"), published: f("published") }
    }

    fn holds(&self, path: &Path) -> bool {
        [&self.networks, &self.optimizers, &self.published].iter().any(|p| p.as_path() == path)
    }
}
/// Per env step: not seen yet, taken back from the journal, received over IPC.
const REFILLED: u8 = 1;
const RECEIVED: u8 = 2;

/// The learner's services (names and payload types in `messages` and `ports`): the
/// weights to the actors, its status, and the env's status (the env's end).
struct LearnerPorts {
    node: Node<Ipc>,
    weights: WeightsPublisher,
    status: Publisher<Ipc, LearnerStatus, ()>,
    /// One per env instance.
    env_status: Vec<Subscriber<Ipc, EnvStatus, ()>>,
}

impl LearnerPorts {
    fn open(info: &RunInfo, weights_len: usize, n_agents: usize) -> Result<Self> {
        let topics = Topics::of(info);
        let node = ports::node(&ports::node_name(info, "learner"))?;
        let env_status = (0..info.graph.env_instances)
            .map(|j| ix(ports::env_status(&node, &topics, j)?.subscriber_builder().create(), "env status"))
            .collect::<Result<_>>()?;
        Ok(LearnerPorts {
            weights: WeightsPublisher::new(&node, &topics, info.run_id, weights_len, n_agents)?,
            status: ix(
                ports::learner_status(&node, &topics)?.publisher_builder().create(),
                "learner status",
            )?,
            env_status,
            node,
        })
    }

    fn stop_requested(&self) -> bool {
        ports::stop_requested(&self.node, Duration::ZERO)
    }

    fn send_status(&self, status: LearnerStatus) -> Result<()> {
        ix(self.status.send_copy(status), "learner status").map(drop)
    }

    /// The deployed policy to the actors, as the weights of online update `l`'s count.
    fn publish(&mut self, l: &mut Learner) -> Result<()> {
        let t0 = Instant::now();
        let mut w = l.algo.deployed_weights()?;
        let export = t0.elapsed();
        let t1 = Instant::now();
        let updates = l.state.online_updates as u64;
        let version = self.weights.publish(&w, updates)?;
        l.lat.record_ns("weights_export", export.as_nanos() as u64);
        l.lat.record_ns("weights_publish", t1.elapsed().as_nanos() as u64);
        l.events.publish(now_ns());
        l.published = Some(Published { version, updates, flat: std::mem::take(&mut w.flat) });
        l.state.weights_version = version;
        Ok(())
    }

    /// A resumed learner's first publish: the weights the actors acted with at its
    /// checkpoint, under their version; a fresh one publishes its policy.
    fn publish_first(&mut self, l: &mut Learner, resumed: bool) -> Result<()> {
        let Some(w) = l.published.take().filter(|_| resumed) else { return self.publish(l) };
        let mut d = l.algo.deployed_weights()?;
        ensure!(
            w.flat.len() == d.flat.len(),
            "published_weights.safetensors holds {} weights, the policy has {}",
            w.flat.len(),
            d.flat.len()
        );
        d.flat = w.flat;
        self.weights.resume_from(w.version.saturating_sub(1));
        l.state.weights_version = self.weights.publish(&d, w.updates)?;
        l.events.publish(now_ns());
        l.published = Some(Published { version: l.state.weights_version, updates: w.updates, flat: d.flat });
        Ok(())
    }
}

/// The online replay and what the learner knows of the env's transitions.
struct Online {
    replay: ReplayBuffer,
    /// Per env step: 0, [`REFILLED`] or [`RECEIVED`].
    seen: Vec<u8>,
    /// Distinct transitions taken (refilled or received).
    received: u64,
    duplicates: u64,
    /// Whether the last transition taken ended an episode (lockstep checkpoints go there).
    at_episode_end: bool,
    /// Per env instance: whether it has sent every step it was asked for.
    env_finished: Vec<bool>,
    /// Per env instance: `(episode, seq)` of its last transition taken. Its next one
    /// follows it when it is the same episode's next step (`seq` + instances), whose action
    /// is then the last one's next action.
    last: Vec<Option<(u64, u64)>>,
    /// Per env instance: its distinct transitions taken (a prefix of its journal).
    instance_received: Vec<u64>,
    /// The algorithm's batches carry the data's next actions (ICQ's in-sample target).
    next_actions: bool,
}

impl Online {
    /// Takes one transition from the receiver: new ones into the replay, repeats counted.
    fn take(&mut self, (h, data): Transition) -> Result<()> {
        let (seq, j, k) = (h.stamp.seq as usize, h.instance as usize, self.last.len());
        ensure!(seq < self.seen.len(), "transition {seq} beyond online_steps {}", self.seen.len());
        ensure!(j < k && seq % k == j, "transition {seq} from env instance {j} of {k}");
        match std::mem::replace(&mut self.seen[seq], RECEIVED) {
            0 => {
                self.received += 1;
                self.instance_received[j] += 1;
                let (episode, seq) = (h.stamp.episode, h.stamp.seq);
                let follows = self.last[j].is_some_and(|l| l == (episode, seq.wrapping_sub(k as u64)));
                self.replay.push(&data, h.terminal != 0, h.truncated != 0, follows, j);
                self.at_episode_end = h.terminal != 0 || h.truncated != 0;
                self.last[j] = Some((episode, seq));
            }
            // The service's history repeats what the journal gave back.
            REFILLED => {}
            _ => self.duplicates += 1,
        }
        Ok(())
    }

    /// Whether an update is owed: the replay holds a batch's worth (or `learning_starts`)
    /// and fewer updates than `updates_per_step` per transition taken have been made.
    fn update_due(&self, p: &Phases, updates: usize) -> bool {
        self.replay.len() >= p.batch_size.min(p.learning_starts.max(1))
            && (!self.next_actions || self.replay.len_with_next_actions() > 0)
            && (updates as u64) < p.updates_owed(self.received)
    }
}

/// What the online phase hands to the report.
struct OnlineOutcome {
    interrupted: bool,
    received: u64,
    /// Per env instance.
    instance_received: Vec<u64>,
    duplicates: u64,
    refilled: u64,
    updates_per_second: f64,
}

pub fn run(run_dir: &Path, resume: bool) -> Result<LearnerReport> {
    let info = RunInfo::load(run_dir)?;
    let g = info.graph.clone();
    let p = &g.phases;
    let eval_env = make_env(&g.env, &EnvOptions { agent_obsk: g.agent_obsk })?;
    let spec = eval_env.spec().clone();
    let overrides = g.algo_overrides()?;
    let algo = algo::make(&g.algo, &spec, g.device()?, g.seed, overrides.as_ref())?;
    let mut l = Learner {
        run_dir,
        p,
        seed: g.seed,
        algo,
        state: LearnerState::default(),
        rng: seeds::rng(g.seed, Stream::Learner, 0),
        eval_env,
        evals: EvalLog::open(run_dir)?,
        published: None,
        lat: Latency::open(run_dir, "learner")?,
        events: LearnerEvents::open(run_dir)?,
        last_eval: None,
        metrics: MetricsLog::open(run_dir, 0)?,
        last_metrics: Metrics::new(),
        title: format!("{} on {}", g.algo, g.env),
    };
    let (resumed, optimizer_restored) = if resume { restore(&mut l)? } else { (false, false) };
    if !resumed {
        l.evals.clear()?;
    }
    let mut ports = LearnerPorts::open(&info, l.algo.deployed_weights()?.flat.len(), spec.n_agents())?;
    ports.weights.resume_from(l.state.weights_version);
    let dataset = match &info.dataset {
        Some(path) => Some(Dataset::load_for(path, &spec)?),
        None => None,
    };
    let sampler = dataset.as_ref().map(DatasetSampler::new).transpose()?;
    let mut status = LearnerStatus { run_id: info.run_id, phase: phase::OFFLINE, ..Default::default() };

    let mut interrupted = offline_phase(&mut l, &ports, sampler.as_ref(), resumed, &mut status)?;
    if l.state.eval_before.is_none() && !interrupted {
        l.state.eval_before = Some(l.evaluate_and_log(EvalPhase::Offline)?);
        l.checkpoint()?;
    }
    let online =
        online_phase(&mut l, &mut ports, &info, &spec, sampler.as_ref(), resumed, interrupted, &mut status)?;
    interrupted |= online.interrupted;

    let eval_after = if interrupted { None } else { Some(l.evaluate_and_log(EvalPhase::Online)?) };
    l.state.transitions = online.received;
    l.state.instance_transitions = online.instance_received.clone();
    // Interrupted, a lockstep learner keeps its last (exactly resumable) checkpoint; any
    // other keeps its progress if the journals hold what it has seen.
    let files = EnvFiles::all(run_dir, &g);
    if !interrupted
        || (!p.lockstep && journaled(&files, &spec, &online.instance_received, false, &ports.node)?)
    {
        l.checkpoint()?;
    }
    l.lat.save()?;
    l.events.save()?;
    status.phase = phase::DONE;
    status.eval_done = eval_after.is_some() as u32;
    status.eval_return = eval_after.as_ref().map_or(f64::NAN, |e| e.mean_return);
    ports.send_status(status)?;
    let report = LearnerReport {
        offline_updates: l.state.offline_updates,
        online_updates: l.state.online_updates,
        weights_version: l.state.weights_version,
        eval_before: l.state.eval_before.clone(),
        eval_after,
        transitions_received: online.received,
        duplicate_transitions: online.duplicates,
        updates_per_second_online: online.updates_per_second,
        interrupted,
        resumed,
        optimizer_state_restored: optimizer_restored,
        transitions_refilled: online.refilled,
    };
    atomic_write(&run_dir.join("learner_report.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    Ok(report)
}

/// The offline phase: updates on the dataset, evaluated and checkpointed on their
/// schedules. Returns whether a stop interrupted it.
fn offline_phase(
    l: &mut Learner,
    ports: &LearnerPorts,
    sampler: Option<&DatasetSampler>,
    resumed: bool,
    status: &mut LearnerStatus,
) -> Result<bool> {
    let p = l.p;
    if p.offline_steps > 0 && p.eval_every > 0 && !resumed {
        l.evaluate_and_log(EvalPhase::Offline)?; // the curve's first point: the initial policy
    }
    while l.state.offline_updates < p.offline_steps {
        if ports.stop_requested() {
            return Ok(true);
        }
        let sampler = sampler.context("offline_steps > 0 needs a dataset")?;
        let batch = sampler.sample_for(p.batch_size, l.algo.batch_window(), &mut l.rng);
        l.update(&batch, "offline_update")?;
        l.state.offline_updates += 1;
        l.after_update(EvalPhase::Offline)?;
        status.updates = 0;
        if l.state.offline_updates.is_multiple_of(50) {
            status.transitions_received = l.state.offline_updates as u64;
            status.eval_return = l.last_eval.unwrap_or(f64::NAN);
            ports.send_status(*status)?;
        }
        if l.state.offline_updates.is_multiple_of(p.checkpoint_every) {
            l.checkpoint()?;
        }
    }
    Ok(false)
}

/// The online phase: the replay refilled from the journal (resumed) and fed by the
/// receiver thread, the updates it is owed, weights publishes, evaluations and
/// checkpoints, until the env has finished and every transition is taken. In lockstep it
/// takes one transition at a time, after the updates owed to those before it.
#[allow(clippy::too_many_arguments)]
fn online_phase(
    l: &mut Learner,
    ports: &mut LearnerPorts,
    info: &RunInfo,
    spec: &crate::env::EnvSpec,
    sampler: Option<&DatasetSampler>,
    resumed: bool,
    interrupted: bool,
    status: &mut LearnerStatus,
) -> Result<OnlineOutcome> {
    let p = l.p;
    let layout = TransitionLayout::of(spec);
    let dims =
        crate::data::Dims { t: 0, n: layout.n, o: layout.o, a: layout.a, s: spec.state_dim, k: layout.k };
    let g = &info.graph;
    let k = g.env_instances;
    let mut on = Online {
        replay: ReplayBuffer::new(layout, dims, p.replay_capacity, k),
        seen: vec![0u8; p.online_steps],
        received: 0,
        duplicates: 0,
        at_episode_end: false,
        env_finished: vec![false; k],
        last: vec![None; k],
        instance_received: vec![0; k],
        next_actions: l.algo.needs_next_actions(),
    };
    let files = EnvFiles::all(l.run_dir, g);
    // A resumed learner takes back every transition the journals hold (a whole-run resume
    // has cut each to the checkpoint's); the service's history adds any sent since.
    let mut refilled = 0;
    for (j, f) in files.iter().enumerate().filter(|_| resumed) {
        let rows = refill(&f.journal, g, j, spec, layout, &mut on)?;
        ensure!(
            rows >= l.state.transitions_of(j),
            "{} holds {rows} transitions, fewer than the {} the checkpoint has seen",
            f.journal.display(),
            l.state.transitions_of(j)
        );
        refilled += rows;
    }
    on.received = refilled;
    on.at_episode_end = on.received == l.state.transitions;
    let stop = Arc::new(AtomicBool::new(false));
    let (rx, receiver) = spawn_receiver(info, layout, stop.clone())?;
    let online_start = Instant::now();
    let updates_at_start = l.state.online_updates;
    let mut interrupted = interrupted;
    if !interrupted {
        ports.publish_first(l, resumed)?;
        status.phase = phase::ONLINE;
        let mut checkpoint_due = false;
        let mut last_connect = Instant::now();
        loop {
            if ports.stop_requested() {
                interrupted = true;
                break;
            }
            if checkpoint_due
                && (!p.lockstep || (on.at_episode_end && !on.update_due(p, l.state.online_updates)))
                && journaled(&files, spec, &on.instance_received, p.lockstep, &ports.node)?
            {
                l.state.transitions = on.received;
                l.state.instance_transitions = on.instance_received.clone();
                l.checkpoint()?;
                checkpoint_due = false;
            }
            // Take every transition that has arrived; in lockstep, one, and only once the
            // updates owed to those before it are done (and a checkpoint due is written).
            let all_finished = on.env_finished.iter().all(|&f| f);
            let mut wait = Duration::from_millis(if all_finished { 0 } else { 1 });
            while !(p.lockstep
                && (on.update_due(p, l.state.online_updates) || (checkpoint_due && on.at_episode_end)))
            {
                match rx.recv_timeout(wait) {
                    Ok(t) => on.take(t)?,
                    Err(RecvTimeoutError::Timeout) => break,
                    Err(RecvTimeoutError::Disconnected) => bail!("the transition receiver stopped"),
                }
                wait = Duration::ZERO;
            }
            for (done, sub) in on.env_finished.iter_mut().zip(&ports.env_status) {
                *done |= ports::newest(sub, "env status")?.is_some_and(|s| s.finished != 0);
            }
            if on.update_due(p, l.state.online_updates) {
                let offline = sampler.map(|s| (s, p.offline_fraction));
                let batch = on.replay.sample(p.batch_size, offline, on.next_actions, &mut l.rng);
                l.update(&batch, "online_update")?;
                l.events.update(now_ns());
                l.state.online_updates += 1;
                l.state.transitions = on.received;
                if l.state.online_updates.is_multiple_of(p.publish_every) {
                    ports.publish(l)?;
                }
                l.after_update(EvalPhase::Online)?;
                checkpoint_due |= l.state.online_updates.is_multiple_of(p.checkpoint_every);
            } else if on.env_finished.iter().all(|&f| f) && on.received as usize >= p.online_steps {
                break;
            }
            if last_connect.elapsed() >= CONNECT_EVERY {
                ports.weights.connect_new_subscribers()?;
                last_connect = Instant::now();
            }
            status.updates = l.state.online_updates as u64;
            status.eval_return = l.last_eval.unwrap_or(f64::NAN);
            status.weights_version = l.state.weights_version;
            status.transitions_received = on.received;
            ports.send_status(*status)?;
        }
    }
    stop.store(true, Ordering::Relaxed);
    let _ = receiver.join();
    let seconds = online_start.elapsed().as_secs_f64();
    Ok(OnlineOutcome {
        interrupted,
        received: on.received,
        instance_received: on.instance_received,
        duplicates: on.duplicates,
        refilled,
        updates_per_second: (l.state.online_updates - updates_at_start) as f64 / seconds.max(1e-9),
    })
}

/// Restores the last checkpoint, if there is one: networks, optimizers, state, random
/// stream; evaluations past it are dropped (they will be made again). Returns whether it
/// resumed and whether the optimizers' state was found.
fn restore(l: &mut Learner) -> Result<(bool, bool)> {
    let Some(state) = LearnerState::load(l.run_dir)? else { return Ok((false, false)) };
    let updates = state.updates();
    let files = CheckpointFiles::of(l.run_dir, updates);
    l.algo.load(&files.networks).context("resume from the last checkpoint")?;
    l.algo.resume_at(updates);
    let optim = &files.optimizers;
    let restored =
        optim.exists() && checkpoint::load_optimizers(&mut l.algo.optimizers_mut(), updates, optim)?;
    l.published = Published::load(&files.published)?;
    if !restored {
        eprintln!(
            "learner: no optimizer state for update {updates} in {}: Adam moments restart from zero",
            optim.display()
        );
    }
    l.state = state;
    l.rng = seeds::rng(l.seed, Stream::Learner, updates);
    l.evals.keep_until(updates)?;
    l.metrics = MetricsLog::open(l.run_dir, updates as usize)?;
    Ok((true, restored))
}

/// Refills the replay from env instance `instance`'s rollout journal, in order; returns
/// the transitions taken. (Instances are refilled one after another, not interleaved as
/// they arrived: the replay samples uniformly, so only which rows a full ring evicts
/// first differs.)
fn refill(
    journal: &Path,
    g: &super::graph::Graph,
    instance: usize,
    spec: &crate::env::EnvSpec,
    layout: TransitionLayout,
    on: &mut Online,
) -> Result<u64> {
    // The journal's rows are the instance's consecutive steps; episodes are counted as
    // the env counts them, so the first transition received after the refill links to the
    // last row.
    let (mut episode, mut follows, mut local) = (0u64, false, 0u64);
    let rows = read_journal(spec, journal, Some(g.instance_steps(instance)), |row| {
        on.replay.push(&layout.from_journal_row(row), row.terminal, row.truncated, follows, instance);
        let seq = g.run_step(instance, local);
        on.seen[seq as usize] = REFILLED;
        on.last[instance] = Some((episode, seq));
        local += 1;
        follows = !(row.terminal || row.truncated);
        if !follows {
            episode += 1;
        }
        Ok(())
    })?;
    on.instance_received[instance] = rows as u64;
    Ok(rows as u64)
}

/// Whether each env instance's rollout journal holds its first `transitions[j]`
/// transitions; with `wait` (lockstep) this waits for the env to journal them (it does so
/// right after sending each).
fn journaled(
    files: &[EnvFiles],
    spec: &crate::env::EnvSpec,
    transitions: &[u64],
    wait: bool,
    node: &Node<super::ports::Ipc>,
) -> Result<bool> {
    loop {
        let mut all = true;
        for (f, &t) in files.iter().zip(transitions) {
            all &= journal_rows(spec, &f.journal)? as u64 >= t;
        }
        if all {
            return Ok(true);
        }
        if !wait || ports::stop_requested(node, Duration::from_micros(200)) {
            return Ok(false);
        }
    }
}

type Transition = (TransitionHeader, Vec<f32>);

/// The receiver thread: its own node and subscriber (iceoryx2 ports stay on the thread
/// that made them), forwarding each transition's header and a copy of its payload.
fn spawn_receiver(
    info: &RunInfo,
    layout: TransitionLayout,
    stop: Arc<AtomicBool>,
) -> Result<(Receiver<Transition>, std::thread::JoinHandle<Result<()>>)> {
    let (tx, rx) = bounded::<Transition>(65_536);
    let (run_id, online_steps, topics) = (info.run_id, info.graph.phases.online_steps, Topics::of(info));
    let instances = info.graph.env_instances;
    let node_name = ports::node_name(info, "learner-rx");
    let (ready_tx, ready_rx) = bounded::<Result<()>>(1);
    let handle = std::thread::spawn(move || -> Result<()> {
        let setup = (|| {
            let node = ports::node(&node_name)?;
            let sub = ix(
                ports::transitions(&node, &topics, online_steps, instances)?.subscriber_builder().create(),
                "transition subscriber",
            )?;
            Ok::<_, anyhow::Error>((node, sub))
        })();
        let (node, sub) = match setup {
            Ok(x) => {
                let _ = ready_tx.send(Ok(()));
                x
            }
            Err(e) => {
                let _ = ready_tx.send(Err(anyhow::anyhow!("{e:#}")));
                return Err(e);
            }
        };
        while !stop.load(Ordering::Relaxed) {
            let mut any = false;
            while let Some(s) = ix(sub.receive(), "receive transition")? {
                let h = *s.user_header();
                h.stamp.check(run_id).context("transition")?;
                ensure!(
                    s.payload().len() == layout.len(),
                    "transition of {} values, expected {}",
                    s.payload().len(),
                    layout.len()
                );
                if tx.send((h, s.payload().to_vec())).is_err() {
                    return Ok(());
                }
                any = true;
            }
            if !any {
                ports::stop_requested(&node, Duration::from_micros(500));
            }
        }
        Ok(())
    });
    ready_rx.recv().context("transition receiver thread")??;
    Ok((rx, handle))
}
