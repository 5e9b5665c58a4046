//! Latency histograms (HDR, microsecond resolution) that each process keeps and writes
//! into its run directory, the env's per-second round-trip timeline and the learner's
//! events, and the per-agent profile `macflow profile` builds from them.
//!
//! Every timestamp here is one of [`now_ns`](super::messages::now_ns), the
//! `CLOCK_MONOTONIC` reading message stamps carry, which all processes of a machine share:
//! the env's seconds and the learner's events fall on one time axis.
use crate::fsutil::atomic_write;
use anyhow::{Context, Result};
use hdrhistogram::Histogram;
use hdrhistogram::serialization::{Deserializer, Serializer, V2Serializer};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Named histograms of one process, stored as `<run>/latency/<process>.<name>.hdr`.
pub struct Recorder {
    dir: PathBuf,
    process: String,
    hists: BTreeMap<String, Histogram<u64>>,
}

fn new_hist() -> Histogram<u64> {
    // 1 µs .. 100 s at 3 significant digits.
    Histogram::new_with_bounds(1, 100_000_000, 3).expect("valid histogram bounds")
}

impl Recorder {
    /// Picks up what an earlier incarnation of `process` (before a restart) recorded.
    pub fn open(run_dir: &Path, process: &str) -> Result<Self> {
        let dir = run_dir.join("latency");
        std::fs::create_dir_all(&dir).with_context(|| format!("create {}", dir.display()))?;
        let mut r = Recorder { dir, process: process.to_string(), hists: BTreeMap::new() };
        for (name, h) in load_process(&r.dir, process)? {
            r.hists.insert(name, h);
        }
        Ok(r)
    }

    /// Records `ns` nanoseconds under `name` (rounded to µs, at least 1). Allocates only
    /// the first time a name is seen.
    pub fn record_ns(&mut self, name: &str, ns: u64) {
        let us = (ns / 1000).max(1);
        match self.hists.get_mut(name) {
            Some(h) => h.saturating_record(us),
            None => self.hists.entry(name.to_string()).or_insert_with(new_hist).saturating_record(us),
        }
    }

    /// Writes every histogram atomically.
    pub fn save(&self) -> Result<()> {
        for (name, h) in &self.hists {
            let mut bytes = Vec::new();
            V2Serializer::new()
                .serialize(h, &mut bytes)
                .map_err(|e| anyhow::anyhow!("serialize {name}: {e:?}"))?;
            atomic_write(&self.dir.join(format!("{}.{name}.hdr", self.process)), &bytes)?;
        }
        Ok(())
    }
}

fn load_process(dir: &Path, process: &str) -> Result<Vec<(String, Histogram<u64>)>> {
    let mut out = vec![];
    for (p, n, h) in load_dir(dir)? {
        if p == process {
            out.push((n, h));
        }
    }
    Ok(out)
}

/// Every `(process, name, histogram)` under `dir`.
fn load_dir(dir: &Path) -> Result<Vec<(String, String, Histogram<u64>)>> {
    let mut out = vec![];
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(out) };
    for e in entries {
        let path = e?.path();
        let Some(file) = path.file_name().and_then(|f| f.to_str()) else { continue };
        let Some(stem) = file.strip_suffix(".hdr") else { continue };
        let Some((process, name)) = stem.split_once('.') else { continue };
        let bytes = std::fs::read(&path).with_context(|| format!("read {}", path.display()))?;
        let h: Histogram<u64> = Deserializer::new()
            .deserialize(&mut bytes.as_slice())
            .map_err(|e| anyhow::anyhow!("{}: not an HDR histogram: {e:?}", path.display()))?;
        out.push((process.to_string(), name.to_string(), h));
    }
    Ok(out)
}

/// Percentiles and mean of one histogram, in microseconds.
#[derive(Clone, Debug, Default, Serialize, serde::Deserialize)]
pub struct Summary {
    pub count: u64,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    #[serde(default)]
    pub mean_us: f64,
}

impl Summary {
    pub fn of(h: &Histogram<u64>) -> Self {
        Summary {
            count: h.len(),
            p50_us: h.value_at_quantile(0.5) as f64,
            p90_us: h.value_at_quantile(0.9) as f64,
            p99_us: h.value_at_quantile(0.99) as f64,
            max_us: h.max() as f64,
            mean_us: if h.is_empty() { 0.0 } else { h.mean() },
        }
    }
}

const NS_PER_S: u64 = 1_000_000_000;

/// The env's round trips (every agent's) per second of the monotonic clock,
/// `<run>/latency/env.timeline.json`. Each finished second is kept as its summary; the
/// second in progress as a histogram, which a restarted env takes back and goes on
/// filling.
pub struct Timeline {
    path: PathBuf,
    seconds: Vec<SecondSummary>,
    /// The second in progress and its round trips (µs).
    open: Option<u64>,
    hist: Histogram<u64>,
}

/// The round trips of one second of the monotonic clock (`second` = `now_ns / 1e9`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SecondSummary {
    pub second: u64,
    pub count: u64,
    pub mean_us: f64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl SecondSummary {
    fn of(second: u64, h: &Histogram<u64>) -> Self {
        let s = Summary::of(h);
        SecondSummary {
            second,
            count: s.count,
            mean_us: s.mean_us,
            p50_us: s.p50_us,
            p99_us: s.p99_us,
            max_us: s.max_us,
        }
    }
}

#[derive(Default, Serialize, Deserialize)]
struct TimelineFile {
    clock: String,
    seconds: Vec<SecondSummary>,
    /// The second in progress at the save: its number and its histogram (V2 encoding).
    open: Option<(u64, Vec<u8>)>,
}

const CLOCK: &str = "CLOCK_MONOTONIC";
/// The env's timeline, under `<run>/latency/`.
pub const TIMELINE_FILE: &str = "env.timeline.json";
/// The learner's events, under `<run>/latency/`.
pub const EVENTS_FILE: &str = "learner.events.json";

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Option<T>> {
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))?;
    Ok(Some(serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?))
}

impl Timeline {
    /// Continues what an earlier env of the run (before a restart) recorded.
    pub fn open(run_dir: &Path) -> Result<Self> {
        Self::open_file(run_dir.join("latency").join(TIMELINE_FILE))
    }

    /// The timeline of env process `process` (`env` is [`TIMELINE_FILE`]; another env
    /// instance `env_<j>` keeps `env_<j>.timeline.json` beside it).
    pub fn open_for(run_dir: &Path, process: &str) -> Result<Self> {
        Self::open_file(run_dir.join("latency").join(format!("{process}.timeline.json")))
    }

    fn open_file(path: PathBuf) -> Result<Self> {
        let file: TimelineFile = read_json(&path)?.unwrap_or_default();
        let (open, hist) = match file.open {
            Some((second, bytes)) => {
                let h: Histogram<u64> = Deserializer::new()
                    .deserialize(&mut bytes.as_slice())
                    .map_err(|e| anyhow::anyhow!("{}: open second: {e:?}", path.display()))?;
                (Some(second), h)
            }
            None => (None, new_hist()),
        };
        Ok(Timeline { path, seconds: file.seconds, open, hist })
    }

    /// Records a round trip of `ns` nanoseconds that ended at `t_ns` ([`now_ns`]). Once a
    /// second has passed, the finished second's summary is appended (one push a second).
    ///
    /// [`now_ns`]: super::messages::now_ns
    pub fn record_ns(&mut self, t_ns: u64, ns: u64) {
        let second = t_ns / NS_PER_S;
        if self.open != Some(second) {
            self.close();
            self.open = Some(second);
        }
        self.hist.saturating_record((ns / 1000).max(1));
    }

    fn close(&mut self) {
        if let Some(second) = self.open.take()
            && !self.hist.is_empty()
        {
            self.seconds.push(SecondSummary::of(second, &self.hist));
        }
        self.hist.reset();
    }

    /// Every second recorded, in order, the one in progress last.
    pub fn seconds(&self) -> Vec<SecondSummary> {
        let mut out = self.seconds.clone();
        if let Some(second) = self.open
            && !self.hist.is_empty()
        {
            out.push(SecondSummary::of(second, &self.hist));
        }
        out
    }

    /// Writes the timeline atomically (the second in progress whole).
    pub fn save(&self) -> Result<()> {
        let open = match self.open {
            Some(second) if !self.hist.is_empty() => {
                let mut bytes = Vec::new();
                V2Serializer::new()
                    .serialize(&self.hist, &mut bytes)
                    .map_err(|e| anyhow::anyhow!("serialize the open second: {e:?}"))?;
                Some((second, bytes))
            }
            _ => None,
        };
        let file = TimelineFile { clock: CLOCK.into(), seconds: self.seconds.clone(), open };
        atomic_write(&self.path, serde_json::to_string(&file)?.as_bytes())
    }
}

/// Updates made in one second of the monotonic clock.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UpdateSecond {
    pub second: u64,
    pub updates: u64,
}

/// The learner's online events on the monotonic clock, `<run>/latency/learner.events.json`:
/// when it published weights, how many updates it made each second, when it began each
/// checkpoint and when it evaluated. A restarted learner continues the file.
pub struct LearnerEvents {
    path: PathBuf,
    file: EventsFile,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct EventsFile {
    clock: String,
    /// [`now_ns`](super::messages::now_ns) when each weights version was out.
    weights_publishes_ns: Vec<u64>,
    updates_per_second: Vec<UpdateSecond>,
    #[serde(default)]
    checkpoints_ns: Vec<u64>,
    /// `(start, end)` of each evaluation.
    #[serde(default)]
    evaluations_ns: Vec<(u64, u64)>,
}

impl LearnerEvents {
    /// Continues what an earlier learner of the run (before a restart) recorded.
    pub fn open(run_dir: &Path) -> Result<Self> {
        let path = run_dir.join("latency").join(EVENTS_FILE);
        let file = EventsFile { clock: CLOCK.into(), ..read_json(&path)?.unwrap_or_default() };
        Ok(LearnerEvents { path, file })
    }

    /// A weights version published at `t_ns`.
    pub fn publish(&mut self, t_ns: u64) {
        self.file.weights_publishes_ns.push(t_ns);
    }

    /// A checkpoint begun at `t_ns`.
    pub fn checkpoint(&mut self, t_ns: u64) {
        self.file.checkpoints_ns.push(t_ns);
    }

    /// An evaluation from `start_ns` to `end_ns`.
    pub fn evaluation(&mut self, start_ns: u64, end_ns: u64) {
        self.file.evaluations_ns.push((start_ns, end_ns));
    }

    /// An update finished at `t_ns` (one push a second).
    pub fn update(&mut self, t_ns: u64) {
        let second = t_ns / NS_PER_S;
        match self.file.updates_per_second.last_mut() {
            Some(u) if u.second == second => u.updates += 1,
            _ => self.file.updates_per_second.push(UpdateSecond { second, updates: 1 }),
        }
    }

    /// Writes the events atomically.
    pub fn save(&self) -> Result<()> {
        atomic_write(&self.path, serde_json::to_string(&self.file)?.as_bytes())
    }
}

/// One agent's figures: its decision round trip as the env sees it (observation
/// published → action received) at the top level, every component under its name, and
/// the mean round trip split into its parts.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct AgentProfile {
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    pub decisions: u64,
    pub parts: BTreeMap<String, Summary>,
    #[serde(default)]
    pub breakdown: Breakdown,
}

/// One agent's mean round trip split into its parts, in µs. Means add up where
/// percentiles do not: `waiting_us` is what is left of the mean round trip once the mean
/// inference, observation hop and action hop are taken out (at least 0): the actor
/// waiting for the weights a lockstep step is due, building the action message, and the
/// decisions one process counted and another did not.
#[derive(Clone, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct Breakdown {
    pub round_trip_us: f64,
    pub inference_us: f64,
    pub observation_hop_us: f64,
    pub action_hop_us: f64,
    pub waiting_us: f64,
}

impl Breakdown {
    pub fn of_means(
        round_trip_us: f64,
        inference_us: f64,
        observation_hop_us: f64,
        action_hop_us: f64,
    ) -> Self {
        Breakdown {
            round_trip_us,
            inference_us,
            observation_hop_us,
            action_hop_us,
            waiting_us: (round_trip_us - inference_us - observation_hop_us - action_hop_us).max(0.0),
        }
    }
}

/// The run over time, in seconds from `origin_second`, the whole second of the monotonic
/// clock in which the run's first recorded event (round trip, weights publish or update)
/// fell. Empty for a run whose processes kept no timeline.
#[derive(Clone, Debug, Default, Serialize, serde::Deserialize)]
pub struct RunTimeline {
    pub origin_second: u64,
    /// Per second: every agent's round trips that ended in it.
    pub round_trip: Vec<TimelineSecond>,
    /// When each weights version was out.
    pub weights_publishes_s: Vec<f64>,
    /// The learner's online updates per second.
    pub updates_per_second: Vec<TimelineUpdates>,
    /// When the learner began each online checkpoint.
    #[serde(default)]
    pub checkpoints_s: Vec<f64>,
    /// `(start, end)` of each online evaluation.
    #[serde(default)]
    pub evaluations_s: Vec<(f64, f64)>,
}

/// The round trips that ended in `[t_s, t_s + 1)`, in µs.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct TimelineSecond {
    pub t_s: f64,
    pub count: u64,
    pub mean_us: f64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

/// The updates the learner finished in `[t_s, t_s + 1)`.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct TimelineUpdates {
    pub t_s: f64,
    pub updates: u64,
}

impl RunTimeline {
    /// The timeline of the env's seconds and the learner's events, on one axis.
    fn of(seconds: &[SecondSummary], events: &EventsFile) -> Self {
        let instants = || {
            let e = events;
            e.weights_publishes_ns
                .iter()
                .chain(&e.checkpoints_ns)
                .chain(e.evaluations_ns.iter().map(|x| &x.0))
        };
        let origin = seconds
            .iter()
            .map(|s| s.second)
            .chain(instants().map(|&t| t / NS_PER_S))
            .chain(events.updates_per_second.iter().map(|u| u.second))
            .min()
            .unwrap_or(0);
        let t = |second: u64| second.saturating_sub(origin) as f64;
        let at = |ns: u64| ns.saturating_sub(origin * NS_PER_S) as f64 / NS_PER_S as f64;
        RunTimeline {
            origin_second: origin,
            round_trip: seconds
                .iter()
                .map(|s| TimelineSecond {
                    t_s: t(s.second),
                    count: s.count,
                    mean_us: s.mean_us,
                    p50_us: s.p50_us,
                    p99_us: s.p99_us,
                    max_us: s.max_us,
                })
                .collect(),
            weights_publishes_s: events.weights_publishes_ns.iter().map(|&ns| at(ns)).collect(),
            updates_per_second: events
                .updates_per_second
                .iter()
                .map(|u| TimelineUpdates { t_s: t(u.second), updates: u.updates })
                .collect(),
            checkpoints_s: events.checkpoints_ns.iter().map(|&ns| at(ns)).collect(),
            evaluations_s: events.evaluations_ns.iter().map(|&(a, b)| (at(a), at(b))).collect(),
        }
    }

    /// The timeline of the run whose latency folder is `dir`.
    fn load(dir: &Path) -> Result<Self> {
        let seconds = Timeline::open_file(dir.join(TIMELINE_FILE))?.seconds();
        let events: EventsFile = read_json(&dir.join(EVENTS_FILE))?.unwrap_or_default();
        Ok(RunTimeline::of(&seconds, &events))
    }
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct Profile {
    pub latency: BTreeMap<String, AgentProfile>,
    /// Learner histograms (update time, weights publish time).
    pub learner: BTreeMap<String, Summary>,
    /// A host of a multi-host graph: the cross-host round trips its bridge measured
    /// (`rows_round_trip` on the sim host, `weights_round_trip` on the learner host).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub bridge: BTreeMap<String, Summary>,
    /// Per env instance that has reported: its online steps and their rate.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub env_throughput: Vec<EnvThroughput>,
    /// Env instance 0's round trips over time, with the learner's events.
    pub timeline: RunTimeline,
}

/// One env instance's online steps (from its `env_report.json`).
#[derive(Clone, Debug, Default, Serialize, serde::Deserialize)]
pub struct EnvThroughput {
    pub instance: usize,
    pub env_steps: u64,
    pub episodes: u64,
    /// Over the process's last launch (a restarted env counts from its restart).
    pub steps_per_second: f64,
}

/// Whether any process of run `run_dir` has written a histogram (none has before the
/// online phase: a run stopped in its offline phase has no profile).
pub fn has_histograms(run_dir: &Path) -> bool {
    load_dir(&run_dir.join("latency")).is_ok_and(|h| !h.is_empty())
}

/// Builds the profile of run `run_dir` from its histograms and timelines. Names follow
/// `<process>.<measure>`: the env writes `env.agent_<i>_round_trip`,
/// `env.agent_<i>_ipc` (round trip minus inference), `env.agent_<i>_action_hop`; actor i
/// writes `actor_<i>.inference` and `actor_<i>.observation_hop`.
pub fn profile(run_dir: &Path) -> Result<Profile> {
    let dir = run_dir.join("latency");
    let all = load_dir(&dir)?;
    anyhow::ensure!(!all.is_empty(), "{}: no latency histograms (is this a run directory?)", dir.display());
    let mut latency: BTreeMap<String, AgentProfile> = BTreeMap::new();
    let mut learner = BTreeMap::new();
    let mut bridge = BTreeMap::new();
    // Per agent and measure; the env instances' histograms (`env`, `env_1`, ...) of an
    // agent are added up: its actor serves them all.
    let mut hists: BTreeMap<String, BTreeMap<String, Histogram<u64>>> = BTreeMap::new();
    let mut add = |agent: String, measure: String, h: Histogram<u64>| {
        let slot = hists.entry(agent).or_default();
        match slot.get_mut(&measure) {
            Some(sum) => sum.add(&h).expect("histograms of one range"),
            None => {
                slot.insert(measure, h);
            }
        }
    };
    for (process, name, h) in all {
        if process == "learner" {
            learner.insert(name, Summary::of(&h));
        } else if process == "bridge" {
            bridge.insert(name, Summary::of(&h));
        } else if super::env_node::EnvFiles::instance_of_process(&process).is_some() {
            if let Some(rest) = name.strip_prefix("agent_")
                && let Some((i, measure)) = rest.split_once('_')
            {
                add(format!("agent_{i}"), measure.to_string(), h);
            }
        } else if let Some(i) = process.strip_prefix("actor_") {
            add(format!("agent_{i}"), name, h);
        }
    }
    let parts =
        hists.into_iter().map(|(a, m)| (a, m.iter().map(|(k, h)| (k.clone(), Summary::of(h))).collect()));
    for (agent, p) in parts {
        let p: BTreeMap<String, Summary> = p;
        let s = p.get("round_trip").cloned().unwrap_or_default();
        let mean = |n: &str| p.get(n).map_or(0.0, |x| x.mean_us);
        let breakdown =
            Breakdown::of_means(s.mean_us, mean("inference"), mean("observation_hop"), mean("action_hop"));
        latency.insert(
            agent,
            AgentProfile {
                p50_us: s.p50_us,
                p90_us: s.p90_us,
                p99_us: s.p99_us,
                max_us: s.max_us,
                decisions: s.count,
                parts: p,
                breakdown,
            },
        );
    }
    let instances = super::graph::RunInfo::load(run_dir).map_or(1, |i| i.graph.env_instances);
    let env_throughput = (0..instances)
        .filter_map(|j| {
            let f = super::env_node::EnvFiles::of(run_dir, j);
            let text = std::fs::read_to_string(&f.report).ok()?;
            let v: serde_json::Value = serde_json::from_str(&text).ok()?;
            Some(EnvThroughput {
                instance: j,
                env_steps: v.get("env_steps")?.as_u64()?,
                episodes: v.get("episodes")?.as_u64()?,
                steps_per_second: v.get("steps_per_second").and_then(|x| x.as_f64()).unwrap_or(f64::NAN),
            })
        })
        .collect();
    Ok(Profile { latency, learner, bridge, env_throughput, timeline: RunTimeline::load(&dir)? })
}

/// The table `macflow profile` and `macflow run` print.
pub fn table(p: &Profile) -> String {
    // A learner-only host of a multi-host graph has no decision loop to tabulate.
    let mut s = if p.latency.is_empty() && !p.bridge.is_empty() {
        String::new()
    } else {
        format!(
            "{:<9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>11} {:>9}\n",
            "agent", "decisions", "p50 µs", "p90 µs", "p99 µs", "max µs", "infer p50", "ipc p50"
        )
    };
    for (agent, a) in &p.latency {
        let part = |n: &str| a.parts.get(n).map_or(f64::NAN, |x| x.p50_us);
        s += &format!(
            "{agent:<9} {:>9} {:>9.0} {:>9.0} {:>9.0} {:>9.0} {:>11.0} {:>9.0}\n",
            a.decisions,
            a.p50_us,
            a.p90_us,
            a.p99_us,
            a.max_us,
            part("inference"),
            part("ipc")
        );
    }
    for (name, l) in &p.learner {
        s += &format!("learner {name}: p50 {:.0} µs, p99 {:.0} µs, n = {}\n", l.p50_us, l.p99_us, l.count);
    }
    for (name, l) in &p.bridge {
        s += &format!("cross-host {name}: p50 {:.0} µs, p99 {:.0} µs, n = {}\n", l.p50_us, l.p99_us, l.count);
    }
    for e in &p.env_throughput {
        s += &format!(
            "env instance {}: {} steps, {} episodes, {:.0} steps/s\n",
            e.instance, e.env_steps, e.episodes, e.steps_per_second
        );
    }
    let t = &p.timeline;
    if let Some(w) = t.round_trip.iter().max_by(|a, b| a.p99_us.total_cmp(&b.p99_us)) {
        let within = |x: f64| x >= w.t_s && x < w.t_s + 1.0;
        let publishes = t.weights_publishes_s.iter().filter(|&&x| within(x)).count();
        let checkpoints = t.checkpoints_s.iter().filter(|&&x| within(x)).count();
        let evaluating = t.evaluations_s.iter().any(|&(a, b)| a < w.t_s + 1.0 && b >= w.t_s);
        let updates = t.updates_per_second.iter().find(|u| u.t_s == w.t_s).map_or(0, |u| u.updates);
        s += &format!(
            "slowest second: t = {:.0} s of {:.0}, round trip p99 {:.0} µs over {} decisions; \
             the learner made {updates} updates, {publishes} weights publishes and {checkpoints} \
             checkpoints in it{}\n",
            w.t_s,
            t.round_trip.last().map_or(0.0, |l| l.t_s + 1.0),
            w.p99_us,
            w.count,
            if evaluating { ", and evaluated" } else { "" }
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_survive_a_restart_and_profile_per_agent() {
        let dir = tempfile::tempdir().unwrap();
        let mut env = Recorder::open(dir.path(), "env").unwrap();
        for us in [10u64, 20, 30, 40, 1000] {
            env.record_ns("agent_0_round_trip", us * 1000);
        }
        env.save().unwrap();
        // A restarted actor continues its predecessor's histogram.
        let mut a = Recorder::open(dir.path(), "actor_0").unwrap();
        a.record_ns("inference", 5_000);
        a.save().unwrap();
        let mut a = Recorder::open(dir.path(), "actor_0").unwrap();
        a.record_ns("inference", 7_000);
        a.save().unwrap();
        let p = profile(dir.path()).unwrap();
        let a0 = &p.latency["agent_0"];
        assert_eq!(a0.decisions, 5);
        assert_eq!(a0.p50_us, 30.0);
        assert!((a0.max_us - 1000.0).abs() <= 1.0);
        assert_eq!(a0.parts["inference"].count, 2);
        assert!(table(&p).contains("agent_0"));
    }

    fn us(x: u64) -> u64 {
        x * 1000
    }

    #[test]
    fn breakdown_is_made_of_means_and_waiting_is_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        let mut env = Recorder::open(dir.path(), "env").unwrap();
        // Round trips of 90 and 110 µs (mean 100; percentiles would not add up).
        env.record_ns("agent_0_round_trip", us(90));
        env.record_ns("agent_0_round_trip", us(110));
        env.record_ns("agent_0_action_hop", us(25));
        env.record_ns("agent_0_action_hop", us(35));
        env.save().unwrap();
        let mut actor = Recorder::open(dir.path(), "actor_0").unwrap();
        actor.record_ns("inference", us(10));
        actor.record_ns("observation_hop", us(20));
        actor.save().unwrap();
        let p = profile(dir.path()).unwrap();
        let b = &p.latency["agent_0"].breakdown;
        assert_eq!(
            *b,
            Breakdown {
                round_trip_us: 100.0,
                inference_us: 10.0,
                observation_hop_us: 20.0,
                action_hop_us: 30.0,
                waiting_us: 40.0
            }
        );
        assert_eq!(p.latency["agent_0"].parts["inference"].mean_us, 10.0);
        // Parts that add up to more than the round trip (they count other decisions)
        // leave no negative wait.
        assert_eq!(Breakdown::of_means(50.0, 10.0, 20.0, 30.0).waiting_us, 0.0);
        // No timeline files: an empty timeline, and the table says nothing of one.
        assert!(p.timeline.round_trip.is_empty() && !table(&p).contains("slowest second"));
    }

    #[test]
    fn timeline_buckets_round_trips_per_second_with_the_learners_events() {
        let dir = tempfile::tempdir().unwrap();
        let s = 1_000_000_000u64;
        let mut t = Timeline::open(dir.path()).unwrap();
        t.record_ns(5 * s + s / 10, us(100));
        t.record_ns(5 * s + 9 * s / 10, us(300));
        t.record_ns(6 * s + s / 5, us(50));
        t.record_ns(8 * s, us(70));
        let got: Vec<(u64, u64, f64, f64)> =
            t.seconds().iter().map(|x| (x.second, x.count, x.p50_us, x.max_us)).collect();
        assert_eq!(got, [(5, 2, 100.0, 300.0), (6, 1, 50.0, 50.0), (8, 1, 70.0, 70.0)]);
        t.save().unwrap();
        let mut l = LearnerEvents::open(dir.path()).unwrap();
        l.update(5 * s + s / 5);
        l.update(5 * s + s / 2);
        l.publish(5 * s + s / 2);
        l.checkpoint(5 * s + 3 * s / 4);
        l.update(7 * s);
        l.evaluation(7 * s + s / 2, 9 * s);
        l.save().unwrap();
        let mut env = Recorder::open(dir.path(), "env").unwrap();
        env.record_ns("agent_0_round_trip", us(100));
        env.save().unwrap();

        let p = profile(dir.path()).unwrap();
        let tl = &p.timeline;
        assert_eq!(tl.origin_second, 5);
        let rt: Vec<(f64, u64, f64)> = tl.round_trip.iter().map(|x| (x.t_s, x.count, x.p99_us)).collect();
        assert_eq!(rt, [(0.0, 2, 300.0), (1.0, 1, 50.0), (3.0, 1, 70.0)]);
        assert_eq!(tl.weights_publishes_s, [0.5]);
        let ups: Vec<(f64, u64)> = tl.updates_per_second.iter().map(|u| (u.t_s, u.updates)).collect();
        assert_eq!(ups, [(0.0, 2), (2.0, 1)]);
        let text = table(&p);
        assert!(text.contains("slowest second: t = 0 s of 4"), "{text}");
        assert!(text.contains("2 updates, 1 weights publishes and 1 checkpoints in it\n"), "{text}");
        assert_eq!(tl.checkpoints_s, [0.75]);
        assert_eq!(tl.evaluations_s, [(2.5, 4.0)]);
        let json = serde_json::to_value(&p).unwrap();
        assert_eq!(json["timeline"]["round_trip"][0]["p50_us"], 100.0);
        assert_eq!(json["latency"]["agent_0"]["breakdown"]["round_trip_us"], 100.0);
    }

    #[test]
    fn a_restarted_process_continues_the_timeline_and_the_events() {
        let dir = tempfile::tempdir().unwrap();
        let s = 1_000_000_000u64;
        let mut t = Timeline::open(dir.path()).unwrap();
        t.record_ns(5 * s, us(10));
        t.record_ns(6 * s, us(100));
        t.save().unwrap();
        // Recorded after the last save: lost with the crashed process.
        t.record_ns(6 * s + 1, us(9000));
        drop(t);
        // The restarted env goes on filling the second in progress, whole.
        let mut t = Timeline::open(dir.path()).unwrap();
        t.record_ns(6 * s + s / 2, us(300));
        t.record_ns(7 * s, us(20));
        t.save().unwrap();
        let got: Vec<(u64, u64, f64)> = Timeline::open(dir.path())
            .unwrap()
            .seconds()
            .iter()
            .map(|x| (x.second, x.count, x.max_us))
            .collect();
        assert_eq!(got, [(5, 1, 10.0), (6, 2, 300.0), (7, 1, 20.0)]);

        let mut l = LearnerEvents::open(dir.path()).unwrap();
        l.update(5 * s);
        l.publish(5 * s + 1);
        l.save().unwrap();
        let mut l = LearnerEvents::open(dir.path()).unwrap();
        l.update(5 * s + s / 2);
        l.publish(6 * s);
        l.save().unwrap();
        let l = LearnerEvents::open(dir.path()).unwrap();
        assert_eq!(l.file.weights_publishes_ns, [5 * s + 1, 6 * s]);
        assert_eq!(l.file.updates_per_second, [UpdateSecond { second: 5, updates: 2 }]);
    }
}
