//! The multi-process runtime: an env process, one actor process per agent and a learner
//! process exchange observations, actions, transitions and weights over iceoryx2
//! zero-copy shared memory; a supervisor launches a process graph and restarts what
//! crashes.
//!
//! * [`messages`]: every payload type and service name (the one place they live);
//! * [`ports`]: how each service is opened (QoS), dead-node cleanup;
//! * [`wait`]: wait strategies (spin, yield, event, hybrid);
//! * [`weights`]: one shared-memory weights sample read in place by every actor;
//! * [`replay`]: the learner's online replay buffer;
//! * [`graph`]: the TOML process graph;
//! * [`bridge`]: the zenoh link between the two hosts of a graph that spans machines.
pub mod actor_node;
pub mod bench_ipc;
pub mod bridge;
pub mod env_node;
pub mod futex;
pub mod graph;
pub mod latency;
pub mod learner_node;
pub mod messages;
pub mod ports;
pub mod replay;
pub mod supervisor;
pub mod wait;
pub mod weights;
