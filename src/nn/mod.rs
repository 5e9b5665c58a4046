//! Neural networks for MAC-Flow on burn 0.22 (runtime-selected device; flex by default).
//!
//! * [`device`]: which backend ([`DeviceKind`]).
//! * [`mlp`]: the [`Mlp`] all networks are built from, with JAX-matching init and layers.
//! * [`train`]: [`Adam`] with the paper's defaults, gradient steps, [`polyak_update`].
//! * [`store`]: safetensors save/load, atomic.
//! * [`fused`]: GELU (+ LayerNorm) as one training op with its own backward;
//!   [`elementwise`]: the scalar math it and [`infer`] share.
//! * [`bf16_matmul`]: bf16 matrix products on the CPU's AMX tiles or AVX-512 BF16; [`bf16_dense`]: the Dense layer
//!   on them (an [`Mlp`] whose config says [`Matmul::Bf16`]).
//! * [`infer`]: the lean batch-1 deployment path ([`InferenceMlp`]); [`int8`]: its int8
//!   hidden layers.
//! * [`bench`](mod@bench): [`bench_forward`], latency of all of the above.
pub mod bench;
pub mod bf16_dense;
pub mod bf16_matmul;
pub mod device;
pub mod elementwise;
pub mod fused;
pub mod gelu;
pub mod infer;
pub mod int8;
pub mod mlp;
pub mod store;
pub mod train;

pub use bench::{ForwardBench, Latency, bench_forward};
pub use device::{
    DeviceKind, KERNELS_VAR, UnknownDevice, flush_subnormals, flushes_subnormals, join_on_own_cores,
    keep_subnormals, kernels, kernels_pinned_to_avx2, on_compute_pool,
};
pub use gelu::GeluKind;
pub use infer::{InferenceMlp, LayerShape, MatVec, MlpLayout, Precision, to_f16_bits};
pub use mlp::{FLAX_LAYER_NORM_EPS, LayerWeights, Matmul, Mlp, MlpConfig, variance_scaling_fan_avg_uniform};
pub use store::{
    MLP_CONFIG_KEY, load_mlp, load_module, module_from_bytes, module_to_bytes, save_mlp, save_module,
};
pub use train::{Adam, AdamSettings, fresh_leaves, polyak_update};
