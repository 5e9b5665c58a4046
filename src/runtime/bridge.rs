//! The bridge of one host in a graph that spans two (`[[hosts]]`): it relays, over
//! zenoh, exactly the services whose two ends sit on different hosts. Within a host every
//! process keeps talking over iceoryx2 as on one machine, under the host's share of the
//! run's service names ([`Topics::of`]); only the bridge sees both sides.
//!
//! | service | from → to | on the link | if the link drops |
//! | --- | --- | --- | --- |
//! | transitions | envs (sim host) → learner | each env instance's rollout journal rows ([`LinkRows`]) | resent from that journal past the learner host's ack of it |
//! | weights | learner → actors (sim host) | each version once per host ([`LinkWeights`]) | the newest version is resent; versions a reconnect skipped are counted |
//! | learner status | learner → env, supervisor | latest value | repeated every [`LINK_ACK_EVERY`] |
//! | env status | env → learner, supervisor | latest value | repeated every [`LINK_ACK_EVERY`] |
//!
//! Transitions travel as journal rows because the env's journal is the record that
//! survives anything: the learner host's bridge appends each row it takes to its own
//! `rollouts.journal`, byte for byte, so that host's learner refills and checkpoints from
//! it exactly as on one machine, and its ack (the rows it holds) tells the sim host where
//! to resume after a lost connection or a restarted bridge. Nothing is dropped: a row past
//! a gap is not taken (the ack reports the gap and the sim host sends again from the ack),
//! a repeated one is counted and skipped.
//!
//! The hop is measured as a round trip on the sender's clock (each ack echoes the send
//! time of the last message it covers), so the hosts' clocks need not agree.
use super::env_node::EnvFiles;
use super::graph::{HostSpec, RunInfo, Side};
use super::latency::Recorder as Latency;
use super::messages::{
    self, EnvStatus, LINK_ACK_EVERY, LearnerStatus, Link, LinkAck, LinkRows, LinkWeights, PROTOCOL_VERSION,
    Stamp, Topics, TransitionHeader, TransitionLayout, WeightsHeader, now_ns, phase,
};
use super::ports::{self, CONNECT_EVERY, Ipc, ix};
use crate::data::collect::{journal_row_bytes, parse_journal_rows, read_journal};
use crate::env::EnvSpec;
use anyhow::{Context, Result, ensure};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use serde::Serialize;
use std::io::Write;
use std::os::unix::fs::FileExt;
use std::path::Path;
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

/// Most journal rows in one link message.
const ROWS_PER_MESSAGE: usize = 256;
/// The sim host sends again from the learner host's ack when the ack has not moved for
/// this long while rows past it are out (a lost connection or a restarted peer).
const RESEND_AFTER: Duration = Duration::from_millis(500);
/// A gap the learner host reports is answered at most this often: the reports that follow
/// a resend, until it arrives, are about the same gap.
const REWIND_AT_MOST_EVERY: Duration = Duration::from_millis(20);
/// After the learner is done, how long the learner host's bridge waits for the sim host
/// to confirm it has relayed that (then the sim host is taken to be gone).
const DONE_GRACE: Duration = Duration::from_secs(30);

/// What a bridge did (`<run>/bridge_report.json`).
#[derive(Debug, Default, Serialize)]
pub struct BridgeReport {
    pub side: String,
    /// Sim host: journal rows sent, counting resends; learner host: rows taken.
    pub rows: u64,
    /// Sim host: rows sent again after an ack stalled.
    pub rows_resent: u64,
    /// Learner host: rows that arrived again (skipped) or past a gap (waited for).
    pub rows_repeated: u64,
    pub rows_out_of_order: u64,
    /// Weights versions relayed (learner host: sent; sim host: published to its actors).
    pub weights_versions: u64,
    /// Sim host: versions that never arrived because a newer one superseded them during
    /// a reconnect (the actors would have skipped them too).
    pub weights_versions_skipped: u64,
    /// The learner finished and the other side knows.
    pub finished: bool,
}

/// The zenoh session config of `host`: peer mode on exactly the graph's endpoints, no
/// scouting, so nothing listens or connects beyond what the graph names.
pub fn zenoh_config(host: &HostSpec) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let list = |v: &[String]| serde_json::to_string(v).expect("strings encode");
    let set = |c: &mut zenoh::Config, key: &str, value: &str| {
        c.insert_json5(key, value).map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))
    };
    set(&mut c, "mode", "\"peer\"")?;
    set(&mut c, "listen/endpoints", &list(&host.listen))?;
    set(&mut c, "connect/endpoints", &list(&host.connect))?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    Ok(c)
}

/// Opens the host's zenoh session.
pub fn open_session(host: &HostSpec) -> Result<zenoh::Session> {
    zenoh::open(zenoh_config(host)?).wait().map_err(|e| {
        anyhow::anyhow!(
            "host {}: open zenoh on listen {:?}, connect {:?}: {e}",
            host.name,
            host.listen,
            host.connect
        )
    })
}

fn put<T: Serialize>(p: &zenoh::pubsub::Publisher<'_>, m: &T, what: &str) -> Result<()> {
    p.put(messages::encode(m)).wait().map_err(|e| anyhow::anyhow!("send {what}: {e}"))
}

fn publisher<'a>(z: &'a zenoh::Session, key: String) -> Result<zenoh::pubsub::Publisher<'a>> {
    // Block, not drop, when the link is congested: a relayed message is never discarded.
    z.declare_publisher(key.clone())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("declare zenoh publisher {key}: {e}"))
}

type ZSub = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

fn subscriber(z: &zenoh::Session, key: String) -> Result<ZSub> {
    z.declare_subscriber(key.clone())
        .wait()
        .map_err(|e| anyhow::anyhow!("declare zenoh subscriber {key}: {e}"))
}

/// Every message that has arrived on `sub`, decoded.
fn drain<T: serde::de::DeserializeOwned>(sub: &ZSub, what: &str) -> Result<Vec<T>> {
    let mut out = Vec::new();
    while let Ok(Some(s)) = sub.try_recv() {
        out.push(messages::decode(&s.payload().to_bytes(), what)?);
    }
    Ok(out)
}

/// A status relayed as its latest value: sent when it changes and repeated every
/// [`LINK_ACK_EVERY`], so a restarted peer has it within that.
struct Latest<T> {
    value: Option<T>,
    sent: Instant,
}

impl<T> Default for Latest<T> {
    fn default() -> Self {
        Latest { value: None, sent: Instant::now() }
    }
}

impl<T: Copy + PartialEq + Serialize> Latest<T> {
    fn offer(&mut self, newest: Option<T>, out: &zenoh::pubsub::Publisher<'_>, what: &str) -> Result<()> {
        let changed = newest.is_some() && newest != self.value;
        self.value = newest.or(self.value);
        if let Some(v) = self.value
            && (changed || self.sent.elapsed() >= LINK_ACK_EVERY)
        {
            put(out, &v, what)?;
            self.sent = Instant::now();
        }
        Ok(())
    }
}

/// The bridge of the host whose run directory is `run_dir`, until the run is done or a
/// stop is requested.
pub fn run(run_dir: &Path) -> Result<BridgeReport> {
    let info = RunInfo::load(run_dir)?;
    let host = info.host.clone().context("run.json names no host: a bridge serves a graph with [[hosts]]")?;
    let (spec_h, side) = info.graph.host(&host)?;
    let spec = info.graph.env_spec()?;
    let z = open_session(spec_h)?;
    let node = ports::node(&ports::node_name(&info, "bridge"))?;
    let mut lat = Latency::open(run_dir, "bridge")?;
    let report = match side {
        Side::Learner => learner_side(run_dir, &info, &spec, &z, &node, &mut lat)?,
        Side::Sim => sim_side(run_dir, &info, &spec, &z, &node, &mut lat)?,
    };
    lat.save()?;
    crate::fsutil::atomic_write(
        &run_dir.join("bridge_report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    let _ = z.close().wait();
    Ok(report)
}

/// The learner host: rows in (journaled, then published to the learner as transitions),
/// env status in; weights and learner status out; the run's `run.json` to whoever asks.
fn learner_side(
    run_dir: &Path,
    info: &RunInfo,
    spec: &EnvSpec,
    z: &zenoh::Session,
    node: &Node<Ipc>,
    lat: &mut Latency,
) -> Result<BridgeReport> {
    let (topics, link) = (Topics::of(info), Link::new(info.run_id));
    let g = &info.graph;
    let layout = TransitionLayout::of(spec);
    let instances = g.env_instances;
    let transitions = ix(
        ports::transitions(node, &topics, g.phases.online_steps, instances)?
            .publisher_builder()
            .initial_max_slice_len(layout.len())
            .create(),
        "transition publisher",
    )?;
    let env_status = (0..instances)
        .map(|j| ix(ports::env_status(node, &topics, j)?.publisher_builder().create(), "env status"))
        .collect::<Result<Vec<_>>>()?;
    let weights = ix(
        ports::weights(node, &topics, spec.n_agents())?.subscriber_builder().create(),
        "weights subscriber",
    )?;
    let learner_status =
        ix(ports::learner_status(node, &topics)?.subscriber_builder().create(), "learner status")?;
    let rows_in = subscriber(z, link.rows())?;
    let env_status_in = subscriber(z, link.env_status())?;
    let sim_ack = subscriber(z, link.ack(Side::Sim))?;
    let weights_out = publisher(z, link.weights())?;
    let status_out = publisher(z, link.learner_status())?;
    let ack_out = publisher(z, link.ack(Side::Learner))?;
    let mut run_info = info.clone();
    run_info.host = None;
    run_info.dataset = None;
    let run_info = serde_json::to_vec(&run_info)?;
    let queries = z
        .declare_queryable(Link::run_info(&g.name))
        .wait()
        .map_err(|e| anyhow::anyhow!("declare the run-info queryable: {e}"))?;

    let mut mirrors = EnvFiles::all(run_dir, g)
        .iter()
        .enumerate()
        .map(|(j, f)| Mirror::open(&f.journal, spec, layout, info, j))
        .collect::<Result<Vec<_>>>()?;
    let mut report = BridgeReport { side: "learner".into(), ..Default::default() };
    let mut last_weights: Option<LinkWeights> = None;
    let (mut acked, mut status) = (LinkAck::default(), Latest::<LearnerStatus>::default());
    let (mut last_ack, mut last_connect) = (Instant::now(), Instant::now());
    let mut last_resend = Instant::now();
    let mut done_at: Option<Instant> = None;
    loop {
        if ports::stop_requested(node, Duration::ZERO) {
            break;
        }
        let mut busy = false;
        while let Ok(Some(q)) = queries.try_recv() {
            q.reply(q.key_expr().clone(), run_info.clone())
                .wait()
                .map_err(|e| anyhow::anyhow!("reply run info: {e}"))?;
        }
        let mut echo = 0;
        let mut gaps = vec![false; instances];
        for m in drain::<LinkRows>(&rows_in, "journal rows")? {
            ensure!(
                m.protocol == PROTOCOL_VERSION && m.run_id == info.run_id,
                "journal rows of another run or build"
            );
            let j = m.instance as usize;
            ensure!(j < instances, "journal rows of env instance {j}; the graph runs {instances}");
            let out_of_order = report.rows_out_of_order;
            mirrors[j].take(&m, &transitions, &mut report)?;
            gaps[j] |= report.rows_out_of_order > out_of_order;
            echo = m.sent_ns;
            busy = true;
        }
        for s in drain::<EnvStatus>(&env_status_in, "env status")? {
            let j = s.instance as usize;
            ensure!(j < instances, "the status of env instance {j}; the graph runs {instances}");
            ix(env_status[j].send_copy(s), "env status")?;
        }
        for a in drain::<LinkAck>(&sim_ack, "sim ack")? {
            if a.echo_ns > 0 {
                lat.record_ns("weights_round_trip", now_ns().saturating_sub(a.echo_ns));
            }
            acked = a;
        }
        // Weights: every version once; the newest again while the sim host lacks it.
        while let Some(s) = ix(weights.receive(), "receive weights")? {
            let w = LinkWeights {
                protocol: PROTOCOL_VERSION,
                sent_ns: now_ns(),
                header: *s.user_header(),
                flat: s.payload().to_vec(),
            };
            put(&weights_out, &w, "weights")?;
            report.weights_versions += 1;
            last_weights = Some(w);
            last_resend = Instant::now();
            busy = true;
        }
        if let Some(w) = &mut last_weights
            && acked.weights_published_ns != w.header.published_ns
            && last_resend.elapsed() >= RESEND_AFTER
        {
            w.sent_ns = now_ns();
            put(&weights_out, w, "weights")?;
            last_resend = Instant::now();
        }
        status.offer(ports::newest(&learner_status, "learner status")?, &status_out, "learner status")?;
        if echo > 0 || last_ack.elapsed() >= LINK_ACK_EVERY {
            let ack = LinkAck {
                protocol: PROTOCOL_VERSION,
                run_id: info.run_id,
                rows: mirrors.iter().map(|m| m.rows).collect(),
                echo_ns: echo,
                gaps,
                ..Default::default()
            };
            put(&ack_out, &ack, "ack")?;
            last_ack = Instant::now();
        }
        // A restarted learner's subscriber is connected (and handed the history) only by
        // a send or an explicit update.
        if last_connect.elapsed() >= CONNECT_EVERY {
            ix(transitions.update_connections(), "update transition connections")?;
            last_connect = Instant::now();
        }
        if status.value.is_some_and(|s| s.phase == phase::DONE) {
            let since = *done_at.get_or_insert_with(Instant::now);
            if acked.learner_phase == phase::DONE {
                report.finished = true;
                break;
            }
            if since.elapsed() >= DONE_GRACE {
                break;
            }
        }
        if !busy {
            ports::stop_requested(node, Duration::from_micros(200));
        }
    }
    Ok(report)
}

/// The learner host's copy of one env instance's journal, and the transitions it
/// publishes from it.
struct Mirror {
    file: std::fs::File,
    spec: EnvSpec,
    layout: TransitionLayout,
    run_id: u64,
    instance: usize,
    /// Env instances of the graph: row r of this journal is the run's step
    /// `r · instances + instance`.
    instances: usize,
    /// Rows held: the next row to take.
    rows: u64,
    episode: u64,
    step: u64,
}

impl Mirror {
    /// The journal at `path` (a restarted bridge picks up what its predecessor took; a
    /// torn last row is cut).
    fn open(
        path: &Path,
        spec: &EnvSpec,
        layout: TransitionLayout,
        info: &RunInfo,
        instance: usize,
    ) -> Result<Self> {
        let (mut episode, mut step) = (0, 0);
        let rows = read_journal(spec, path, None, |row| {
            step += 1;
            if row.terminal || row.truncated {
                (episode, step) = (episode + 1, 0);
            }
            Ok(())
        })?;
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("open {}", path.display()))?;
        file.set_len((rows * journal_row_bytes(spec)) as u64)
            .with_context(|| format!("trim {}", path.display()))?;
        Ok(Mirror {
            file,
            spec: spec.clone(),
            layout,
            run_id: info.run_id,
            instance,
            instances: info.graph.env_instances,
            rows: rows as u64,
            episode,
            step,
        })
    }

    /// Each row that is the next one: published to the learner, then journaled (a crash
    /// between the two makes the resend publish it again, which the learner skips, never
    /// lose it).
    fn take(
        &mut self,
        m: &LinkRows,
        transitions: &Publisher<Ipc, [f32], TransitionHeader>,
        report: &mut BridgeReport,
    ) -> Result<()> {
        let mut seq = m.first;
        parse_journal_rows(&self.spec, &m.rows, |row, bytes| {
            if seq < self.rows {
                report.rows_repeated += 1;
            } else if seq > self.rows {
                report.rows_out_of_order += 1;
            } else {
                let mut sample = ix(transitions.loan_slice_uninit(self.layout.len()), "loan transition")?;
                let run_step = seq * self.instances as u64 + self.instance as u64;
                let stamp = Stamp::new(self.run_id, 0, self.episode, self.step, run_step);
                // The journal does not record which actions were the deadline's.
                *sample.user_header_mut() =
                    TransitionHeader::new(stamp, self.layout, row.terminal, row.truncated, 0, self.instance);
                let data = self.layout.from_journal_row(row);
                ix(sample.write_from_slice(&data).send(), "send transition")?;
                self.file.write_all(bytes).context("append to the learner host's journal")?;
                self.rows += 1;
                report.rows += 1;
                self.step += 1;
                if row.terminal || row.truncated {
                    (self.episode, self.step) = (self.episode + 1, 0);
                }
            }
            seq += 1;
            Ok(())
        })?;
        Ok(())
    }
}

/// The sim host: the env's journal rows out (from the learner host's ack on), env status
/// out; weights and learner status in, published to the actors and the env.
fn sim_side(
    run_dir: &Path,
    info: &RunInfo,
    spec: &EnvSpec,
    z: &zenoh::Session,
    node: &Node<Ipc>,
    lat: &mut Latency,
) -> Result<BridgeReport> {
    let (topics, link) = (Topics::of(info), Link::new(info.run_id));
    let weights_service = ports::weights(node, &topics, spec.n_agents())?;
    let mut weights: Option<Publisher<Ipc, [f32], WeightsHeader>> = None;
    let learner_status =
        ix(ports::learner_status(node, &topics)?.publisher_builder().create(), "learner status")?;
    let instances = info.graph.env_instances;
    let env_status = (0..instances)
        .map(|j| ix(ports::env_status(node, &topics, j)?.subscriber_builder().create(), "env status"))
        .collect::<Result<Vec<_>>>()?;
    let rows_out = publisher(z, link.rows())?;
    let status_out = publisher(z, link.env_status())?;
    let ack_out = publisher(z, link.ack(Side::Sim))?;
    let weights_in = subscriber(z, link.weights())?;
    let status_in = subscriber(z, link.learner_status())?;
    let learner_ack = subscriber(z, link.ack(Side::Learner))?;
    let mut outboxes: Vec<Outbox> = EnvFiles::all(run_dir, &info.graph)
        .into_iter()
        .map(|f| Outbox::new(Journal { path: f.journal, file: None, row_bytes: journal_row_bytes(spec) }))
        .collect();

    let mut report = BridgeReport { side: "sim".into(), ..Default::default() };
    let (mut taken, mut learner_phase) = (WeightsHeader::default(), phase::STARTING);
    let mut env: Vec<Latest<EnvStatus>> = (0..instances).map(|_| Latest::default()).collect();
    let mut pending = None::<LearnerStatus>;
    let (mut last_ack, mut last_connect) = (Instant::now(), Instant::now());
    let mut done_at: Option<Instant> = None;
    loop {
        if ports::stop_requested(node, Duration::ZERO) {
            break;
        }
        let mut busy = false;
        for a in drain::<LinkAck>(&learner_ack, "learner ack")? {
            if a.echo_ns > 0 {
                lat.record_ns("rows_round_trip", now_ns().saturating_sub(a.echo_ns));
            }
            ensure!(
                a.rows.len() == instances,
                "the learner host acks {} env instances, not {instances}",
                a.rows.len()
            );
            for (j, o) in outboxes.iter_mut().enumerate() {
                o.on_ack(a.rows[j], a.gaps.get(j).copied().unwrap_or(false), &mut report);
            }
        }
        for o in &mut outboxes {
            o.resend_if_stalled(&mut report);
        }
        let mut echo = 0;
        for w in drain::<LinkWeights>(&weights_in, "weights")? {
            let h = w.header;
            ensure!(
                h.protocol == PROTOCOL_VERSION && h.run_id == info.run_id,
                "weights of another run or build"
            );
            echo = w.sent_ns;
            if h.published_ns == taken.published_ns {
                continue; // a resend of what the actors already have
            }
            if weights.is_none() {
                weights = Some(ix(
                    weights_service
                        .publisher_builder()
                        .initial_max_slice_len(w.flat.len())
                        .allocation_strategy(AllocationStrategy::Static)
                        .create(),
                    "weights publisher",
                )?);
            }
            let p = weights.as_ref().expect("just made");
            let mut sample = ix(p.loan_slice_uninit(w.flat.len()), "loan weights sample")?;
            *sample.user_header_mut() = h;
            ix(sample.write_from_slice(&w.flat).send(), "send weights")?;
            if taken.version > 0 && h.version > taken.version + 1 {
                report.weights_versions_skipped += h.version - taken.version - 1;
            }
            report.weights_versions += 1;
            taken = h;
            busy = true;
        }
        if let Some(s) = drain::<LearnerStatus>(&status_in, "learner status")?.pop() {
            pending = Some(s);
        }
        // A status is relayed once this host's actors have the weights it names, as on
        // one machine, where the learner publishes before it reports: otherwise the env
        // would start the online phase before the actors can act.
        if let Some(s) = pending
            && (s.weights_version == 0 || taken.version >= s.weights_version || s.phase == phase::DONE)
        {
            ix(learner_status.send_copy(s), "learner status")?;
            learner_phase = s.phase;
            pending = None;
        }
        for (latest, sub) in env.iter_mut().zip(&env_status) {
            latest.offer(ports::newest(sub, "env status")?, &status_out, "env status")?;
        }
        for (j, o) in outboxes.iter_mut().enumerate() {
            busy |= o.send(&rows_out, info.run_id, j, &mut report)?;
        }
        if echo > 0 || last_ack.elapsed() >= LINK_ACK_EVERY {
            let ack = LinkAck {
                protocol: PROTOCOL_VERSION,
                run_id: info.run_id,
                weights_version: taken.version,
                weights_published_ns: taken.published_ns,
                learner_phase,
                echo_ns: echo,
                ..Default::default()
            };
            put(&ack_out, &ack, "ack")?;
            last_ack = Instant::now();
        }
        // A restarted actor is handed the newest weights from the history only once the
        // publisher updates its connections.
        if let Some(p) = &weights
            && last_connect.elapsed() >= CONNECT_EVERY
        {
            ix(p.update_connections(), "update weights connections")?;
            last_connect = Instant::now();
        }
        // Once the learner is done, this host's env and supervisor have been told; the
        // learner host hears so from the acks of the next moments.
        if learner_phase == phase::DONE {
            let since = *done_at.get_or_insert_with(Instant::now);
            report.finished = true;
            if since.elapsed() >= 4 * LINK_ACK_EVERY {
                break;
            }
        }
        if !busy {
            ports::stop_requested(node, Duration::from_micros(200));
        }
    }
    Ok(report)
}

/// The sim host's stream of one env instance's journal rows to the learner host: where
/// the learner host's ack stands and what has been sent past it.
struct Outbox {
    journal: Journal,
    /// The next row to send; none before the learner host has said where it stands.
    next: Option<u64>,
    acked: u64,
    acked_at: Instant,
    rewound: Instant,
}

impl Outbox {
    fn new(journal: Journal) -> Self {
        let now = Instant::now();
        Outbox { journal, next: None, acked: 0, acked_at: now, rewound: now - REWIND_AT_MOST_EVERY }
    }

    /// The learner host holds `rows` rows of this journal, and saw a gap past them.
    fn on_ack(&mut self, rows: u64, gap: bool, report: &mut BridgeReport) {
        if rows > self.acked || self.next.is_none() {
            self.acked_at = Instant::now();
        }
        self.acked = rows;
        self.next = Some(self.next.map_or(rows, |n| n.max(rows)));
        // The learner host skipped rows past a gap: send again from its ack at once (once
        // per round trip or so; later gap reports of the same gap are stale).
        if gap
            && let Some(n) = self.next
            && n > rows
            && self.rewound.elapsed() >= REWIND_AT_MOST_EVERY
        {
            report.rows_resent += n - rows;
            self.next = Some(rows);
            (self.acked_at, self.rewound) = (Instant::now(), Instant::now());
        }
    }

    /// Rows are out past an ack that has not moved for [`RESEND_AFTER`]: send again.
    fn resend_if_stalled(&mut self, report: &mut BridgeReport) {
        if let Some(n) = self.next
            && n > self.acked
            && self.acked_at.elapsed() >= RESEND_AFTER
        {
            report.rows_resent += n - self.acked;
            self.next = Some(self.acked);
            self.acked_at = Instant::now();
        }
    }

    /// Sends the next rows the env has journaled, if any; whether it sent.
    fn send(
        &mut self,
        out: &zenoh::pubsub::Publisher<'_>,
        run_id: u64,
        instance: usize,
        report: &mut BridgeReport,
    ) -> Result<bool> {
        let Some(n) = self.next else { return Ok(false) };
        let have = self.journal.rows()?;
        if n >= have {
            return Ok(false);
        }
        if n == self.acked {
            self.acked_at = Instant::now(); // rows are outstanding from now on
        }
        let k = (have - n).min(ROWS_PER_MESSAGE as u64);
        let rows = self.journal.read(n, k)?;
        let m = LinkRows {
            protocol: PROTOCOL_VERSION,
            run_id,
            instance: instance as u32,
            first: n,
            sent_ns: now_ns(),
            rows,
        };
        put(out, &m, "journal rows")?;
        report.rows += k;
        self.next = Some(n + k);
        Ok(true)
    }
}

/// The env's rollout journal, read by row range.
struct Journal {
    path: std::path::PathBuf,
    file: Option<std::fs::File>,
    row_bytes: usize,
}

impl Journal {
    /// Whole rows the env has written so far (0 before it has made the file).
    fn rows(&self) -> Result<u64> {
        match std::fs::metadata(&self.path) {
            Ok(m) => Ok(m.len() / self.row_bytes as u64),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
            Err(e) => Err(e).with_context(|| format!("stat {}", self.path.display())),
        }
    }

    /// Rows `first .. first + k`, which the env has written whole.
    fn read(&mut self, first: u64, k: u64) -> Result<Vec<u8>> {
        if self.file.is_none() {
            let f =
                std::fs::File::open(&self.path).with_context(|| format!("open {}", self.path.display()))?;
            self.file = Some(f);
        }
        let f = self.file.as_ref().expect("just opened");
        let mut buf = vec![0u8; k as usize * self.row_bytes];
        f.read_exact_at(&mut buf, first * self.row_bytes as u64)
            .with_context(|| format!("read rows {first}..{} of {}", first + k, self.path.display()))?;
        Ok(buf)
    }
}

/// The run's `run.json` from the learner host's bridge, as the sim host's `macflow host`
/// asks for it; waits as long as that host is not up, calling `waiting` each second.
pub fn query_run_info(
    host: &HostSpec,
    graph_name: &str,
    mut waiting: impl FnMut(Duration),
) -> Result<RunInfo> {
    let z = open_session(host)?;
    let start = Instant::now();
    let key = Link::run_info(graph_name);
    let info = loop {
        let replies = z
            .get(key.clone())
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(|e| anyhow::anyhow!("query {key}: {e}"))?;
        let mut got = None;
        while let Ok(r) = replies.recv() {
            if let Ok(s) = r.result() {
                got = Some(s.payload().to_bytes().to_vec());
            }
        }
        if let Some(bytes) = got {
            break serde_json::from_slice::<RunInfo>(&bytes)
                .with_context(|| format!("{key}: not a run.json"))?;
        }
        std::thread::sleep(Duration::from_millis(500));
        waiting(start.elapsed());
    };
    let _ = z.close().wait();
    Ok(info)
}
