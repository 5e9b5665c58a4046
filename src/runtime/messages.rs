//! Every message the runtime's processes exchange, and every service (topic) name: the
//! one place where payload layouts and their versions live.
//!
//! All payloads are `#[repr(C)]` plain data ([`ZeroCopySend`]): a subscriber reads the
//! publisher's shared-memory sample in place. Observations and actions are fixed-size;
//! transitions and weights are `f32` slices sized for the run, behind a fixed header.
//!
//! Services of one run are namespaced `macflow/<run id>/...` (and, in a graph that spans
//! hosts, `macflow/<run id>/host/<host>/...`), so two graphs, or two hosts, on one machine
//! never cross. Every header carries the run id, episode, step and agent, so each
//! consumer checks order and detects loss or duplication.
//!
//! Between hosts, [`Link`] names the zenoh keys and [`LinkRows`], [`LinkWeights`],
//! [`LinkAck`] are what crosses (postcard-encoded), besides the two status types.
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

/// Bumped whenever a payload layout or a topic below changes; checked on every received
/// header.
pub const PROTOCOL_VERSION: u32 = 3;

/// Widest observation a message holds (MA-MuJoCo Ant 2x4 with k = 1 has 63).
pub const MAX_OBS: usize = 128;
/// Widest action (continuous dimensions or discrete choices).
pub const MAX_ACTION: usize = 32;
/// Most layers of a deployed network.
pub const MAX_LAYERS: usize = 12;

/// Nanoseconds on `CLOCK_MONOTONIC`, which every process on the machine shares, so a
/// timestamp taken by one process can be subtracted from one taken by another.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Identity and ordering of one message.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct Stamp {
    pub protocol: u32,
    pub agent: u32,
    pub run_id: u64,
    /// Episode index since the env started (0-based).
    pub episode: u64,
    /// Step within the episode.
    pub step: u64,
    /// Env steps since the run started: the sequence number of the decision round.
    pub seq: u64,
    /// [`now_ns`] when the message was published.
    pub sent_ns: u64,
}

impl Stamp {
    pub fn new(run_id: u64, agent: usize, episode: u64, step: u64, seq: u64) -> Self {
        Stamp { protocol: PROTOCOL_VERSION, agent: agent as u32, run_id, episode, step, seq, sent_ns: 0 }
    }

    /// Whether this message belongs to `run_id` and speaks this build's protocol.
    pub fn check(&self, run_id: u64) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.protocol == PROTOCOL_VERSION,
            "message speaks protocol {} but this build speaks {PROTOCOL_VERSION}",
            self.protocol
        );
        anyhow::ensure!(self.run_id == run_id, "message of run {:x} in run {run_id:x}", self.run_id);
        Ok(())
    }
}

/// Env → actor i: agent i's observation for decision round `stamp.seq`.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct Observation {
    pub stamp: Stamp,
    pub obs_len: u32,
    /// Legal-action mask length (0 for continuous actions).
    pub legal_len: u32,
    pub obs: [f32; MAX_OBS],
    pub legal: [u8; MAX_ACTION],
}

impl Observation {
    pub fn new(stamp: Stamp, obs: &[f64], legal: Option<&[bool]>) -> anyhow::Result<Self> {
        anyhow::ensure!(obs.len() <= MAX_OBS, "observation of {} values exceeds {MAX_OBS}", obs.len());
        let mut m = Observation {
            stamp,
            obs_len: obs.len() as u32,
            legal_len: 0,
            obs: [0.0; MAX_OBS],
            legal: [0; MAX_ACTION],
        };
        for (d, &s) in m.obs.iter_mut().zip(obs) {
            *d = s as f32;
        }
        if let Some(l) = legal {
            anyhow::ensure!(l.len() <= MAX_ACTION, "{} legal actions exceed {MAX_ACTION}", l.len());
            m.legal_len = l.len() as u32;
            for (d, &s) in m.legal.iter_mut().zip(l) {
                *d = s as u8;
            }
        }
        Ok(m)
    }

    pub fn obs(&self) -> &[f32] {
        &self.obs[..self.obs_len as usize]
    }

    pub fn legal(&self) -> Option<Vec<bool>> {
        (self.legal_len > 0).then(|| self.legal[..self.legal_len as usize].iter().map(|&x| x != 0).collect())
    }
}

/// Actor i → env: agent i's action for decision round `stamp.seq`, with the actor's own
/// timings so the env can split the round trip into inference and IPC.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct ActionMsg {
    pub stamp: Stamp,
    /// [`now_ns`] when the actor took the observation.
    pub obs_received_ns: u64,
    /// Time spent computing the action.
    pub inference_ns: u64,
    /// Weights version the action was computed with.
    pub weights_version: u64,
    /// Discrete choice, or −1 for a continuous action in `action[..len]`.
    pub discrete: i32,
    pub len: u32,
    pub action: [f32; MAX_ACTION],
}

/// Env → learner header of one joint transition; the slice after it is laid out by
/// [`TransitionLayout`].
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
pub struct TransitionHeader {
    pub stamp: Stamp,
    pub n: u32,
    pub o: u32,
    pub a: u32,
    pub k: u32,
    pub terminal: u8,
    pub truncated: u8,
    pub _pad: [u8; 2],
    /// Bit i set: agent i's action was the deadline fallback, not the actor's.
    pub fallback_agents: u32,
    /// The env instance that stepped it (`env_instances`); `stamp.episode` and
    /// `stamp.step` count that instance's episodes, `stamp.seq` is the run's step number.
    pub instance: u32,
    pub _pad2: u32,
}

impl TransitionHeader {
    /// The header of a transition laid out by `layout`, stamped now.
    pub fn new(
        mut stamp: Stamp,
        layout: TransitionLayout,
        terminal: bool,
        truncated: bool,
        fallback_agents: u32,
        instance: usize,
    ) -> Self {
        stamp.sent_ns = now_ns();
        TransitionHeader {
            stamp,
            n: layout.n as u32,
            o: layout.o as u32,
            a: layout.a as u32,
            k: layout.k as u32,
            terminal: terminal as u8,
            truncated: truncated as u8,
            _pad: [0; 2],
            fallback_agents,
            instance: instance as u32,
            _pad2: 0,
        }
    }
}

/// Offsets of one transition's fields in its `f32` slice, for `n` agents with observations
/// padded to `o`, actions of width `a` (one-hot for discrete) and `k` legal-mask entries
/// (0 for continuous): `obs [n·o] | actions [n·a] | rewards [n] | next_obs [n·o] |
/// legal [n·k] | next_legal [n·k]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TransitionLayout {
    pub n: usize,
    pub o: usize,
    pub a: usize,
    pub k: usize,
}

impl TransitionLayout {
    /// The layout of `spec`'s transitions.
    pub fn of(spec: &crate::env::EnvSpec) -> Self {
        let a = spec.max_action_width();
        TransitionLayout {
            n: spec.n_agents(),
            o: spec.max_obs_dim(),
            a,
            k: if spec.is_discrete() { a } else { 0 },
        }
    }

    /// The transition a rollout journal row records, as the env published it.
    pub fn from_journal_row(&self, row: &crate::data::collect::JournalRow) -> Vec<f32> {
        let mut data = vec![0.0f32; self.len()];
        let [obs, act, rew, next, legal, next_legal] = self.split_mut(&mut data);
        obs.copy_from_slice(&row.obs);
        act.copy_from_slice(&row.actions);
        rew.copy_from_slice(&row.rewards);
        next.copy_from_slice(&row.next_obs);
        for (d, &m) in legal.iter_mut().zip(&row.legal) {
            *d = m as f32;
        }
        for (d, &m) in next_legal.iter_mut().zip(&row.next_legal) {
            *d = m as f32;
        }
        data
    }

    pub fn len(&self) -> usize {
        2 * self.n * self.o + self.n * self.a + self.n + 2 * self.n * self.k
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `(obs, actions, rewards, next_obs, legal, next_legal)` ranges.
    pub fn split<'a>(&self, s: &'a [f32]) -> [&'a [f32]; 6] {
        let (no, na, nk) = (self.n * self.o, self.n * self.a, self.n * self.k);
        let (obs, s) = s.split_at(no);
        let (act, s) = s.split_at(na);
        let (rew, s) = s.split_at(self.n);
        let (next, s) = s.split_at(no);
        let (legal, next_legal) = s.split_at(nk);
        [obs, act, rew, next, legal, next_legal]
    }

    pub fn split_mut<'a>(&self, s: &'a mut [f32]) -> [&'a mut [f32]; 6] {
        let (no, na, nk) = (self.n * self.o, self.n * self.a, self.n * self.k);
        let (obs, s) = s.split_at_mut(no);
        let (act, s) = s.split_at_mut(na);
        let (rew, s) = s.split_at_mut(self.n);
        let (next, s) = s.split_at_mut(no);
        let (legal, next_legal) = s.split_at_mut(nk);
        [obs, act, rew, next, legal, next_legal]
    }
}

/// One layer of a deployed network (see [`crate::nn::MlpLayout`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
pub struct LayerDesc {
    pub input: u32,
    pub output: u32,
    pub layer_norm: u32,
}

/// Learner → every actor: header of one weights sample. The slice after it holds
/// `n_nets` networks of the same layout back to back; agent i evaluates net
/// `i` (per-agent weights) or net 0 (shared weights, with a one-hot id in its input).
/// Every actor reads the one sample in place; a new `version` replaces it between steps.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
pub struct WeightsHeader {
    pub protocol: u32,
    pub n_nets: u32,
    pub run_id: u64,
    /// 1, 2, ... in publish order.
    pub version: u64,
    /// Learner updates done when these weights were taken.
    pub updates: u64,
    pub published_ns: u64,
    /// Input: `obs (padded to obs_width) | noise (noise_width) | one-hot id (id_width)`.
    pub obs_width: u32,
    pub noise_width: u32,
    pub id_width: u32,
    /// Output width (action dims, or discrete logits).
    pub output_width: u32,
    pub discrete: u32,
    /// 1: continuous outputs are tanh-squashed.
    pub output_tanh: u32,
    /// 0: tanh-approximate GELU, 1: erf GELU.
    pub gelu: u32,
    pub layer_norm_eps: f32,
    /// Continuous: std of Gaussian noise added to the output (TD3-style exploration).
    pub additive_noise_std: f32,
    /// Discrete: 0 takes the argmax, > 0 samples softmax(logits / temperature).
    pub temperature: f32,
    pub n_layers: u32,
    pub layers: [LayerDesc; MAX_LAYERS],
}

/// Phase of the learner, as published in [`LearnerStatus`].
pub mod phase {
    pub const STARTING: u32 = 0;
    pub const OFFLINE: u32 = 1;
    pub const ONLINE: u32 = 2;
    pub const DONE: u32 = 3;
}

/// Learner → env and supervisor (latest value kept): progress of the learner.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
pub struct LearnerStatus {
    pub run_id: u64,
    pub phase: u32,
    pub _pad: u32,
    pub updates: u64,
    pub weights_version: u64,
    pub transitions_received: u64,
    pub eval_return: f64,
    pub eval_done: u32,
    pub _pad2: u32,
}

/// Env → supervisor and learner (latest value kept): progress of the env.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
pub struct EnvStatus {
    pub run_id: u64,
    pub env_steps: u64,
    pub episodes: u64,
    pub last_episode_return: f64,
    pub fallback_actions: u64,
    pub stale_actions: u64,
    /// 1 once the env has produced every online step it was asked for.
    pub finished: u32,
    /// The env instance this is the status of.
    pub instance: u32,
}

/// Every service name of run `run_id`.
#[derive(Debug, Clone)]
pub struct Topics {
    prefix: String,
}

impl Topics {
    pub fn new(run_id: u64) -> Self {
        Topics { prefix: format!("macflow/{run_id:016x}") }
    }

    /// The services of the run directory's processes: the run's, or in a graph that spans
    /// hosts, its host's share of them (the other host's are reached through the bridge).
    pub fn of(info: &super::graph::RunInfo) -> Self {
        match &info.host {
            None => Topics::new(info.run_id),
            Some(h) => Topics { prefix: format!("macflow/{:016x}/host/{h}", info.run_id) },
        }
    }

    /// What every service name of the run starts with.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Agent i's observations from env instance `instance` (publish-subscribe,
    /// [`Observation`]).
    pub fn observation(&self, instance: usize, agent: usize) -> String {
        format!("{}/instance/{instance}/agent/{agent}/observation", self.prefix)
    }
    /// Wakes every actor once all agents' observations of a step of any env instance are
    /// out (event): one wake-up per step instead of one per agent; each actor then polls
    /// its own topics.
    pub fn observations_ready(&self) -> String {
        format!("{}/observations_ready", self.prefix)
    }
    /// Agent i's actions for env instance `instance` (publish-subscribe, [`ActionMsg`]).
    pub fn action(&self, instance: usize, agent: usize) -> String {
        format!("{}/instance/{instance}/agent/{agent}/action", self.prefix)
    }
    /// Wakes env instance `instance` when any action for it is out (event).
    pub fn action_ready(&self, instance: usize) -> String {
        format!("{}/instance/{instance}/action_ready", self.prefix)
    }
    /// Joint transitions, every env instance → learner (publish-subscribe, `[f32]` with
    /// [`TransitionHeader`]; one publisher per instance).
    pub fn transitions(&self) -> String {
        format!("{}/transitions", self.prefix)
    }
    /// Policy weights, learner → actors (publish-subscribe, `[f32]` with [`WeightsHeader`]).
    pub fn weights(&self) -> String {
        format!("{}/weights", self.prefix)
    }
    pub fn learner_status(&self) -> String {
        format!("{}/learner_status", self.prefix)
    }
    /// Env instance `instance`'s progress (latest value, [`EnvStatus`]).
    pub fn env_status(&self, instance: usize) -> String {
        format!("{}/instance/{instance}/env_status", self.prefix)
    }
}

/// The zenoh keys a run's two bridges exchange (`macflow/<run id>/link/...`), and the
/// key under which the learner's host tells the other host the run it belongs to.
#[derive(Debug, Clone)]
pub struct Link {
    prefix: String,
}

impl Link {
    pub fn new(run_id: u64) -> Self {
        Link { prefix: format!("macflow/{run_id:016x}/link") }
    }

    /// Rollout journal rows, sim host → learner host ([`LinkRows`]).
    pub fn rows(&self) -> String {
        format!("{}/rows", self.prefix)
    }
    /// Policy weights, learner host → sim host ([`LinkWeights`]).
    pub fn weights(&self) -> String {
        format!("{}/weights", self.prefix)
    }
    /// [`LearnerStatus`], learner host → sim host.
    pub fn learner_status(&self) -> String {
        format!("{}/learner_status", self.prefix)
    }
    /// [`EnvStatus`], sim host → learner host.
    pub fn env_status(&self) -> String {
        format!("{}/env_status", self.prefix)
    }
    /// What the bridge on `side`'s host has taken ([`LinkAck`]).
    pub fn ack(&self, side: super::graph::Side) -> String {
        let s = match side {
            super::graph::Side::Learner => "learner",
            super::graph::Side::Sim => "sim",
        };
        format!("{}/ack/{s}", self.prefix)
    }

    /// Queried by the sim host's `macflow host`, answered by the learner host's bridge
    /// with its `run.json`, so both hosts join one run id.
    pub fn run_info(graph_name: &str) -> String {
        format!("macflow/graph/{graph_name}/run_info")
    }
}

/// Sim host → learner host: rows `first ..` of the env's rollout journal, byte for byte
/// as the env wrote them (`rows` holds a whole number of rows). The journal is the source
/// of truth: what the learner host's ack does not cover is sent again from it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkRows {
    pub protocol: u32,
    pub run_id: u64,
    /// The env instance whose journal the rows are from.
    pub instance: u32,
    /// The index of the first row in that journal.
    pub first: u64,
    /// [`now_ns`] of the sender, echoed in the ack (the hop is measured as a round trip).
    pub sent_ns: u64,
    #[serde(with = "serde_bytes_vec")]
    pub rows: Vec<u8>,
}

/// Learner host → sim host: one weights version, header and networks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkWeights {
    pub protocol: u32,
    pub sent_ns: u64,
    pub header: WeightsHeader,
    pub flat: Vec<f32>,
}

/// What a bridge has taken from the other side, sent after each receipt and every
/// [`LINK_ACK_EVERY`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LinkAck {
    pub protocol: u32,
    pub run_id: u64,
    /// Learner host, per env instance: the journal rows it holds (every row before this
    /// one).
    pub rows: Vec<u64>,
    /// Sim host: the newest weights version it has taken, and its `published_ns` (a
    /// restarted learner numbers on from its checkpoint, so versions alone can repeat).
    pub weights_version: u64,
    pub weights_published_ns: u64,
    /// Sim host: the learner phase it has relayed to its processes.
    pub learner_phase: u32,
    /// The `sent_ns` of the last rows or weights message taken, for the sender's round
    /// trip; 0 if none since the last ack.
    pub echo_ns: u64,
    /// Learner host, per env instance: rows past `rows` arrived since the last ack and
    /// were not taken (a restarted bridge, a lost message): send again from `rows`.
    pub gaps: Vec<bool>,
}

/// How often each bridge repeats its ack and the latest statuses (a restarted peer is
/// brought up to date within this).
pub const LINK_ACK_EVERY: std::time::Duration = std::time::Duration::from_millis(50);

/// postcard writes a `Vec<u8>` as a length and the bytes; this keeps it so (serde's
/// default would go element by element through the generic sequence path).
mod serde_bytes_vec {
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Vec<u8>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("bytes")
            }
            fn visit_bytes<E>(self, v: &[u8]) -> Result<Vec<u8>, E> {
                Ok(v.to_vec())
            }
            fn visit_byte_buf<E>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
                Ok(v)
            }
        }
        d.deserialize_byte_buf(V)
    }
}

/// Encodes a link message.
pub fn encode<T: Serialize>(m: &T) -> Vec<u8> {
    postcard::to_allocvec(m).expect("link messages always encode")
}

/// Decodes a link message, checking its protocol where it has one.
pub fn decode<'a, T: Deserialize<'a>>(bytes: &'a [u8], what: &str) -> anyhow::Result<T> {
    postcard::from_bytes(bytes).map_err(|e| anyhow::anyhow!("{what}: not a message of this build ({e})"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transition_layout_splits_in_documented_order() {
        let l = TransitionLayout { n: 2, o: 3, a: 1, k: 2 };
        assert_eq!(l.len(), 2 * 6 + 2 + 2 + 2 * 4);
        let s: Vec<f32> = (0..l.len()).map(|x| x as f32).collect();
        let [obs, act, rew, next, legal, next_legal] = l.split(&s);
        assert_eq!(obs, &[0., 1., 2., 3., 4., 5.]);
        assert_eq!(act, &[6., 7.]);
        assert_eq!(rew, &[8., 9.]);
        assert_eq!(next[0], 10.0);
        assert_eq!(legal, &[16., 17., 18., 19.]);
        assert_eq!(next_legal.len(), 4);
    }

    #[test]
    fn topics_are_namespaced_by_run() {
        let (a, b) = (Topics::new(1), Topics::new(2));
        assert_ne!(a.observation(0, 0), b.observation(0, 0));
        assert_ne!(a.observation(0, 0), a.observation(1, 0), "instances stay apart");
        assert_eq!(a.action(2, 3), "macflow/0000000000000001/instance/2/agent/3/action");
    }

    #[test]
    fn link_messages_round_trip_and_host_topics_stay_apart() {
        let rows = LinkRows {
            protocol: PROTOCOL_VERSION,
            run_id: 9,
            instance: 1,
            first: 4,
            sent_ns: 7,
            rows: vec![1, 2, 255],
        };
        let bytes = encode(&rows);
        // A length byte and the bytes themselves, not one entry per element.
        assert!(bytes.len() < 4 + 1 + 1 + 8 + 8 + 1 + 3 + 4, "{} bytes", bytes.len());
        assert_eq!(decode::<LinkRows>(&bytes, "rows").unwrap(), rows);
        let w = LinkWeights {
            protocol: 2,
            sent_ns: 1,
            header: WeightsHeader { version: 3, ..Default::default() },
            flat: vec![0.5, -1.0],
        };
        assert_eq!(decode::<LinkWeights>(&encode(&w), "weights").unwrap(), w);
        assert!(decode::<LinkWeights>(&[1, 2], "weights").is_err());
        let info = |host: Option<&str>| super::super::graph::RunInfo {
            run_id: 1,
            graph_file: "g.toml".into(),
            graph: toml::from_str(
                "name='g'\nenv='e'\nalgo='a'\nout='o'\n[phases]\noffline_steps=0\nonline_steps=1",
            )
            .unwrap(),
            dataset: None,
            host: host.map(String::from),
        };
        let (one, a, b) =
            (Topics::of(&info(None)), Topics::of(&info(Some("a"))), Topics::of(&info(Some("b"))));
        assert_eq!(one.transitions(), Topics::new(1).transitions());
        assert_ne!(a.transitions(), b.transitions());
        assert_ne!(a.observations_ready(), one.observations_ready());
    }

    #[test]
    fn observation_round_trips_and_rejects_oversize() {
        let m = Observation::new(Stamp::new(7, 1, 0, 2, 2), &[1.5, -2.0], Some(&[true, false])).unwrap();
        assert_eq!(m.obs(), &[1.5, -2.0]);
        assert_eq!(m.legal(), Some(vec![true, false]));
        assert!(m.stamp.check(7).is_ok() && m.stamp.check(8).is_err());
        assert!(Observation::new(Stamp::default(), &[0.0; MAX_OBS + 1], None).is_err());
    }
}
