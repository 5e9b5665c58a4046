//! Latency histograms (HDR, microsecond resolution) that each process keeps and writes
//! into its run directory, and the per-agent profile `macflow profile` builds from them.
use crate::fsutil::atomic_write;
use anyhow::{Context, Result};
use hdrhistogram::Histogram;
use hdrhistogram::serialization::{Deserializer, Serializer, V2Serializer};
use serde::Serialize;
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

    /// Records `ns` nanoseconds under `name` (rounded to µs, at least 1).
    pub fn record_ns(&mut self, name: &str, ns: u64) {
        let h = self.hists.entry(name.to_string()).or_insert_with(new_hist);
        h.saturating_record((ns / 1000).max(1));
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

/// Percentiles of one histogram, in microseconds.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct Summary {
    pub count: u64,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl Summary {
    pub fn of(h: &Histogram<u64>) -> Self {
        Summary {
            count: h.len(),
            p50_us: h.value_at_quantile(0.5) as f64,
            p90_us: h.value_at_quantile(0.9) as f64,
            p99_us: h.value_at_quantile(0.99) as f64,
            max_us: h.max() as f64,
        }
    }
}

/// One agent's figures: its decision round trip as the env sees it (observation
/// published → action received) at the top level, and every component under its name.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct AgentProfile {
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    pub decisions: u64,
    pub parts: BTreeMap<String, Summary>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Profile {
    pub latency: BTreeMap<String, AgentProfile>,
    /// Learner histograms (update time, weights publish time).
    pub learner: BTreeMap<String, Summary>,
}

/// Builds the profile of run `run_dir` from its histograms. Names follow
/// `<process>.<measure>`: the env writes `env.agent_<i>_round_trip`,
/// `env.agent_<i>_ipc` (round trip minus inference), `env.agent_<i>_action_hop`; actor i
/// writes `actor_<i>.inference` and `actor_<i>.observation_hop`.
pub fn profile(run_dir: &Path) -> Result<Profile> {
    let dir = run_dir.join("latency");
    let all = load_dir(&dir)?;
    anyhow::ensure!(!all.is_empty(), "{}: no latency histograms (is this a run directory?)", dir.display());
    let mut latency: BTreeMap<String, AgentProfile> = BTreeMap::new();
    let mut learner = BTreeMap::new();
    let mut parts: BTreeMap<String, BTreeMap<String, Summary>> = BTreeMap::new();
    let mut round_trip: BTreeMap<String, Histogram<u64>> = BTreeMap::new();
    for (process, name, h) in all {
        if process == "learner" {
            learner.insert(name, Summary::of(&h));
        } else if process == "env" {
            if let Some(rest) = name.strip_prefix("agent_")
                && let Some((i, measure)) = rest.split_once('_')
            {
                let agent = format!("agent_{i}");
                if measure == "round_trip" {
                    round_trip.insert(agent.clone(), h.clone());
                }
                parts.entry(agent).or_default().insert(measure.to_string(), Summary::of(&h));
            }
        } else if let Some(i) = process.strip_prefix("actor_") {
            parts.entry(format!("agent_{i}")).or_default().insert(name, Summary::of(&h));
        }
    }
    for (agent, p) in parts {
        let s = round_trip.get(&agent).map(Summary::of).unwrap_or(Summary {
            count: 0,
            p50_us: 0.0,
            p90_us: 0.0,
            p99_us: 0.0,
            max_us: 0.0,
        });
        latency.insert(
            agent,
            AgentProfile {
                p50_us: s.p50_us,
                p90_us: s.p90_us,
                p99_us: s.p99_us,
                max_us: s.max_us,
                decisions: s.count,
                parts: p,
            },
        );
    }
    Ok(Profile { latency, learner })
}

/// The table `macflow profile` and `macflow run` print.
pub fn table(p: &Profile) -> String {
    let mut s = format!(
        "{:<9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>11} {:>9}\n",
        "agent", "decisions", "p50 µs", "p90 µs", "p99 µs", "max µs", "infer p50", "ipc p50"
    );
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
}
