//! How each service of [`super::messages::Topics`] is opened: its payload type and
//! quality of service (history, buffers, port counts). Every process opens a service
//! through the one function here, so creator and openers always agree.
use super::messages::{
    ActionMsg, EnvStatus, LearnerStatus, Observation, Topics, TransitionHeader, WeightsHeader,
};
use anyhow::{Context, Result};
use iceoryx2::node::{NodeView, NodeWaitFailure};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

pub type Ipc = ipc::Service;

/// Publishers and subscribers a service admits: one live process per side plus a
/// crashed predecessor whose ports are not yet cleaned up.
const PORTS_PER_SIDE: usize = 4;

/// Turns an iceoryx2 error (Debug, not always `std::error::Error`) into `anyhow` with
/// what was being done.
pub fn ix<T, E: std::fmt::Debug>(r: std::result::Result<T, E>, what: impl std::fmt::Display) -> Result<T> {
    r.map_err(|e| anyhow::anyhow!("{what}: {e:?}"))
}

fn name(s: &str) -> Result<ServiceName> {
    s.try_into().with_context(|| format!("invalid service name {s}"))
}

/// A node named `name` (shown by iceoryx2's tools and in dead-node cleanup). Signal
/// handling stays on: SIGINT/SIGTERM are seen by [`stop_requested`], which the loops check.
pub fn node(node_name: &str) -> Result<Node<Ipc>> {
    quiet();
    let n: NodeName = node_name.try_into().with_context(|| format!("invalid node name {node_name}"))?;
    ix(NodeBuilder::new().name(&n).create::<Ipc>(), format!("create node {node_name}"))
}

/// iceoryx2 warns on every start that no config file exists; its defaults are what we use.
fn quiet() {
    set_log_level(LogLevel::Error);
}

static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Sleeps `d` (zero: just checks) and tells whether SIGINT or SIGTERM has arrived.
/// iceoryx2 hands a signal to the first `Node::wait` that sees it, so the answer is
/// latched here for every thread of the process (the learner's receiver thread must not
/// swallow its trainer's stop).
///
/// Only `TerminationRequest` stops. iceoryx2 installs handlers for SIGCONT, SIGTSTP,
/// SIGUSR1 and the other non-fatal signals, so any of them cuts the sleep short with
/// `Interrupt`: a run paused with SIGSTOP and continued, or a process sent SIGUSR1, goes
/// on. A SIGINT or SIGTERM that arrives during the sleep is reported as `Interrupt` too,
/// and as `TerminationRequest` by the next call, which checks before it sleeps.
pub fn stop_requested(node: &Node<Ipc>, d: std::time::Duration) -> bool {
    use std::sync::atomic::Ordering;
    if !STOP.load(Ordering::Relaxed) && matches!(node.wait(d), Err(NodeWaitFailure::TerminationRequest)) {
        STOP.store(true, Ordering::Relaxed);
    }
    STOP.load(Ordering::Relaxed)
}

/// Removes what crashed processes left behind (their nodes' shared memory and ports);
/// returns how many dead nodes were cleaned.
pub fn cleanup_dead_nodes() -> usize {
    quiet();
    let mut cleaned = 0;
    let _ = Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::<Ipc>::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// The name of a run's node for `role` (`env`, `actor-3`, ...): `macflow-<run id>-<role>`,
/// or on a host of a multi-host graph `macflow-<run id>@<host>-<role>`.
pub fn node_name(info: &super::graph::RunInfo, role: &str) -> String {
    format!("{}{role}", node_prefix(info))
}

fn node_prefix(info: &super::graph::RunInfo) -> String {
    match &info.host {
        None => format!("macflow-{:x}-", info.run_id),
        Some(h) => format!("macflow-{:x}@{h}-", info.run_id),
    }
}

/// How many live iceoryx2 nodes belong to the run (or the host's share of it) that
/// `info` describes (see [`node_name`]).
pub fn live_nodes_of(info: &super::graph::RunInfo) -> usize {
    quiet();
    let prefix = node_prefix(info);
    let mut live = 0;
    let _ = Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::<Ipc>::Alive(view) = &state
            && view.details().as_ref().is_some_and(|d| d.name().as_str().starts_with(&prefix))
        {
            live += 1;
        }
        CallbackProgression::Continue
    });
    live
}

/// Agent i's observations from env instance `instance`: the newest one is kept for a
/// (re)starting actor.
pub fn observation(
    node: &Node<Ipc>,
    t: &Topics,
    instance: usize,
    agent: usize,
) -> Result<PortFactory<Ipc, Observation, ()>> {
    let s = t.observation(instance, agent);
    ix(
        node.service_builder(&name(&s)?)
            .publish_subscribe::<Observation>()
            .history_size(1)
            .subscriber_max_buffer_size(4)
            .max_publishers(PORTS_PER_SIDE)
            .max_subscribers(PORTS_PER_SIDE)
            .open_or_create(),
        format!("service {s}"),
    )
}

/// Agent i's actions for env instance `instance`.
pub fn action(
    node: &Node<Ipc>,
    t: &Topics,
    instance: usize,
    agent: usize,
) -> Result<PortFactory<Ipc, ActionMsg, ()>> {
    let s = t.action(instance, agent);
    ix(
        node.service_builder(&name(&s)?)
            .publish_subscribe::<ActionMsg>()
            .history_size(0)
            .subscriber_max_buffer_size(16)
            .max_publishers(PORTS_PER_SIDE)
            .max_subscribers(PORTS_PER_SIDE)
            .open_or_create(),
        format!("service {s}"),
    )
}

/// How often a waiting publisher connects new subscribers (restarted processes), which
/// then receive the service's history.
pub const CONNECT_EVERY: std::time::Duration = std::time::Duration::from_millis(10);

/// Transitions the transitions service keeps for a restarted learner: the whole online
/// phase where that fits in a modest shared-memory segment (the rollout journal holds
/// them all).
pub fn transition_history(online_steps: usize) -> usize {
    online_steps.clamp(1, 16_384)
}

/// Joint transitions env instances → learner, keeping [`transition_history`] of them (per
/// instance) for a restarted learner.
pub fn transitions(
    node: &Node<Ipc>,
    t: &Topics,
    online_steps: usize,
    instances: usize,
) -> Result<PortFactory<Ipc, [f32], TransitionHeader>> {
    let history = transition_history(online_steps);
    let s = t.transitions();
    ix(
        node.service_builder(&name(&s)?)
            .publish_subscribe::<[f32]>()
            .user_header::<TransitionHeader>()
            .history_size(history)
            .subscriber_max_buffer_size(history.max(1))
            .max_publishers(instances + PORTS_PER_SIDE)
            .max_subscribers(PORTS_PER_SIDE)
            .open_or_create(),
        format!("service {s}"),
    )
}

/// Policy weights learner → actors: the latest sample is kept for late or restarted
/// actors, each of which holds at most two samples (the one it acts with and the next).
/// iceoryx2 preallocates samples for every admitted subscriber, so the admitted count
/// follows the number of agents (plus restarts) rather than a large constant: a
/// paper-sized sample is 3 MB.
pub fn weights(
    node: &Node<Ipc>,
    t: &Topics,
    n_agents: usize,
) -> Result<PortFactory<Ipc, [f32], WeightsHeader>> {
    let s = t.weights();
    ix(
        node.service_builder(&name(&s)?)
            .publish_subscribe::<[f32]>()
            .user_header::<WeightsHeader>()
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(2)
            .enable_safe_overflow(true)
            .max_publishers(PORTS_PER_SIDE)
            .max_subscribers(n_agents + PORTS_PER_SIDE)
            .open_or_create(),
        format!("service {s}"),
    )
}

/// A service that keeps only its latest value (status topics).
fn latest<T: std::fmt::Debug + ZeroCopySend>(node: &Node<Ipc>, s: &str) -> Result<PortFactory<Ipc, T, ()>> {
    ix(
        node.service_builder(&name(s)?)
            .publish_subscribe::<T>()
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .enable_safe_overflow(true)
            .max_publishers(PORTS_PER_SIDE)
            .max_subscribers(16)
            .open_or_create(),
        format!("service {s}"),
    )
}

/// The newest value a status subscriber holds, if any arrived since the last call (older
/// ones are dropped: a status topic's reader wants only the latest).
pub fn newest<T: std::fmt::Debug + ZeroCopySend + Copy>(
    sub: &iceoryx2::port::subscriber::Subscriber<Ipc, T, ()>,
    what: &str,
) -> Result<Option<T>> {
    let mut last = None;
    while let Some(s) = ix(sub.receive(), what)? {
        last = Some(*s);
    }
    Ok(last)
}

pub fn learner_status(node: &Node<Ipc>, t: &Topics) -> Result<PortFactory<Ipc, LearnerStatus, ()>> {
    latest(node, &t.learner_status())
}

pub fn env_status(node: &Node<Ipc>, t: &Topics, instance: usize) -> Result<PortFactory<Ipc, EnvStatus, ()>> {
    latest(node, &t.env_status(instance))
}
