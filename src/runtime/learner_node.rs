//! Learner process: the offline phase on the dataset (the algorithm's own update, e.g.
//! MAC-Flow's Algorithm 1), then the online phase with the same update on a replay buffer
//! the env's transitions fill (paper appendix E; offline data can be mixed in), publishing
//! weights every `publish_every` updates.
//!
//! A receiver thread (its own iceoryx2 node) moves transitions into a crossbeam channel,
//! so the trainer never waits on IPC. The learner checkpoints atomically every
//! `checkpoint_every` updates; restarted with `resume`, it continues from the checkpoint
//! and refills its buffer from the transitions the service keeps in its history.
use super::graph::RunInfo;
use super::latency::Recorder as Latency;
use super::messages::{LearnerStatus, PROTOCOL_VERSION, Topics, TransitionHeader, TransitionLayout, phase};
use super::ports::{self, ix};
use super::replay::ReplayBuffer;
use super::weights::WeightsPublisher;
use crate::algo::{self, Algorithm, checkpoint};
use crate::data::Dataset;
use crate::data::batch::DatasetSampler;
use crate::env::{EnvOptions, make_env};
use crate::eval::{EvalResult, evaluate};
use crate::fsutil::atomic_write;
use anyhow::{Context, Result, bail, ensure};
use crossbeam::channel::{Receiver, RecvTimeoutError, bounded};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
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
}

pub fn run(run_dir: &Path, resume: bool) -> Result<LearnerReport> {
    let info = RunInfo::load(run_dir)?;
    let g = info.graph.clone();
    let p = &g.phases;
    let topics = Topics::new(info.run_id);
    let node = ports::node(&format!("macflow-{:x}-learner", info.run_id))?;
    let mut eval_env = make_env(&g.env, &EnvOptions { agent_obsk: g.agent_obsk })?;
    let spec = eval_env.spec().clone();
    let overrides = g.algo_overrides()?;
    let mut algo = algo::make(&g.algo, &spec, g.device()?, g.seed, overrides.as_ref())?;
    let ckpt = run_dir.join("checkpoint.safetensors");
    let optim_path = run_dir.join("optimizer_state.safetensors");
    let state_path = run_dir.join("learner_state.json");
    let mut state = LearnerState::default();
    let resumed = resume && state_path.exists();
    let mut optimizer_restored = false;
    if resumed {
        let text = std::fs::read_to_string(&state_path)?;
        state = serde_json::from_str(&text).with_context(|| format!("{}", state_path.display()))?;
        algo.load(&ckpt).context("resume from the last checkpoint")?;
        let updates = (state.offline_updates + state.online_updates) as u64;
        algo.resume_at(updates);
        let restored = optim_path.exists()
            && checkpoint::load_optimizers(&mut algo.optimizers_mut(), updates, &optim_path)?;
        if !restored {
            eprintln!(
                "learner: no optimizer state for update {updates} in {}: Adam moments restart from zero",
                optim_path.display()
            );
        }
        optimizer_restored = restored;
    }
    let deployed = algo.deployed_weights()?;
    let mut weights =
        WeightsPublisher::new(&node, &topics, info.run_id, deployed.flat.len(), spec.n_agents())?;
    weights.resume_from(state.weights_version);
    let status_pub =
        ix(ports::learner_status(&node, &topics)?.publisher_builder().create(), "learner status")?;
    let mut lat = Latency::open(run_dir, "learner")?;
    let mut rng =
        ChaCha8Rng::seed_from_u64(g.seed ^ 0x1EA2 ^ (state.offline_updates + state.online_updates) as u64);
    let dataset = match &info.dataset {
        Some(path) => Some(Dataset::load_for(path, &spec)?),
        None => None,
    };
    let sampler = dataset.as_ref().map(DatasetSampler::new).transpose()?;
    let mut status = LearnerStatus { run_id: info.run_id, phase: phase::OFFLINE, ..Default::default() };
    let mut interrupted = false;
    // Three atomic writes; the optimizer file is tagged with its update count, so a crash
    // between them leaves at worst an unused optimizer file (moments restart), never a
    // mismatched one.
    let checkpoint = |algo: &dyn Algorithm, state: &LearnerState| -> Result<()> {
        let updates = (state.offline_updates + state.online_updates) as u64;
        checkpoint::save_optimizers(&algo.optimizers(), updates, &optim_path)?;
        algo.save(&ckpt)?;
        atomic_write(&state_path, serde_json::to_string_pretty(state)?.as_bytes())
    };

    // Offline phase.
    while state.offline_updates < p.offline_steps {
        if ports::stop_requested(&node, Duration::ZERO) {
            interrupted = true;
            break;
        }
        let sampler = sampler.as_ref().context("offline_steps > 0 needs a dataset")?;
        let batch = sampler.sample(p.batch_size, &mut rng);
        let t0 = Instant::now();
        let m = crate::nn::on_compute_pool(|| algo.update(&batch, &mut rng))?;
        lat.record_ns("offline_update", t0.elapsed().as_nanos() as u64);
        if let Some((k, v)) = m.iter().find(|(_, v)| !v.is_finite()) {
            bail!("offline training diverged at update {}: {k} = {v}", state.offline_updates + 1);
        }
        state.offline_updates += 1;
        status.updates = 0;
        if state.offline_updates.is_multiple_of(50) {
            status.transitions_received = state.offline_updates as u64;
            ix(status_pub.send_copy(status), "learner status")?;
        }
        if state.offline_updates.is_multiple_of(p.checkpoint_every) {
            checkpoint(algo.as_ref(), &state)?;
        }
    }
    let eval_seed = g.seed.wrapping_add(1_000_000);
    if state.eval_before.is_none() && !interrupted {
        state.eval_before = Some(evaluate(algo.as_ref(), eval_env.as_mut(), p.eval_episodes, eval_seed)?);
        checkpoint(algo.as_ref(), &state)?;
    }

    // Online phase.
    let publish = |weights: &mut WeightsPublisher,
                   algo: &dyn Algorithm,
                   updates: u64,
                   lat: &mut Latency|
     -> Result<u64> {
        let t0 = Instant::now();
        let w = algo.deployed_weights()?;
        let export = t0.elapsed();
        let t1 = Instant::now();
        let v = weights.publish(&w, updates)?;
        lat.record_ns("weights_export", export.as_nanos() as u64);
        lat.record_ns("weights_publish", t1.elapsed().as_nanos() as u64);
        Ok(v)
    };
    let n = spec.n_agents();
    let (o, a) = (spec.max_obs_dim(), spec.max_action_width());
    let layout = TransitionLayout { n, o, a, k: if spec.is_discrete() { a } else { 0 } };
    let dims = crate::data::Dims { t: 0, n, o, a, s: spec.state_dim, k: layout.k };
    let mut replay = ReplayBuffer::new(layout, dims, p.replay_capacity);
    let stop = Arc::new(AtomicBool::new(false));
    let (rx, receiver) = spawn_receiver(&info, layout, stop.clone())?;
    let mut seen = vec![false; p.online_steps];
    let (mut received, mut duplicates) = (0u64, 0u64);
    let mut env_finished = false;
    let online_start = Instant::now();
    let updates_at_start = state.online_updates;
    let mut last_connect = Instant::now();
    if !interrupted {
        state.weights_version = publish(&mut weights, algo.as_ref(), state.online_updates as u64, &mut lat)?;
        status.phase = phase::ONLINE;
        let env_status = ix(ports::env_status(&node, &topics)?.subscriber_builder().create(), "env status")?;
        loop {
            if ports::stop_requested(&node, Duration::ZERO) {
                interrupted = true;
                break;
            }
            let min_len = p.batch_size.min(p.learning_starts.max(1));
            let update_due = |replay: &ReplayBuffer, received: u64, updates: usize| {
                replay.len() >= min_len && (updates as u64) < p.updates_owed(received)
            };
            // Take every transition that has arrived; in lockstep, one, and only once the
            // updates owed to those before it are done.
            let mut wait = Duration::from_millis(if env_finished { 0 } else { 1 });
            while !(p.lockstep && update_due(&replay, received, state.online_updates)) {
                match rx.recv_timeout(wait) {
                    Ok((h, data)) => {
                        let seq = h.stamp.seq as usize;
                        ensure!(seq < seen.len(), "transition {seq} beyond online_steps {}", seen.len());
                        if std::mem::replace(&mut seen[seq], true) {
                            duplicates += 1;
                        } else {
                            received += 1;
                            replay.push(&data, h.terminal != 0);
                        }
                        wait = Duration::ZERO;
                    }
                    Err(RecvTimeoutError::Timeout) => break,
                    Err(RecvTimeoutError::Disconnected) => bail!("the transition receiver stopped"),
                }
            }
            while let Some(s) = ix(env_status.receive(), "env status")? {
                env_finished |= s.finished != 0;
            }
            if update_due(&replay, received, state.online_updates) {
                let batch =
                    replay.sample(p.batch_size, sampler.as_ref().map(|s| (s, p.offline_fraction)), &mut rng);
                let t0 = Instant::now();
                let m = crate::nn::on_compute_pool(|| algo.update(&batch, &mut rng))?;
                lat.record_ns("online_update", t0.elapsed().as_nanos() as u64);
                if let Some((k, v)) = m.iter().find(|(_, v)| !v.is_finite()) {
                    bail!("online training diverged at update {}: {k} = {v}", state.online_updates + 1);
                }
                state.online_updates += 1;
                if state.online_updates.is_multiple_of(p.publish_every) {
                    state.weights_version =
                        publish(&mut weights, algo.as_ref(), state.online_updates as u64, &mut lat)?;
                }
                if state.online_updates.is_multiple_of(p.checkpoint_every) {
                    checkpoint(algo.as_ref(), &state)?;
                }
            } else if env_finished && received as usize >= p.online_steps {
                break;
            }
            if last_connect.elapsed() >= CONNECT_EVERY {
                weights.connect_new_subscribers()?;
                last_connect = Instant::now();
            }
            status.updates = state.online_updates as u64;
            status.weights_version = state.weights_version;
            status.transitions_received = received;
            ix(status_pub.send_copy(status), "learner status")?;
        }
    }
    stop.store(true, Ordering::Relaxed);
    let _ = receiver.join();
    let online_seconds = online_start.elapsed().as_secs_f64();
    let eval_after = if interrupted {
        None
    } else {
        Some(evaluate(algo.as_ref(), eval_env.as_mut(), p.eval_episodes, eval_seed)?)
    };
    checkpoint(algo.as_ref(), &state)?;
    lat.save()?;
    status.phase = phase::DONE;
    status.eval_done = eval_after.is_some() as u32;
    status.eval_return = eval_after.as_ref().map_or(f64::NAN, |e| e.mean_return);
    ix(status_pub.send_copy(status), "learner status")?;
    let report = LearnerReport {
        offline_updates: state.offline_updates,
        online_updates: state.online_updates,
        weights_version: state.weights_version,
        eval_before: state.eval_before.clone(),
        eval_after,
        transitions_received: received,
        duplicate_transitions: duplicates,
        updates_per_second_online: (state.online_updates - updates_at_start) as f64
            / online_seconds.max(1e-9),
        interrupted,
        resumed,
        optimizer_state_restored: optimizer_restored,
    };
    atomic_write(&run_dir.join("learner_report.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    Ok(report)
}

type Transition = (TransitionHeader, Vec<f32>);

/// How often a waiting publisher connects new subscribers (restarted processes), which
/// then receive the service's history.
pub const CONNECT_EVERY: Duration = Duration::from_millis(10);

/// The receiver thread: its own node and subscriber (iceoryx2 ports stay on the thread
/// that made them), forwarding each transition's header and a copy of its payload.
fn spawn_receiver(
    info: &RunInfo,
    layout: TransitionLayout,
    stop: Arc<AtomicBool>,
) -> Result<(Receiver<Transition>, std::thread::JoinHandle<Result<()>>)> {
    let (tx, rx) = bounded::<Transition>(65_536);
    let (run_id, history) =
        (info.run_id, super::env_node::transition_history(info.graph.phases.online_steps));
    let (ready_tx, ready_rx) = bounded::<Result<()>>(1);
    let handle = std::thread::spawn(move || -> Result<()> {
        let setup = (|| {
            let node = ports::node(&format!("macflow-{run_id:x}-learner-rx"))?;
            let topics = Topics::new(run_id);
            let sub = ix(
                ports::transitions(&node, &topics, history)?.subscriber_builder().create(),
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
                ensure!(
                    h.stamp.protocol == PROTOCOL_VERSION && h.stamp.run_id == run_id,
                    "foreign transition"
                );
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
