//! A process graph: the TOML file in `configs/` that says what one run launches and how
//! long each phase lasts. Unknown keys are an error naming the key and the file;
//! everything that can be checked before a process starts is checked by
//! [`Graph::validate`].
use super::wait::WaitStrategy;
use crate::algo;
use crate::data::Dataset;
use crate::env::{EnvOptions, EnvSpec, make_env};
use anyhow::{Context, Result, bail, ensure};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Most env instances a graph may run (`env_instances`).
pub const MAX_ENV_INSTANCES: usize = 32;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Graph {
    pub name: String,
    /// Environment id (`macflow env list`); the number of agents follows from it.
    pub env: String,
    /// Env processes the online phase runs side by side (each with its own episodes,
    /// seeds and rollout journal); each actor serves all of them in one batched forward
    /// pass per round. They share the online steps: instance j steps the run's step
    /// numbers j, j + k, j + 2k, ... (see [`Graph::run_step`]).
    #[serde(default = "one")]
    pub env_instances: usize,
    #[serde(default = "one")]
    pub agent_obsk: usize,
    /// Algorithm name (`macflow train --help`); it must deploy as one forward pass per agent.
    pub algo: String,
    /// Fields of the algorithm's config to override, e.g. `hidden = [64, 64]`.
    #[serde(default)]
    pub algo_config: toml::Table,
    #[serde(default = "flex")]
    pub device: String,
    #[serde(default)]
    pub seed: u64,
    /// Base output directory; each run writes `<out>/<run id>/`.
    pub out: PathBuf,
    #[serde(default)]
    pub dataset: Option<DatasetSource>,
    pub phases: Phases,
    #[serde(default)]
    pub runtime: RuntimeOptions,
    /// Where the processes run when they span machines (empty: all on this one, with
    /// `macflow run`). Each host is started with `macflow host <graph> --name <host>`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hosts: Vec<HostSpec>,
}

/// One machine of a graph that spans several: the processes it runs and its zenoh
/// endpoints. Within a host the processes talk over iceoryx2 as on one machine; the
/// services between hosts go through each host's bridge (`runtime::bridge`).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostSpec {
    /// Lower-case letters, digits, `-` and `_`; it names the host's run directory and
    /// its share of the shared-memory namespace.
    pub name: String,
    /// `"learner"`, `"env"`, `"actors"`: the env and the actors share a host (their
    /// decision loop stays on shared memory).
    pub processes: Vec<Placed>,
    /// zenoh endpoints this host's bridge listens on (`tcp/<address>:<port>`); nothing
    /// else listens.
    #[serde(default)]
    pub listen: Vec<String>,
    /// zenoh endpoints of the other hosts that this host's bridge connects to.
    #[serde(default)]
    pub connect: Vec<String>,
}

/// The processes a host can run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Placed {
    Learner,
    Env,
    Actors,
}

/// Which side of the cross-host link a host is on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// Runs the learner: receives transitions, sends weights.
    Learner,
    /// Runs the env and the actors: sends transitions, receives weights.
    Sim,
}

/// The offline dataset, and how to make it when the file is absent.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSource {
    pub path: PathBuf,
    #[serde(default)]
    pub collect: Option<CollectSpec>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectSpec {
    pub policy: String,
    pub episodes: usize,
    #[serde(default)]
    pub seed: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phases {
    /// Updates on the dataset before the env starts (0: online from scratch).
    pub offline_steps: usize,
    /// Env steps of online fine-tuning.
    pub online_steps: usize,
    #[serde(default = "batch")]
    pub batch_size: usize,
    /// Learner updates per env step online (update-to-data ratio).
    #[serde(default = "one_f")]
    pub updates_per_step: f64,
    /// Env steps before the first online update.
    #[serde(default)]
    pub learning_starts: usize,
    /// How many env steps the env may run ahead of the updates it is owed.
    #[serde(default = "lead")]
    pub max_lead: usize,
    /// Publish weights to the actors every this many updates.
    #[serde(default = "publish")]
    pub publish_every: usize,
    /// Episodes of each evaluation (before and after online fine-tuning, and every
    /// `eval_every` updates).
    #[serde(default = "eval_eps")]
    pub eval_episodes: usize,
    /// Evaluate every this many updates (counted over both phases; 0: only before and
    /// after online fine-tuning). Each evaluation is a row of `<run>/evals.csv` and keeps
    /// the networks in `<run>/policies/` (the policy pool datasets are drawn from).
    #[serde(default)]
    pub eval_every: usize,
    /// Checkpoint (atomically) every this many updates.
    #[serde(default = "ckpt")]
    pub checkpoint_every: usize,
    /// Log the algorithm's statistics (losses, Q means) every this many updates, counted
    /// over both phases, as rows of `<run>/metrics.csv` (0: none).
    #[serde(default = "log")]
    pub log_every: usize,
    #[serde(default = "capacity")]
    pub replay_capacity: usize,
    /// Share of each online batch drawn from the offline dataset.
    #[serde(default)]
    pub offline_fraction: f64,
    /// Makes the online phase repeatable for a seed: the learner takes the env's
    /// transitions one at a time, each followed by the updates it is owed, and the actors
    /// act at env step `s` with the weights of update [`Phases::lockstep_weights`]`(s)`
    /// (the env waits for the learner to publish them). Otherwise the learner takes
    /// whatever has arrived and the actors the newest weights, so the data each update
    /// sees depends on the processes' timing. Slower (the env and the learner overlap only
    /// between publishes), and repeatable only in a run without restarts.
    #[serde(default)]
    pub lockstep: bool,
}

impl Phases {
    /// Online updates owed once `transitions` env steps have arrived: `updates_per_step`
    /// per step after `learning_starts`, rounded up (so 0.5 gives the first update at the
    /// first step, the second at the third).
    pub fn updates_owed(&self, transitions: u64) -> u64 {
        let steps = (transitions as f64 - self.learning_starts as f64).max(0.0);
        (steps * self.updates_per_step).ceil() as u64
    }

    /// Lockstep: the update count of the weights that act at env step `seq` (0-based),
    /// the last publish at or before the updates owed to the `seq` steps before it. The
    /// learner cannot be further along when step `seq` is decided (it has at most those
    /// steps' transitions), so the newest sample is never newer than this one.
    pub fn lockstep_weights(&self, seq: u64) -> u64 {
        let owed = self.updates_owed(seq);
        owed - owed % self.publish_every as u64
    }
}

/// How the env and actors wait for each other, and what happens when an action is late.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeOptions {
    #[serde(default)]
    pub wait: WaitStrategy,
    /// Hybrid: how long the env spins for a step's actions before it sleeps.
    #[serde(default = "spin_us")]
    pub spin_us: u64,
    /// The env waits this long for every agent's action before the fallback.
    #[serde(default = "deadline")]
    pub action_deadline_ms: u64,
    #[serde(default)]
    pub fallback: Fallback,
    /// How actors hold the policy weights: `"f32"` reads the shared sample in place; `"f16"`
    /// or `"int8"` evaluate a reduced copy that each actor builds per weights version
    /// (faster at batch 1 for large networks; see `macflow bench inference`).
    #[serde(default)]
    pub actor_precision: crate::nn::Precision,
    /// Restarts of crashed processes the supervisor allows per run.
    #[serde(default = "restarts")]
    pub max_restarts: usize,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        RuntimeOptions {
            wait: WaitStrategy::default(),
            spin_us: spin_us(),
            action_deadline_ms: deadline(),
            fallback: Fallback::default(),
            actor_precision: crate::nn::Precision::default(),
            max_restarts: restarts(),
        }
    }
}

/// The action the env applies for an agent whose actor missed the deadline.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fallback {
    /// All-zero continuous action (or discrete action 0).
    #[default]
    Zeros,
    /// The agent's previous action in this episode (zeros at its first step).
    Last,
}

fn one() -> usize {
    1
}
fn one_f() -> f64 {
    1.0
}
fn flex() -> String {
    "flex".into()
}
fn batch() -> usize {
    64
}
fn lead() -> usize {
    100
}
fn publish() -> usize {
    100
}
fn eval_eps() -> usize {
    5
}
fn ckpt() -> usize {
    1000
}
fn log() -> usize {
    1000
}
fn capacity() -> usize {
    1_000_000
}
fn spin_us() -> u64 {
    50
}
fn deadline() -> u64 {
    2000
}
fn restarts() -> usize {
    5
}

impl Graph {
    /// Reads `path`; a syntax error or unknown key names the file and the key.
    pub fn load(path: &Path) -> Result<Graph> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("cannot read graph {}", path.display()))?;
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end()))
    }

    /// The algorithm config overrides as JSON (what [`algo::make`] takes).
    pub fn algo_overrides(&self) -> Result<Option<serde_json::Value>> {
        if self.algo_config.is_empty() {
            return Ok(None);
        }
        Ok(Some(serde_json::to_value(&self.algo_config).context("algo_config")?))
    }

    pub fn device(&self) -> Result<crate::nn::DeviceKind> {
        self.device.parse().map_err(|e| anyhow::anyhow!("device: {e}"))
    }

    pub fn env_spec(&self) -> Result<EnvSpec> {
        let env = make_env(&self.env, &EnvOptions { agent_obsk: self.agent_obsk })
            .with_context(|| format!("env '{}'", self.env))?;
        Ok(env.spec().clone())
    }

    /// Env instance `instance`'s share of the online steps: the run's step numbers
    /// `instance + k·s` (k = `env_instances`) below `phases.online_steps`.
    pub fn instance_steps(&self, instance: usize) -> usize {
        let k = self.env_instances;
        (self.phases.online_steps + k - 1 - instance) / k
    }

    /// The run's step number of env instance `instance`'s `local`-th step. The numbers
    /// interleave the instances, so the learner's count of steps received, its pacing and
    /// its update-to-data ratio are over all instances.
    pub fn run_step(&self, instance: usize, local: u64) -> u64 {
        local * self.env_instances as u64 + instance as u64
    }

    /// Every check that needs no process: env, algorithm and its overrides, that the
    /// algorithm deploys to per-agent actors, phases, and the dataset (it must exist or be
    /// collectable, and fit the env). `file` names the graph in errors.
    pub fn validate(&self, file: &Path) -> Result<EnvSpec> {
        let f = file.display();
        let spec = self.env_spec().with_context(|| format!("{f}: env"))?;
        let p = &self.phases;
        ensure!(p.batch_size > 0, "{f}: phases.batch_size must be positive");
        ensure!(p.publish_every > 0, "{f}: phases.publish_every must be positive");
        ensure!(p.checkpoint_every > 0, "{f}: phases.checkpoint_every must be positive");
        ensure!(p.replay_capacity > 0, "{f}: phases.replay_capacity must be positive");
        ensure!(p.updates_per_step >= 0.0, "{f}: phases.updates_per_step must be ≥ 0");
        ensure!((0.0..=1.0).contains(&p.offline_fraction), "{f}: phases.offline_fraction must be in [0, 1]");
        ensure!(
            p.offline_steps + p.online_steps > 0,
            "{f}: phases: nothing to do (offline_steps = online_steps = 0)"
        );
        ensure!(self.runtime.action_deadline_ms > 0, "{f}: runtime.action_deadline_ms must be positive");
        ensure!(
            (1..=MAX_ENV_INSTANCES).contains(&self.env_instances),
            "{f}: env_instances must be 1 to {MAX_ENV_INSTANCES}"
        );
        ensure!(
            self.env_instances == 1 || !p.lockstep,
            "{f}: env_instances = {} with phases.lockstep: lockstep orders one env's steps; use env_instances = 1",
            self.env_instances
        );
        self.check_hosts(file)?;
        let device = self.device().with_context(|| format!("{f}"))?;
        let overrides = self.algo_overrides().with_context(|| format!("{f}"))?;
        let learner = algo::make(&self.algo, &spec, device, self.seed, overrides.as_ref())
            .with_context(|| format!("{f}: algo '{}' / algo_config", self.algo))?;
        learner.deployed_weights().with_context(|| format!("{f}: algo '{}'", self.algo))?;
        match &self.dataset {
            Some(ds) if ds.path.exists() => {
                Dataset::load_for(&ds.path, &spec).with_context(|| format!("{f}: dataset.path"))?;
            }
            Some(ds) => {
                let Some(c) = &ds.collect else {
                    // `<dir>/<scenario>/<kind>.safetensors` with a recipe of that scenario
                    // is a graded dataset not made yet.
                    let scenario = ds.path.parent().and_then(Path::file_name).and_then(|s| s.to_str());
                    let hint = scenario
                        .filter(|s| Path::new("configs/datasets").join(format!("{s}.toml")).is_file())
                        .map(|s| format!(" (a graded dataset: make it with `scripts/datasets {s}`)"))
                        .unwrap_or_default();
                    bail!(
                        "{f}: dataset.path {} does not exist and [dataset.collect] is absent{hint}",
                        ds.path.display()
                    )
                };
                crate::env::registry::behaviour_policy(&self.env, &c.policy)
                    .with_context(|| format!("{f}: dataset.collect.policy"))?;
                ensure!(c.episodes > 0, "{f}: dataset.collect.episodes must be positive");
            }
            None => ensure!(
                p.offline_steps == 0 && p.offline_fraction == 0.0,
                "{f}: offline_steps > 0 (or offline_fraction > 0) needs a [dataset]"
            ),
        }
        Ok(spec)
    }
}

impl Graph {
    /// The host named `name` and its side of the link; an error naming the graph's hosts
    /// if there is none.
    pub fn host(&self, name: &str) -> Result<(&HostSpec, Side)> {
        let Some(h) = self.hosts.iter().find(|h| h.name == name) else {
            let names: Vec<&str> = self.hosts.iter().map(|h| h.name.as_str()).collect();
            bail!("--name {name}: the graph's hosts are {names:?}")
        };
        let side = if h.processes.contains(&Placed::Learner) { Side::Learner } else { Side::Sim };
        Ok((h, side))
    }

    /// The `[[hosts]]` placement: none, or exactly two hosts, one with the learner and one
    /// with the env and the actors, each process placed once, endpoints that zenoh's TCP
    /// transport takes, and at least one host listening.
    fn check_hosts(&self, file: &Path) -> Result<()> {
        let f = file.display();
        if self.hosts.is_empty() {
            return Ok(());
        }
        for h in &self.hosts {
            let ok = !h.name.is_empty()
                && h.name.len() <= 32
                && h.name
                    .bytes()
                    .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_');
            ensure!(ok, "{f}: hosts.name {:?}: use 1 to 32 lower-case letters, digits, '-' or '_'", h.name);
            ensure!(!h.processes.is_empty(), "{f}: host {}: processes is empty", h.name);
            for e in h.listen.iter().chain(&h.connect) {
                check_endpoint(e).with_context(|| format!("{f}: host {}", h.name))?;
            }
        }
        let placed = |p: Placed| self.hosts.iter().filter(|h| h.processes.contains(&p)).count();
        for (p, what) in [(Placed::Learner, "learner"), (Placed::Env, "env"), (Placed::Actors, "actors")] {
            ensure!(placed(p) == 1, "{f}: hosts: the {what} must be placed on exactly one host");
        }
        for h in &self.hosts {
            let mut seen = h.processes.clone();
            seen.dedup();
            ensure!(seen.len() == h.processes.len(), "{f}: host {}: a process is listed twice", h.name);
            ensure!(
                h.processes.contains(&Placed::Env) == h.processes.contains(&Placed::Actors),
                "{f}: host {}: the env and the actors must share a host (their decision loop stays on \
                 shared memory)",
                h.name
            );
            ensure!(
                !(h.processes.contains(&Placed::Learner) && h.processes.contains(&Placed::Env)),
                "{f}: host {}: with the learner and the env on one host there is nothing to cross; drop \
                 [[hosts]] and use macflow run",
                h.name
            );
        }
        ensure!(
            self.hosts.len() == 2,
            "{f}: hosts: a graph spans exactly two hosts (learner | env + actors)"
        );
        ensure!(
            self.hosts[0].name != self.hosts[1].name,
            "{f}: hosts: two hosts named {}",
            self.hosts[0].name
        );
        ensure!(
            self.hosts.iter().any(|h| !h.listen.is_empty())
                && self.hosts.iter().any(|h| !h.connect.is_empty()),
            "{f}: hosts: one host must listen and the other connect to it"
        );
        Ok(())
    }
}

/// A zenoh TCP endpoint, `tcp/<address>:<port>` (the only transport this build has).
fn check_endpoint(e: &str) -> Result<()> {
    let Some(addr) = e.strip_prefix("tcp/") else {
        bail!("endpoint {e:?}: only tcp/<address>:<port> endpoints are supported")
    };
    let port = addr.rsplit_once(':').map(|(_, p)| p);
    ensure!(port.is_some_and(|p| p.parse::<u16>().is_ok()), "endpoint {e:?}: expected tcp/<address>:<port>");
    Ok(())
}

/// What the supervisor tells every process of one run: `<run dir>/run.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunInfo {
    pub run_id: u64,
    /// The graph file the run was launched from.
    pub graph_file: PathBuf,
    pub graph: Graph,
    /// The dataset to train on offline (resolved, collected if it was absent).
    pub dataset: Option<PathBuf>,
    /// The host of `[[hosts]]` this run directory belongs to (absent: a one-machine run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub host: Option<String>,
}

impl RunInfo {
    pub fn path(run_dir: &Path) -> PathBuf {
        run_dir.join("run.json")
    }

    pub fn save(&self, run_dir: &Path) -> Result<()> {
        crate::fsutil::atomic_write(&Self::path(run_dir), serde_json::to_string_pretty(self)?.as_bytes())
    }

    pub fn load(run_dir: &Path) -> Result<Self> {
        let p = Self::path(run_dir);
        let text = std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}", p.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn phases(learning_starts: usize, updates_per_step: f64, publish_every: usize) -> Phases {
        let text = format!(
            "offline_steps = 0\nonline_steps = 100\nlearning_starts = {learning_starts}\n\
             updates_per_step = {updates_per_step:?}\npublish_every = {publish_every}\n"
        );
        toml::from_str(&text).unwrap()
    }

    #[test]
    fn updates_owed_follow_the_update_to_data_ratio_after_learning_starts() {
        let p = phases(10, 0.5, 4);
        let owed: Vec<u64> = [0, 10, 11, 12, 13, 20].iter().map(|&t| p.updates_owed(t)).collect();
        // 1 step past the start owes ⌈0.5⌉ = 1, 2 steps 1, 3 steps ⌈1.5⌉ = 2, 10 steps 5.
        assert_eq!(owed, [0, 0, 1, 1, 2, 5]);
        assert_eq!(phases(0, 2.0, 4).updates_owed(3), 6);
        assert_eq!(phases(0, 0.0, 4).updates_owed(50), 0);
    }

    #[test]
    fn lockstep_weights_are_the_last_publish_before_a_step() {
        // One update per step, a publish every 4 updates: steps 0..3 act with the weights
        // of update 0 (the online phase's first publish), steps 4..7 with those of 4.
        let p = phases(0, 1.0, 4);
        let w: Vec<u64> = (0..10).map(|s| p.lockstep_weights(s)).collect();
        assert_eq!(w, [0, 0, 0, 0, 4, 4, 4, 4, 8, 8]);
        // Two updates per step after 2 steps: step 4 is owed 4 updates, step 5 is owed 6.
        let p = phases(2, 2.0, 4);
        let w: Vec<u64> = (0..7).map(|s| p.lockstep_weights(s)).collect();
        assert_eq!(w, [0, 0, 0, 0, 4, 4, 8]);
        assert!(!p.lockstep, "lockstep is off unless asked for");
    }

    #[test]
    fn env_instances_share_the_online_steps_in_turn() {
        let mut g: Graph = toml::from_str(
            "name = 'g'\nenv = 'mpe-spread'\nalgo = 'bc'\nout = 'runs'\nenv_instances = 3\n\
             [phases]\noffline_steps = 0\nonline_steps = 10\n",
        )
        .unwrap();
        // Instance 0 steps 0, 3, 6, 9; instance 1 steps 1, 4, 7; instance 2 steps 2, 5, 8.
        let steps: Vec<Vec<u64>> =
            (0..3).map(|j| (0..g.instance_steps(j) as u64).map(|s| g.run_step(j, s)).collect()).collect();
        assert_eq!(steps, [vec![0, 3, 6, 9], vec![1, 4, 7], vec![2, 5, 8]]);
        g.env_instances = 1;
        assert_eq!(g.instance_steps(0), 10);
        assert_eq!(g.run_step(0, 7), 7);
    }
}
