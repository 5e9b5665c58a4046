//! The env process: owns the MuJoCo (or other) environment. Per decision round it
//! publishes each agent's observation on that agent's topic, waits until every agent's
//! action for that round has arrived (or the deadline passes: then the configured
//! fallback, counted), steps, and publishes the joint transition to the learner.
//!
//! Online, the env is paced by the learner: it runs at most `max_lead` env steps ahead of
//! the updates it is owed (`updates_per_step` per step after `learning_starts`), so the
//! update-to-data ratio is the configured one whatever the machine's speed. In lockstep
//! (`phases.lockstep`) it also waits, at a step whose weights are due, until the learner
//! has published them.
//!
//! With `env_instances = k`, k env processes run side by side, each with its own topics,
//! episodes, seeds and files ([`EnvFiles`]); instance j steps the run's step numbers
//! j, j + k, ... ([`Graph::run_step`](super::graph::Graph::run_step)), and paces itself on
//! those numbers, so the update-to-data ratio holds over all instances.
use super::graph::{Fallback, RunInfo};
use super::latency::{Recorder as Latency, Timeline};
use super::messages::{
    ActionMsg, EnvStatus, LearnerStatus, MAX_ACTION, Observation, Stamp, Topics, TransitionHeader,
    TransitionLayout, now_ns, phase,
};
use super::ports::{self, CONNECT_EVERY, Ipc, ix};
use super::wait::{Waiter, Waker};
use crate::data::collect::{Recorder, legal_masks};
use crate::env::{Action, ActionSpace, EnvOptions, make_env};
use crate::seeds;
use anyhow::{Context, Result, bail, ensure};
use iceoryx2::node::Node;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use serde::Serialize;
use std::path::Path;
use std::time::{Duration, Instant};

/// The files of env instance `instance` in a run directory: instance 0 keeps the names a
/// run's one env always had, instance j > 0 adds `_<j>`.
#[derive(Clone, Debug)]
pub struct EnvFiles {
    pub instance: usize,
    /// Every online step as published (see [`JOURNAL`]).
    pub journal: std::path::PathBuf,
    pub online_episodes: std::path::PathBuf,
    pub report: std::path::PathBuf,
    /// The journal as a dataset, written at the end.
    pub rollouts: std::path::PathBuf,
    /// The process's name in logs and latency files (`env`, `env_1`, ...).
    pub process: String,
}

impl EnvFiles {
    pub fn of(run_dir: &Path, instance: usize) -> Self {
        let sfx = if instance == 0 { String::new() } else { format!("_{instance}") };
        EnvFiles {
            instance,
            journal: run_dir.join(format!("rollouts{sfx}.journal")),
            online_episodes: run_dir.join(format!("online_episodes{sfx}.csv")),
            report: run_dir.join(format!("env{sfx}_report.json")),
            rollouts: run_dir.join(format!("rollouts{sfx}.safetensors")),
            process: format!("env{sfx}"),
        }
    }

    /// The files of every instance of the graph in `run_dir`.
    pub fn all(run_dir: &Path, graph: &super::graph::Graph) -> Vec<Self> {
        (0..graph.env_instances).map(|j| Self::of(run_dir, j)).collect()
    }

    /// The instance whose process name ([`EnvFiles::process`]) `process` is, if it is an
    /// env's.
    pub fn instance_of_process(process: &str) -> Option<usize> {
        match process {
            "env" => Some(0),
            _ => process.strip_prefix("env_")?.parse().ok().filter(|&j| j > 0),
        }
    }
}

/// What the env process reports at the end (`<run>/env_report.json`, instance j > 0:
/// `env_<j>_report.json`).
#[derive(Debug, Serialize)]
pub struct EnvReport {
    pub instance: usize,
    pub env_steps: u64,
    pub episodes: u64,
    pub episode_returns: Vec<f64>,
    /// Per agent: actions replaced by the fallback after the deadline.
    pub fallback_actions: Vec<u64>,
    /// Actions that arrived for a round already decided (late or duplicate); dropped.
    pub stale_actions: u64,
    pub transitions_published: u64,
    /// Env steps per second of wall time over this run of the process's online phase.
    pub steps_per_second: f64,
    pub interrupted: bool,
}

/// The env's services (names and payload types in `messages` and `ports`): per agent an
/// observation publisher and an action subscriber, the wake-up pair that tells actors a
/// round's observations are out and the env that actions are in, the transitions to the
/// learner, and the two status topics.
struct EnvPorts {
    /// Every message carries it; an action of another run is dropped.
    run_id: u64,
    node: Node<Ipc>,
    observations: Vec<Publisher<Ipc, Observation, ()>>,
    actions: Vec<Subscriber<Ipc, ActionMsg, ()>>,
    observations_ready: Waker,
    action_ready: Waiter,
    transitions: Publisher<Ipc, [f32], TransitionHeader>,
    learner_status: Subscriber<Ipc, LearnerStatus, ()>,
    env_status: Publisher<Ipc, EnvStatus, ()>,
}

impl EnvPorts {
    fn open(info: &RunInfo, n: usize, layout: TransitionLayout, files: &EnvFiles) -> Result<Self> {
        let (g, topics, instance) = (&info.graph, Topics::of(info), files.instance);
        let node = ports::node(&ports::node_name(info, &files.process))?;
        let mut observations = Vec::with_capacity(n);
        let mut actions = Vec::with_capacity(n);
        for i in 0..n {
            let obs = ports::observation(&node, &topics, instance, i)?.publisher_builder().create();
            observations.push(ix(obs, "observation publisher")?);
            actions.push(ix(
                ports::action(&node, &topics, instance, i)?.subscriber_builder().create(),
                "action subscriber",
            )?);
        }
        let strategy = g.runtime.wait;
        let spin = Duration::from_micros(g.runtime.spin_us);
        let transitions = ports::transitions(&node, &topics, g.phases.online_steps, g.env_instances)?
            .publisher_builder()
            .initial_max_slice_len(layout.len())
            .create();
        Ok(EnvPorts {
            observations_ready: Waker::new(&node, strategy, &topics.observations_ready())?,
            action_ready: Waiter::new(&node, strategy, spin, &topics.action_ready(instance))?,
            transitions: ix(transitions, "transition publisher")?,
            learner_status: ix(
                ports::learner_status(&node, &topics)?.subscriber_builder().create(),
                "learner status",
            )?,
            env_status: ix(
                ports::env_status(&node, &topics, instance)?.publisher_builder().create(),
                "env status",
            )?,
            observations,
            actions,
            node,
            run_id: info.run_id,
        })
    }

    /// The learner's newest status (`last` if none arrived).
    fn learner(&self, last: LearnerStatus) -> Result<LearnerStatus> {
        Ok(ports::newest(&self.learner_status, "learner status")?.unwrap_or(last))
    }

    /// Offline phase: nothing to step until the learner goes online. Whether it did
    /// (false: it finished without an online phase, or a stop was requested).
    fn wait_for_online(&self, learner: &mut LearnerStatus) -> Result<bool> {
        loop {
            if ports::stop_requested(&self.node, Duration::from_millis(20)) {
                return Ok(false);
            }
            *learner = self.learner(*learner)?;
            match learner.phase {
                phase::ONLINE => return Ok(true),
                phase::DONE => return Ok(false),
                _ => {}
            }
        }
    }

    /// Pacing: waits until the learner has made `owed` updates (or finished). False if a
    /// stop was requested.
    fn wait_for_learner(&self, owed: u64, learner: &mut LearnerStatus) -> Result<bool> {
        let mut last_connect = Instant::now();
        loop {
            *learner = self.learner(*learner)?;
            if learner.updates >= owed || learner.phase == phase::DONE {
                return Ok(!ports::stop_requested(&self.node, Duration::ZERO));
            }
            // A restarted learner's subscriber is connected (and handed the history of
            // transitions) only by a send or an explicit update.
            if last_connect.elapsed() >= CONNECT_EVERY {
                ix(self.transitions.update_connections(), "update transition connections")?;
                last_connect = Instant::now();
            }
            if ports::stop_requested(&self.node, Duration::from_micros(200)) {
                return Ok(false);
            }
        }
    }

    /// Publishes each agent's observation of round `[episode, step, seq]` and wakes the
    /// actors; returns when each was sent.
    fn send_observations(
        &self,
        [episode, step, seq]: [u64; 3],
        obs: &[Vec<f64>],
        legal: &[Option<Vec<bool>>],
    ) -> Result<Vec<u64>> {
        let mut sent_ns = Vec::with_capacity(obs.len());
        for (i, publisher) in self.observations.iter().enumerate() {
            let mut m = Observation::new(
                Stamp::new(self.run_id, i, episode, step, seq),
                &obs[i],
                legal[i].as_deref(),
            )?;
            m.stamp.sent_ns = now_ns();
            sent_ns.push(m.stamp.sent_ns);
            ix(publisher.send_copy(m), "send observation")?;
        }
        self.observations_ready.wake()?;
        Ok(sent_ns)
    }

    /// The actions of round `seq` that arrive before `deadline`, with each agent's latency
    /// recorded; a late or duplicate action is counted stale and dropped.
    fn receive_actions(
        &self,
        seq: u64,
        deadline: Instant,
        spec: &crate::env::EnvSpec,
        sent_ns: &[u64],
        rec: &mut RoundLatency,
        tally: &mut EnvTally,
    ) -> Result<Vec<Option<Action>>> {
        let n = self.actions.len();
        let mut joint: Vec<Option<Action>> = vec![None; n];
        let mut missing = n;
        let mut last_connect = Instant::now();
        self.action_ready.wait_until(deadline, || {
            // A restarted actor is connected, and handed this round's observation from
            // the history, only by a send or an explicit update.
            if last_connect.elapsed() >= CONNECT_EVERY {
                for p in &self.observations {
                    ix(p.update_connections(), "update observation connections")?;
                }
                last_connect = Instant::now();
            }
            for (i, sub) in self.actions.iter().enumerate() {
                while let Some(s) = ix(sub.receive(), "receive action")? {
                    let m: &ActionMsg = &s;
                    let now = now_ns();
                    if m.stamp.run_id != self.run_id || m.stamp.seq != seq || joint[i].is_some() {
                        tally.stale += 1;
                        continue;
                    }
                    joint[i] = Some(decode_action(m, &spec.agents[i].action)?);
                    missing -= 1;
                    rec.record(i, now, sent_ns[i], m);
                }
            }
            Ok((missing == 0).then_some(()))
        })?;
        Ok(joint)
    }
}

/// Per agent: the round trip, its IPC part and the action's hop, in the latency
/// histograms, and every round trip on the timeline.
struct RoundLatency {
    lat: Latency,
    timeline: Timeline,
    names: Vec<[String; 3]>,
}

impl RoundLatency {
    fn open(run_dir: &Path, n: usize, process: &str) -> Result<Self> {
        let names = (0..n)
            .map(|i| {
                [format!("agent_{i}_round_trip"), format!("agent_{i}_ipc"), format!("agent_{i}_action_hop")]
            })
            .collect();
        Ok(RoundLatency {
            lat: Latency::open(run_dir, process)?,
            timeline: Timeline::open_for(run_dir, process)?,
            names,
        })
    }

    fn record(&mut self, agent: usize, now: u64, sent_ns: u64, m: &ActionMsg) {
        let rt = now.saturating_sub(sent_ns);
        let [round_trip, ipc, hop] = &self.names[agent];
        self.lat.record_ns(round_trip, rt);
        self.lat.record_ns(ipc, rt.saturating_sub(m.inference_ns));
        self.lat.record_ns(hop, now.saturating_sub(m.stamp.sent_ns));
        self.timeline.record_ns(now, rt);
    }

    fn save(&mut self) -> Result<()> {
        self.lat.save()?;
        self.timeline.save()
    }
}

/// Env instance `instance` of the run in `run_dir`; `resume`: a restart after a crash,
/// which continues the rollouts from the journal ([`Recorder::journaled`]) with the next
/// step number.
pub fn run(run_dir: &Path, resume: bool, instance: usize) -> Result<EnvReport> {
    let info = RunInfo::load(run_dir)?;
    let g = &info.graph;
    ensure!(
        instance < g.env_instances,
        "--instance {instance}: the graph runs {} env instance(s)",
        g.env_instances
    );
    let files = EnvFiles::of(run_dir, instance);
    let mut env = make_env(&g.env, &EnvOptions { agent_obsk: g.agent_obsk })?;
    let spec = env.spec().clone();
    let n = spec.n_agents();
    let layout = TransitionLayout::of(&spec);
    let ports = EnvPorts::open(&info, n, layout, &files)?;
    let mut rec = RoundLatency::open(run_dir, n, &files.process)?;

    let mut learner = LearnerStatus::default();
    if !ports.wait_for_online(&mut learner)? {
        let stopped = learner.phase != phase::DONE;
        return finish(&files, &mut rec, Recorder::new(&spec), EnvTally::new(n, instance), stopped, &info);
    }

    // Every recorded step is journaled; a restarted env picks the rollouts up from the
    // journal (the episode in flight is cut there) and goes on with the next step number,
    // so the learner sees each number once.
    let journal = &files.journal;
    if !resume && journal.exists() {
        bail!("{} exists: this run's env already ran (restart it with --resume)", journal.display());
    }
    let mut record = Recorder::journaled(&spec, journal)?;
    let mut episodes_log = OnlineEpisodes::open(&files.online_episodes, record.returns().len() as u64)?;
    let mut tally = EnvTally::new(n, instance);
    // `local`: this instance's steps so far; `seq`: the run's step number of the next.
    let (mut episode, mut step, mut local) = (record.returns().len() as u64, 0u64, record.len() as u64);
    let started = (Instant::now(), local);
    tally.published = local;
    let zeros = || -> Vec<Action> { spec.agents.iter().map(|ag| zero_action(&ag.action)).collect() };
    let mut last_actions = zeros();
    // Episode e resets with the seed of its number, so a resumed env starts the episode
    // an uninterrupted one would, and a restarted one never replays an earlier episode.
    let reset_seed = |episode: u64| seeds::env_reset(g.seed, instance, episode);
    let mut obs = env.reset(reset_seed(episode));
    let deadline = Duration::from_millis(g.runtime.action_deadline_ms);
    let p = &g.phases;
    let mut interrupted = false;
    while (local as usize) < g.instance_steps(instance) {
        let seq = g.run_step(instance, local);
        // Pacing: the learner catches up with the updates this step is owed (`max_lead`
        // steps ago); in lockstep, also with the weights this step acts with.
        let mut owed = p.updates_owed(seq.saturating_sub(p.max_lead as u64));
        if p.lockstep {
            owed = owed.max(p.lockstep_weights(seq));
        }
        if !ports.wait_for_learner(owed, &mut learner)? {
            interrupted = true;
            break;
        }
        let legal = legal_masks(env.as_ref());
        let state = env.state();
        let sent_ns = ports.send_observations([episode, step, seq], &obs, &legal)?;
        let received =
            ports.receive_actions(seq, Instant::now() + deadline, &spec, &sent_ns, &mut rec, &mut tally)?;
        let mut fallback_agents = 0u32;
        let joint: Vec<Action> = received
            .into_iter()
            .enumerate()
            .map(|(i, act)| {
                act.unwrap_or_else(|| {
                    tally.fallback[i] += 1;
                    fallback_agents |= 1 << i;
                    match g.runtime.fallback {
                        Fallback::Zeros => zero_action(&spec.agents[i].action),
                        Fallback::Last => last_actions[i].clone(),
                    }
                })
            })
            .collect();
        let result = env.step(&joint).with_context(|| format!("env step {seq}"))?;
        let round = Round { episode, step, seq, fallback_agents, instance };
        publish_transition(
            &ports.transitions,
            layout,
            info.run_id,
            &round,
            &obs,
            &joint,
            &result,
            &legal,
            env.as_ref(),
        )?;
        // Journaled after the send: a crash between the two makes the restarted env send
        // this step number again (the learner drops the repeat), never skip one.
        record.push(&obs, &state, &legal, &joint, &result, &legal_masks(env.as_ref()))?;
        tally.published += 1;
        local += 1;
        step += 1;
        last_actions = joint;
        if result.terminated || result.truncated {
            episodes_log.push(episode, seq + 1, step, *record.returns().last().unwrap_or(&0.0))?;
            episode += 1;
            step = 0;
            obs = env.reset(reset_seed(episode));
            last_actions = zeros();
            tally.last_return = *record.returns().last().unwrap_or(&0.0);
        } else {
            obs = result.obs;
        }
        if local.is_multiple_of(50) || step == 0 {
            let status = tally.status(info.run_id, local, episode, false);
            ix(ports.env_status.send_copy(status), "env status")?;
        }
        if local.is_multiple_of(2000) {
            rec.save()?;
        }
    }
    let status = tally.status(info.run_id, local, episode, !interrupted);
    ix(ports.env_status.send_copy(status), "env status")?;
    let seconds = started.0.elapsed().as_secs_f64().max(1e-9);
    tally.steps_per_second = (local - started.1) as f64 / seconds;
    finish(&files, &mut rec, record, tally, interrupted, &info)
}

/// Which decision round a transition closes (of which env instance), and which agents'
/// actions were fallbacks.
struct Round {
    episode: u64,
    step: u64,
    seq: u64,
    fallback_agents: u32,
    instance: usize,
}

/// One finished online episode: a row of `<run>/online_episodes.csv` (of env instance j > 0:
/// `online_episodes_<j>.csv`).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct OnlineEpisode {
    pub episode: u64,
    /// The run's step number after its last step (its last step is `end_step - 1`; with
    /// several env instances the numbers interleave, see `Graph::run_step`).
    pub end_step: u64,
    pub length: u64,
    /// With the actors' exploration noise; sum over steps of the mean reward over agents.
    #[serde(rename = "return")]
    pub return_: f64,
    /// Env steps per second of wall time over the episode.
    pub steps_per_second: f64,
}

/// `<run>/online_episodes.csv`, appended at each episode end (one write per row). A
/// resumed env keeps the rows of the episodes its journal holds.
struct OnlineEpisodes {
    file: std::fs::File,
    started: Instant,
}

impl OnlineEpisodes {
    /// `episodes`: the episodes the instance's journal holds whole (rows of later ones, cut
    /// from the journal, are dropped).
    fn open(path: &Path, episodes: u64) -> Result<Self> {
        let kept: Vec<OnlineEpisode> = if path.exists() {
            csv::Reader::from_path(path)
                .with_context(|| format!("read {}", path.display()))?
                .deserialize::<OnlineEpisode>()
                .filter_map(|r| r.ok())
                .filter(|r| r.episode < episodes)
                .collect()
        } else {
            vec![]
        };
        let mut w = csv::WriterBuilder::new().has_headers(false).from_writer(vec![]);
        w.write_record(["episode", "end_step", "length", "return", "steps_per_second"])?;
        for r in &kept {
            w.serialize(r)?;
        }
        crate::fsutil::atomic_write(path, &w.into_inner().map_err(|e| anyhow::anyhow!("{e}"))?)?;
        let file = std::fs::OpenOptions::new().append(true).open(path)?;
        Ok(OnlineEpisodes { file, started: Instant::now() })
    }

    fn push(&mut self, episode: u64, end_step: u64, length: u64, ret: f64) -> Result<()> {
        use std::io::Write;
        let secs = self.started.elapsed().as_secs_f64().max(1e-9);
        self.started = Instant::now();
        let row = format!("{episode},{end_step},{length},{ret},{}\n", length as f64 / secs);
        self.file.write_all(row.as_bytes()).context("append to online_episodes.csv")
    }
}

/// The rollout journal in a run directory: every online step as published, kept until the
/// run is complete (`rollouts.safetensors` holds the same rows as a dataset).
pub const JOURNAL: &str = "rollouts.journal";

struct EnvTally {
    instance: usize,
    fallback: Vec<u64>,
    stale: u64,
    published: u64,
    last_return: f64,
    /// Over this launch's online steps, set at the end.
    steps_per_second: f64,
}

impl EnvTally {
    fn new(n: usize, instance: usize) -> Self {
        EnvTally {
            instance,
            fallback: vec![0; n],
            stale: 0,
            published: 0,
            last_return: 0.0,
            steps_per_second: 0.0,
        }
    }

    /// `steps`: the instance's own steps so far.
    fn status(&self, run_id: u64, steps: u64, episodes: u64, finished: bool) -> EnvStatus {
        EnvStatus {
            run_id,
            env_steps: steps,
            episodes,
            last_episode_return: self.last_return,
            fallback_actions: self.fallback.iter().sum(),
            stale_actions: self.stale,
            finished: finished as u32,
            instance: self.instance as u32,
        }
    }
}

fn zero_action(space: &ActionSpace) -> Action {
    match space {
        ActionSpace::Continuous { .. } => Action::Continuous(vec![0.0; space.width()]),
        ActionSpace::Discrete { .. } => Action::Discrete(0),
    }
}

fn decode_action(m: &ActionMsg, space: &ActionSpace) -> Result<Action> {
    Ok(match space {
        ActionSpace::Discrete { .. } => {
            if m.discrete < 0 || m.discrete as usize >= space.width() {
                bail!("agent {}: discrete action {} out of range", m.stamp.agent, m.discrete)
            }
            Action::Discrete(m.discrete as usize)
        }
        ActionSpace::Continuous { .. } => {
            let len = m.len as usize;
            if len != space.width() || len > MAX_ACTION {
                bail!("agent {}: action of {len} values, expected {}", m.stamp.agent, space.width())
            }
            Action::Continuous(m.action[..len].iter().map(|&x| x as f64).collect())
        }
    })
}

#[allow(clippy::too_many_arguments)]
fn publish_transition(
    publisher: &Publisher<Ipc, [f32], TransitionHeader>,
    layout: TransitionLayout,
    run_id: u64,
    round: &Round,
    obs: &[Vec<f64>],
    joint: &[Action],
    result: &crate::env::Step,
    legal: &[Option<Vec<bool>>],
    env: &dyn crate::env::MultiAgentEnv,
) -> Result<()> {
    let mut sample = ix(publisher.loan_slice_uninit(layout.len()), "loan transition")?;
    let stamp = Stamp::new(run_id, 0, round.episode, round.step, round.seq);
    *sample.user_header_mut() = TransitionHeader::new(
        stamp,
        layout,
        result.terminated,
        result.truncated,
        round.fallback_agents,
        round.instance,
    );
    let mut sample = sample.write_from_fn(|_| 0.0f32);
    let TransitionLayout { o, a, k, .. } = layout;
    let [s_obs, s_act, s_rew, s_next, s_legal, s_next_legal] = layout.split_mut(sample.payload_mut());
    for (i, oi) in obs.iter().enumerate() {
        for (d, &x) in s_obs[i * o..].iter_mut().zip(oi) {
            *d = x as f32;
        }
        match &joint[i] {
            Action::Continuous(v) => {
                for (d, &x) in s_act[i * a..].iter_mut().zip(v) {
                    *d = x as f32;
                }
            }
            Action::Discrete(c) => s_act[i * a + c] = 1.0,
        }
        s_rew[i] = result.rewards[i] as f32;
        // A terminal transition has no next observation to bootstrap from (zeros, as in
        // the offline batches); a truncated one does.
        if !result.terminated {
            for (d, &x) in s_next[i * o..].iter_mut().zip(&result.obs[i]) {
                *d = x as f32;
            }
        }
        if k > 0 {
            let cur = legal[i].clone().unwrap_or_else(|| vec![true; k]);
            for (d, &x) in s_legal[i * k..].iter_mut().zip(&cur) {
                *d = x as u8 as f32;
            }
            let next =
                if result.terminated { cur } else { env.legal_actions(i).unwrap_or_else(|| vec![true; k]) };
            for (d, &x) in s_next_legal[i * k..].iter_mut().zip(&next) {
                *d = x as u8 as f32;
            }
        }
    }
    ix(sample.send(), "send transition")?;
    Ok(())
}

fn finish(
    files: &EnvFiles,
    rec: &mut RoundLatency,
    record: Recorder,
    tally: EnvTally,
    interrupted: bool,
    info: &RunInfo,
) -> Result<EnvReport> {
    let instance = files.instance;
    rec.save()?;
    let returns = record.returns().to_vec();
    let env_steps = record.len() as u64;
    if !record.is_empty() {
        let g = &info.graph;
        let instance_of = if g.env_instances > 1 {
            format!(", env instance {instance} of {}", g.env_instances)
        } else {
            String::new()
        };
        let ds = record.finish(
            format!("online rollouts of macflow run {:016x} ({}{instance_of})", info.run_id, g.algo),
            g.seed,
            g.agent_obsk,
        )?;
        ds.save(&files.rollouts)?;
    }
    // The journal stays until the run is complete (the supervisor removes it): a resumed
    // run refills its learner's replay from it.
    let report = EnvReport {
        instance,
        env_steps,
        episodes: returns.len() as u64,
        episode_returns: returns,
        fallback_actions: tally.fallback,
        stale_actions: tally.stale,
        transitions_published: tally.published,
        steps_per_second: tally.steps_per_second,
        interrupted,
    };
    crate::fsutil::atomic_write(&files.report, serde_json::to_string_pretty(&report)?.as_bytes())?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_instance_has_its_own_files_and_its_process_name_maps_back() {
        let dir = Path::new("run");
        assert_eq!(EnvFiles::of(dir, 0).journal, dir.join(JOURNAL), "instance 0 keeps the old names");
        assert_eq!(EnvFiles::of(dir, 2).report, dir.join("env_2_report.json"));
        for j in 0..4 {
            assert_eq!(EnvFiles::instance_of_process(&EnvFiles::of(dir, j).process), Some(j));
        }
        for other in ["learner", "actor_1", "env_0", "env_x", "environment"] {
            assert_eq!(EnvFiles::instance_of_process(other), None, "{other}");
        }
    }
}
