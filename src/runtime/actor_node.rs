//! Actor process of agent i: subscribes only to agent i's observations and to the
//! weights topic, acts with μ_wi(o_i, z_i) alone (it never sees another agent's
//! observation: decentralized execution), and publishes the action. With several env
//! instances it answers every instance whose observation is waiting in one batched
//! forward pass ([`AgentPolicy::act_batch`]), so the process count stays one per agent.
//!
//! Weights are evaluated in place in the shared-memory sample (or, with
//! `runtime.actor_precision` f16 or int8, in a reduced copy made when a version is taken);
//! a newer version is taken only between decisions, so one action never mixes two versions.
use super::graph::RunInfo;
use super::latency::Recorder as Latency;
use super::messages::{ActionMsg, MAX_ACTION, Observation, Stamp, Topics, now_ns};
use super::ports::{self, Ipc, ix};
use super::wait::{Waiter, Waker};
use super::weights::{WeightsSubscriber, spec_of};
use crate::algo::deploy::{AgentPolicy, Decision};
use crate::env::Action;
use anyhow::{Context, Result, ensure};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use std::path::Path;
use std::time::{Duration, Instant};

/// What one actor process did (also written to `<run>/actor_<i>_report.json`).
#[derive(Debug, serde::Serialize)]
pub struct ActorReport {
    pub agent: usize,
    pub decisions: u64,
    /// Forward passes: one per round, answering every env instance whose observation was
    /// waiting (decisions / passes is the mean batch).
    pub passes: u64,
    pub weights_versions_used: u64,
    pub last_weights_version: u64,
    /// How this actor held the weights (`runtime.actor_precision`).
    pub precision: crate::nn::Precision,
}

/// Agent i's services with one env instance (names and payload types in `messages` and
/// `ports`): its observations in, its actions out, and the instance's wake-up.
struct InstancePorts {
    observations: Subscriber<Ipc, Observation, ()>,
    actions: Publisher<Ipc, ActionMsg, ()>,
    action_ready: Waker,
}

/// Per env instance, the observation last answered (its step number and send time) and
/// the newest one not answered yet, kept until there are weights to answer it with.
struct Inbox {
    answered: Vec<Option<(u64, u64)>>,
    unanswered: Vec<Option<Observation>>,
}

impl Inbox {
    /// Takes what has arrived; whether any observation waits for an answer.
    fn receive(&mut self, instances: &[InstancePorts]) -> Result<bool> {
        for (j, p) in instances.iter().enumerate() {
            while let Some(s) = ix(p.observations.receive(), "receive observation")? {
                // The history sample of an observation already answered is skipped; a
                // restarted env sending the same step again (its journal did not hold it
                // yet) sent it anew, and is answered.
                if self.answered[j] != Some((s.stamp.seq, s.stamp.sent_ns)) {
                    self.unanswered[j] = Some(*s);
                }
            }
        }
        Ok(self.unanswered.iter().any(Option::is_some))
    }

    /// `(instance, observation)` of every observation waiting.
    fn waiting(&self) -> Vec<(usize, Observation)> {
        self.unanswered.iter().enumerate().filter_map(|(j, o)| o.map(|o| (j, o))).collect()
    }

    fn answer(&mut self, instance: usize, obs: &Observation) {
        self.answered[instance] = Some((obs.stamp.seq, obs.stamp.sent_ns));
        self.unanswered[instance] = None;
    }
}

pub fn run(run_dir: &Path, agent: usize) -> Result<ActorReport> {
    let info = RunInfo::load(run_dir)?;
    let g = &info.graph;
    let spec = g.env_spec()?;
    ensure!(agent < spec.n_agents(), "--agent {agent}: {} has {} agents", g.env, spec.n_agents());
    let topics = Topics::of(&info);
    let node = ports::node(&ports::node_name(&info, &format!("actor-{agent}")))?;
    let instances = (0..g.env_instances)
        .map(|j| {
            let observations = ports::observation(&node, &topics, j, agent)?.subscriber_builder().create();
            let actions = ports::action(&node, &topics, j, agent)?.publisher_builder().create();
            Ok(InstancePorts {
                observations: ix(observations, "observation subscriber")?,
                actions: ix(actions, "action publisher")?,
                action_ready: Waker::new(&node, g.runtime.wait, &topics.action_ready(j))?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    // Actors never spin (`hybrid` spins on the env's side only).
    let waiter = Waiter::new(&node, g.runtime.wait, Duration::ZERO, &topics.observations_ready())?;
    let mut weights = WeightsSubscriber::new(&node, &topics, info.run_id, spec.n_agents())?;
    let process = format!("actor_{agent}");
    let mut lat = Latency::open(run_dir, &process)?;
    let mut policy: Option<AgentPolicy> = None;
    let mut report = ActorReport {
        agent,
        decisions: 0,
        passes: 0,
        weights_versions_used: 0,
        last_weights_version: 0,
        precision: g.runtime.actor_precision,
    };
    let n = instances.len();
    let mut inbox = Inbox { answered: vec![None; n], unanswered: vec![None; n] };
    'rounds: loop {
        if ports::stop_requested(&node, Duration::ZERO) {
            break;
        }
        let deadline = Instant::now() + Duration::from_millis(50);
        if waiter.wait_until(deadline, || Ok(inbox.receive(&instances)?.then_some(())))?.is_none() {
            continue;
        }
        let pending = inbox.waiting();
        let taken = now_ns();
        for (_, obs) in &pending {
            obs.stamp.check(info.run_id).context("observation")?;
        }
        // Between decisions: switch to the newest weights, if any. In lockstep (one env
        // instance), wait for the weights this step acts with (the env sent it once they
        // were published, so this wait ends at once unless the learner restarted).
        let needed = g
            .phases
            .lockstep
            .then(|| pending.iter().map(|(_, o)| g.phases.lockstep_weights(o.stamp.seq)).max());
        let needed = needed.flatten();
        let mut started = taken;
        loop {
            if weights.refresh()? {
                report.weights_versions_used += 1;
                let (h, flat) = weights.current().expect("just switched");
                let s = spec_of(h);
                if policy.as_ref().is_none_or(|p| p.spec() != &s) {
                    policy =
                        Some(AgentPolicy::new(&s, &spec, agent)?.with_precision(g.runtime.actor_precision));
                }
                policy.as_mut().expect("just made").load_weights(flat)?;
            }
            let have = weights.current().map(|(h, _)| h.updates);
            match needed {
                Some(u) if have.is_none_or(|have| have < u) => {
                    if ports::stop_requested(&node, Duration::from_micros(100)) {
                        break 'rounds;
                    }
                    started = now_ns();
                }
                _ => break,
            }
        }
        let (Some(p), Some((_, flat))) = (policy.as_mut(), weights.current()) else {
            // No weights yet (the learner's first publish is still connecting): the rounds
            // wait, until the env's deadline, for weights to answer them with.
            ports::stop_requested(&node, Duration::from_millis(1));
            continue;
        };
        // The noise of a decision is a function of the agent and the run's step number
        // alone, so a restarted actor, or a resumed run, draws what the uninterrupted one
        // did, and the batched pass acts as one pass per instance would.
        let legal: Vec<Option<Vec<bool>>> = pending.iter().map(|(_, o)| o.legal()).collect();
        let mut rngs: Vec<_> =
            pending.iter().map(|(_, o)| crate::seeds::actor_noise(g.seed, agent, o.stamp.seq)).collect();
        let mut decisions: Vec<Decision> = pending
            .iter()
            .zip(&legal)
            .zip(&mut rngs)
            .map(|(((_, o), l), rng)| Decision { obs: o.obs(), legal: l.as_deref(), rng })
            .collect();
        let actions = p.act_batch(flat, &mut decisions)?;
        let inference_ns = now_ns() - started;
        for ((j, obs), action) in pending.iter().zip(actions) {
            let mut m = ActionMsg {
                stamp: Stamp::new(info.run_id, agent, obs.stamp.episode, obs.stamp.step, obs.stamp.seq),
                obs_received_ns: taken,
                inference_ns,
                weights_version: weights.version(),
                discrete: -1,
                len: 0,
                action: [0.0; MAX_ACTION],
            };
            match action {
                Action::Discrete(c) => m.discrete = c as i32,
                Action::Continuous(v) => {
                    m.len = v.len() as u32;
                    for (d, x) in m.action.iter_mut().zip(v) {
                        *d = x as f32;
                    }
                }
            }
            m.stamp.sent_ns = now_ns();
            ix(instances[*j].actions.send_copy(m), "send action")?;
            instances[*j].action_ready.wake()?;
            inbox.answer(*j, obs);
            report.decisions += 1;
            lat.record_ns("observation_hop", taken.saturating_sub(obs.stamp.sent_ns));
        }
        report.passes += 1;
        report.last_weights_version = weights.version();
        lat.record_ns("inference", inference_ns);
        if report.passes.is_multiple_of(2000) {
            lat.save()?;
        }
    }
    lat.save()?;
    crate::fsutil::atomic_write(
        &run_dir.join(format!("{process}_report.json")),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    Ok(report)
}
