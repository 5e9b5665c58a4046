//! `macflow bench ipc`: the decision round trip of the runtime's messages (observation
//! out to every agent, every action back) through iceoryx2 and, in the same harness, a
//! Unix-domain datagram socket baseline, under every wait strategy, with the machine as
//! oversubscribed as a real run (one echo process per agent plus busy "learner"
//! processes). The echo actors do no inference, so the figure is the IPC overhead per
//! decision. Also the time to publish the paper-sized weights sample to 1 and to N
//! subscribers.
use super::messages::{ActionMsg, MAX_ACTION, Observation, Stamp, Topics, now_ns};
use super::ports::{self, ix};
use super::wait::{WaitStrategy, Waiter, Waker};
use super::weights::{WeightsPublisher, WeightsSubscriber};
use anyhow::{Context, Result, bail};
use hdrhistogram::Histogram;
use serde::Serialize;
use std::collections::BTreeMap;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct IpcBenchOptions {
    pub agents: usize,
    pub rounds: usize,
    /// Busy processes competing for the cores (the learner of a real run).
    pub load: usize,
    /// Their nice value: whether a learner that yields to the env and the actors would
    /// shorten the rounds (measured: it does not, README).
    pub load_nice: i32,
    pub spin_us: u64,
    pub default_strategy: WaitStrategy,
}

#[derive(Clone, Debug, Serialize)]
pub struct Figure {
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    /// p50 of each agent.
    pub per_agent_p50_us: Vec<f64>,
    /// The two hops of a round trip, over all agents: the observation's, from the env's
    /// send to the actor's receive, and the action's, from the actor's send to the env's
    /// receive (an agent's action can wait there while the env is not running).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub observation_hop_p50_us: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_hop_p50_us: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct IpcReport {
    pub agents: usize,
    pub rounds: usize,
    pub load_processes: usize,
    pub load_nice: i32,
    pub cores: usize,
    pub default_strategy: &'static str,
    /// The default strategy's figures.
    pub iceoryx2: Figure,
    pub uds: Figure,
    /// Every strategy, per transport.
    pub strategies: BTreeMap<String, BTreeMap<&'static str, Figure>>,
    /// Loan + copy + send of one weights sample of `weights_bytes`, by subscriber count.
    pub weights_bytes: usize,
    pub weights_publish_us: BTreeMap<String, Figure>,
}

/// Which transport an echo process serves.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Transport {
    Iceoryx2,
    Uds,
}

impl Transport {
    fn name(self) -> &'static str {
        match self {
            Transport::Iceoryx2 => "iceoryx2",
            Transport::Uds => "uds",
        }
    }
}

impl std::str::FromStr for Transport {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "iceoryx2" => Ok(Transport::Iceoryx2),
            "uds" => Ok(Transport::Uds),
            _ => bail!("unknown transport '{s}' (iceoryx2, uds)"),
        }
    }
}

pub fn run(opts: &IpcBenchOptions) -> Result<IpcReport> {
    anyhow::ensure!(opts.agents > 0 && opts.rounds > 0, "--agents and --rounds must be positive");
    anyhow::ensure!(
        (0..=19).contains(&opts.load_nice),
        "--load-nice must be in 0..=19, got {}",
        opts.load_nice
    );
    let exe = std::env::current_exe()?;
    let dir = tempfile::tempdir()?;
    let burners: Vec<Child> = (0..opts.load)
        .map(|_| {
            Command::new(&exe)
                .args(["bench", "ipc-echo", "--burn", "--nice", &opts.load_nice.to_string()])
                .stdout(Stdio::null())
                .spawn()
                .context("start a load process")
        })
        .collect::<Result<_>>()?;
    let _burners = KillOnDrop(burners);
    let mut strategies: BTreeMap<String, BTreeMap<&'static str, Figure>> = BTreeMap::new();
    for transport in [Transport::Iceoryx2, Transport::Uds] {
        for strategy in WaitStrategy::ALL {
            let fig = round_trips(&exe, dir.path(), transport, strategy, opts)
                .with_context(|| format!("{} with {}", transport.name(), strategy.name()))?;
            strategies.entry(transport.name().to_string()).or_default().insert(strategy.name(), fig);
        }
    }
    // The echo processes are gone; their wake-up words are unheld now.
    super::futex::remove_stale();
    let pick = |t: &str| strategies[t][opts.default_strategy.name()].clone();
    let (weights_bytes, weights_publish_us) = weights_publish(opts.agents)?;
    Ok(IpcReport {
        agents: opts.agents,
        rounds: opts.rounds,
        load_processes: opts.load,
        load_nice: opts.load_nice,
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        default_strategy: opts.default_strategy.name(),
        iceoryx2: pick("iceoryx2"),
        uds: pick("uds"),
        strategies,
        weights_bytes,
        weights_publish_us,
    })
}

struct KillOnDrop(Vec<Child>);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn histogram() -> Histogram<u64> {
    Histogram::<u64>::new_with_bounds(1, 100_000_000, 3).expect("bounds")
}

fn p50_us(h: &Histogram<u64>) -> f64 {
    h.value_at_quantile(0.5) as f64 / 1000.0
}

/// What the recorded rounds measured, in ns.
struct Recorded {
    /// Per agent: observation sent to action received, less the actor's inference.
    round_trip: Vec<Histogram<u64>>,
    observation_hop: Histogram<u64>,
    action_hop: Histogram<u64>,
}

impl Recorded {
    fn new(agents: usize) -> Self {
        Recorded {
            round_trip: (0..agents).map(|_| histogram()).collect(),
            observation_hop: histogram(),
            action_hop: histogram(),
        }
    }

    /// Agent `i`'s answer `m`, received at `now`, to the observation sent at `sent`.
    fn add(&mut self, i: usize, sent: u64, m: &ActionMsg, now: u64) {
        self.round_trip[i].saturating_record(now.saturating_sub(sent).saturating_sub(m.inference_ns).max(1));
        self.observation_hop.saturating_record(m.obs_received_ns.saturating_sub(sent).max(1));
        self.action_hop.saturating_record(now.saturating_sub(m.stamp.sent_ns).max(1));
    }

    fn figure(&self) -> Figure {
        let mut all = histogram();
        for h in &self.round_trip {
            all.add(h).expect("same bounds");
        }
        Figure {
            per_agent_p50_us: self.round_trip.iter().map(p50_us).collect(),
            observation_hop_p50_us: Some(p50_us(&self.observation_hop)),
            action_hop_p50_us: Some(p50_us(&self.action_hop)),
            ..figure(&all)
        }
    }
}

/// The quantiles of one histogram of ns (no per-agent or per-hop figures).
fn figure(h: &Histogram<u64>) -> Figure {
    Figure {
        p50_us: p50_us(h),
        p90_us: h.value_at_quantile(0.9) as f64 / 1000.0,
        p99_us: h.value_at_quantile(0.99) as f64 / 1000.0,
        max_us: h.max() as f64 / 1000.0,
        per_agent_p50_us: vec![p50_us(h)],
        observation_hop_p50_us: None,
        action_hop_p50_us: None,
    }
}

/// One configuration: `agents` echo processes, `rounds` decision rounds after a warm-up.
fn round_trips(
    exe: &Path,
    dir: &Path,
    t: Transport,
    s: WaitStrategy,
    opts: &IpcBenchOptions,
) -> Result<Figure> {
    let run_id: u64 = rand::random();
    let n = opts.agents;
    let echoes: Vec<Child> = (0..n)
        .map(|i| {
            Command::new(exe)
                .args(["bench", "ipc-echo", "--transport", t.name(), "--strategy", s.name()])
                .args([
                    "--agent",
                    &i.to_string(),
                    "--run-id",
                    &run_id.to_string(),
                    // As the runtime's actors: `hybrid` spins on the env's side only.
                    "--spin-us",
                    "0",
                ])
                .arg("--dir")
                .arg(dir)
                .stdout(Stdio::null())
                .spawn()
                .context("start an echo process")
        })
        .collect::<Result<_>>()?;
    let _echoes = KillOnDrop(echoes);
    let mut side = EnvSide::new(t, s, run_id, n, dir, opts.spin_us)?;
    let mut recorded = Recorded::new(n);
    let warmup = 100;
    let mut seq = 0u64;
    let started = Instant::now();
    // Echo processes start at their own pace: repeat the first round until all answer.
    while !side.round(seq, Duration::from_millis(200), None)? {
        if started.elapsed() > Duration::from_secs(60) {
            bail!("echo processes did not answer within 60 s");
        }
        seq += 1;
    }
    for r in 0..warmup + opts.rounds {
        seq += 1;
        let rec = (r >= warmup).then_some(&mut recorded);
        if !side.round(seq, Duration::from_secs(10), rec)? {
            bail!("round {seq}: an echo process did not answer within 10 s");
        }
    }
    Ok(recorded.figure())
}

/// The env's end of the harness.
enum EnvSide {
    Ice {
        _node: iceoryx2::node::Node<ports::Ipc>,
        obs: Vec<iceoryx2::port::publisher::Publisher<ports::Ipc, Observation, ()>>,
        wake: Box<Waker>,
        act: Vec<iceoryx2::port::subscriber::Subscriber<ports::Ipc, ActionMsg, ()>>,
        waiter: Box<Waiter>,
        run_id: u64,
    },
    Uds {
        sock: UnixDatagram,
        peers: Vec<PathBuf>,
        strategy: WaitStrategy,
        spin: Duration,
        run_id: u64,
    },
}

impl EnvSide {
    fn new(t: Transport, s: WaitStrategy, run_id: u64, n: usize, dir: &Path, spin_us: u64) -> Result<Self> {
        let spin = Duration::from_micros(spin_us);
        Ok(match t {
            Transport::Iceoryx2 => {
                let node = ports::node(&format!("macflow-{run_id:x}-bench-env"))?;
                let topics = Topics::new(run_id);
                let mut obs = vec![];
                let wake = Waker::new(&node, s, &topics.observations_ready())?;
                let mut act = vec![];
                for i in 0..n {
                    obs.push(ix(
                        ports::observation(&node, &topics, 0, i)?.publisher_builder().create(),
                        "publisher",
                    )?);
                    act.push(ix(
                        ports::action(&node, &topics, 0, i)?.subscriber_builder().create(),
                        "subscriber",
                    )?);
                }
                let waiter = Waiter::new(&node, s, spin, &topics.action_ready(0))?;
                EnvSide::Ice { _node: node, obs, wake: Box::new(wake), act, waiter: Box::new(waiter), run_id }
            }
            Transport::Uds => {
                let path = dir.join(format!("{run_id:x}-env.sock"));
                let sock = UnixDatagram::bind(&path).with_context(|| format!("bind {}", path.display()))?;
                let peers = (0..n).map(|i| dir.join(format!("{run_id:x}-{i}.sock"))).collect();
                EnvSide::Uds { sock, peers, strategy: s, spin, run_id }
            }
        })
    }

    /// One decision round; records each agent's answer into `rec` if given. Returns false
    /// if some agent did not answer within `timeout`.
    fn round(&mut self, seq: u64, timeout: Duration, mut rec: Option<&mut Recorded>) -> Result<bool> {
        let until = Instant::now() + timeout;
        match self {
            EnvSide::Ice { obs, wake, act, waiter, run_id, .. } => {
                let n = obs.len();
                let mut sent = vec![0u64; n];
                for i in 0..n {
                    let mut m = Observation::new(Stamp::new(*run_id, i, 0, seq, seq), &[0.5; 17], None)?;
                    m.stamp.sent_ns = now_ns();
                    sent[i] = m.stamp.sent_ns;
                    ix(obs[i].send_copy(m), "send")?;
                }
                wake.wake()?;
                let mut missing = n;
                let mut got = vec![false; n];
                let done = waiter.wait_until(until, || {
                    for (i, sub) in act.iter().enumerate() {
                        while let Some(s) = ix(sub.receive(), "receive")? {
                            if s.stamp.seq == seq && !got[i] {
                                got[i] = true;
                                missing -= 1;
                                if let Some(rec) = rec.as_deref_mut() {
                                    rec.add(i, sent[i], &s, now_ns());
                                }
                            }
                        }
                    }
                    Ok((missing == 0).then_some(()))
                })?;
                Ok(done.is_some())
            }
            EnvSide::Uds { sock, peers, strategy, spin, run_id } => {
                let n = peers.len();
                let mut sent = vec![0u64; n];
                for (i, peer) in peers.iter().enumerate() {
                    let mut m = Observation::new(Stamp::new(*run_id, i, 0, seq, seq), &[0.5; 17], None)?;
                    m.stamp.sent_ns = now_ns();
                    sent[i] = m.stamp.sent_ns;
                    // An echo that is not bound yet just misses this round.
                    let _ = sock.send_to(as_bytes(&m), peer);
                }
                let mut missing = n;
                let mut got = vec![false; n];
                let mut buf = [0u8; std::mem::size_of::<ActionMsg>()];
                while missing > 0 {
                    let Some(len) = uds_recv(sock, &mut buf, *strategy, *spin, until)? else {
                        return Ok(false);
                    };
                    if len != buf.len() {
                        continue;
                    }
                    let m: ActionMsg = from_bytes(&buf);
                    let i = m.stamp.agent as usize;
                    if m.stamp.seq == seq && i < n && !got[i] {
                        got[i] = true;
                        missing -= 1;
                        if let Some(rec) = rec.as_deref_mut() {
                            rec.add(i, sent[i], &m, now_ns());
                        }
                    }
                }
                Ok(true)
            }
        }
    }
}

/// Receives one datagram under `strategy`: spinning or yielding on a non-blocking
/// socket, or blocking (after `spin` for hybrid). `None` at `until`.
fn uds_recv(
    sock: &UnixDatagram,
    buf: &mut [u8],
    strategy: WaitStrategy,
    spin: Duration,
    until: Instant,
) -> Result<Option<usize>> {
    let spin_until = Instant::now() + spin;
    loop {
        let now = Instant::now();
        if now >= until {
            return Ok(None);
        }
        let blocking = match strategy {
            WaitStrategy::Spin | WaitStrategy::Yield => false,
            // The socket is its own wake-up: both blocking strategies are a blocking recv.
            WaitStrategy::Event | WaitStrategy::Futex => true,
            WaitStrategy::Hybrid => now >= spin_until,
        };
        sock.set_nonblocking(!blocking)?;
        if blocking {
            sock.set_read_timeout(Some((until - now).max(Duration::from_micros(1))))?;
        }
        match sock.recv(buf) {
            Ok(n) => return Ok(Some(n)),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                match strategy {
                    WaitStrategy::Yield => std::thread::yield_now(),
                    _ => std::hint::spin_loop(),
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.into()),
        }
    }
}

fn as_bytes<T: Copy>(v: &T) -> &[u8] {
    // SAFETY: T is one of this module's #[repr(C)] plain-data messages (no pointers,
    // padding is only ever read back into the same type).
    unsafe { std::slice::from_raw_parts(v as *const T as *const u8, std::mem::size_of::<T>()) }
}

fn from_bytes<T: Copy>(b: &[u8]) -> T {
    assert_eq!(b.len(), std::mem::size_of::<T>());
    // SAFETY: length checked; the bytes were written by `as_bytes` of the same type.
    unsafe { std::ptr::read_unaligned(b.as_ptr() as *const T) }
}

/// The echo process: answers every observation of `agent` at once (no inference).
pub fn echo(
    t: Transport,
    s: WaitStrategy,
    agent: usize,
    run_id: u64,
    dir: &Path,
    spin_us: u64,
) -> Result<()> {
    let spin = Duration::from_micros(spin_us);
    let reply = |obs: &Observation| ActionMsg {
        stamp: Stamp { sent_ns: now_ns(), ..Stamp::new(run_id, agent, 0, obs.stamp.step, obs.stamp.seq) },
        obs_received_ns: now_ns(),
        inference_ns: 0,
        weights_version: 0,
        discrete: -1,
        len: 1,
        action: [0.0; MAX_ACTION],
    };
    match t {
        Transport::Iceoryx2 => {
            let node = ports::node(&format!("macflow-{run_id:x}-bench-echo-{agent}"))?;
            let topics = Topics::new(run_id);
            let sub = ix(
                ports::observation(&node, &topics, 0, agent)?.subscriber_builder().create(),
                "subscriber",
            )?;
            let waiter = Waiter::new(&node, s, spin, &topics.observations_ready())?;
            let publ =
                ix(ports::action(&node, &topics, 0, agent)?.publisher_builder().create(), "publisher")?;
            let waker = Waker::new(&node, s, &topics.action_ready(0))?;
            while !ports::stop_requested(&node, Duration::ZERO) {
                let got = waiter.wait_until(Instant::now() + Duration::from_millis(100), || {
                    Ok(ix(sub.receive(), "receive")?.map(|s| *s))
                })?;
                if let Some(obs) = got {
                    ix(publ.send_copy(reply(&obs)), "send")?;
                    waker.wake()?;
                }
            }
        }
        Transport::Uds => {
            let path = dir.join(format!("{run_id:x}-{agent}.sock"));
            let sock = UnixDatagram::bind(&path).with_context(|| format!("bind {}", path.display()))?;
            let env = dir.join(format!("{run_id:x}-env.sock"));
            let mut buf = [0u8; std::mem::size_of::<Observation>()];
            loop {
                let until = Instant::now() + Duration::from_secs(3600);
                let Some(len) = uds_recv(&sock, &mut buf, s, spin, until)? else { continue };
                if len == buf.len() {
                    let obs: Observation = from_bytes(&buf);
                    let _ = sock.send_to(as_bytes(&reply(&obs)), &env);
                }
            }
        }
    }
    Ok(())
}

/// Publish time of the paper-sized MAC-Flow one-step weights (HalfCheetah 6x1, 512x4)
/// with 1 and with `agents` subscribers (threads with their own nodes, each switching
/// to every new sample as an actor does).
fn weights_publish(agents: usize) -> Result<(usize, BTreeMap<String, Figure>)> {
    let env = crate::env::make_env("halfcheetah-6x1", &Default::default())?;
    let algo = crate::algo::make("macflow", env.spec(), crate::nn::DeviceKind::Flex, 0, None)?;
    let w = algo.deployed_weights()?;
    let mut out = BTreeMap::new();
    for subs in [1, agents] {
        let run_id: u64 = rand::random();
        let node = ports::node(&format!("macflow-{run_id:x}-bench-weights"))?;
        let topics = Topics::new(run_id);
        let mut publisher = WeightsPublisher::new(&node, &topics, run_id, w.flat.len(), agents)?;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let readers: Vec<_> = (0..subs)
            .map(|i| {
                let (stop, topics) = (stop.clone(), topics.clone());
                std::thread::spawn(move || -> Result<()> {
                    let node = ports::node(&format!("macflow-{run_id:x}-bench-reader-{i}"))?;
                    let mut sub = WeightsSubscriber::new(&node, &topics, run_id, agents)?;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        sub.refresh()?;
                        std::thread::sleep(Duration::from_micros(200));
                    }
                    Ok(())
                })
            })
            .collect();
        std::thread::sleep(Duration::from_millis(100));
        let mut h = histogram();
        for k in 0..60 {
            let t0 = Instant::now();
            publisher.publish(&w, k)?;
            if k >= 10 {
                h.saturating_record(t0.elapsed().as_nanos() as u64);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for r in readers {
            r.join().map_err(|_| anyhow::anyhow!("reader thread panicked"))??;
        }
        out.insert(format!("{subs}_subscribers"), figure(&h));
    }
    Ok((w.flat.len() * 4, out))
}

/// A busy loop standing in for the learner's training (`--burn`), at nice value `nice`.
pub fn burn(nice: i32) -> Result<std::convert::Infallible> {
    anyhow::ensure!((0..=19).contains(&nice), "--load-nice {nice} is outside 0..=19");
    // SAFETY: a plain system call on the calling (and only) thread.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) } != 0 {
        bail!("setpriority({nice}): {}", std::io::Error::last_os_error());
    }
    let mut x = 0u64;
    loop {
        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_round_trip_splits_into_its_two_hops() {
        // Observation sent at 1,000 ns, received by the actor at 4,000; the action sent at
        // 9,000 after 2,000 ns of inference, received by the env at 15,000.
        let m = ActionMsg {
            stamp: Stamp { sent_ns: 9_000, ..Stamp::new(1, 0, 0, 0, 0) },
            obs_received_ns: 4_000,
            inference_ns: 2_000,
            weights_version: 0,
            discrete: -1,
            len: 1,
            action: [0.0; MAX_ACTION],
        };
        let mut rec = Recorded::new(2);
        rec.add(1, 1_000, &m, 15_000);
        let f = rec.figure();
        // The histograms keep 3 significant digits.
        let close = |got: f64, want: f64| (got - want).abs() <= 1e-3 * want;
        assert!(close(f.p50_us, 12.0), "15 - 1 µs less 2 µs of inference: {}", f.p50_us);
        assert!(close(f.observation_hop_p50_us.unwrap(), 3.0), "{:?}", f.observation_hop_p50_us);
        assert!(close(f.action_hop_p50_us.unwrap(), 6.0), "{:?}", f.action_hop_p50_us);
        assert!(close(f.per_agent_p50_us[1], 12.0));
        assert_eq!(f.per_agent_p50_us[0], 0.0, "agent 0 recorded nothing");
    }
}
