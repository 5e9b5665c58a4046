//! macflow: MAC-Flow (multi-agent coordination via flow matching) for offline-to-online
//! multi-agent RL, and the environments, datasets and runtime it trains on.
//!
//! * [`env`](mod@env): one multi-agent environment trait (PettingZoo-parallel style) and its
//!   implementations: MA-MuJoCo, MPE Spread, the paper's didactic games.
//! * [`data`]: the one dataset format (safetensors + JSON metadata) and collection.
//! * [`bench`](mod@bench): measured benchmarks behind `macflow bench ...`.
pub mod algo;
pub mod bench;
pub mod data;
pub mod datasets;
pub mod env;
pub mod eval;
pub mod experiment;
pub mod fsutil;
pub mod nn;
pub mod plot;
pub mod probe;
pub mod runtime;
pub mod seeds;
pub mod sweep;
pub mod train;
