//! The GELU activation of the hidden layers, in either form, as burn's own composed ops:
//! what [`crate::nn::mlp`] runs where the fused op is off, and the reference that
//! [`crate::nn::fused`] reproduces. A leaf module, so both can use it.
use burn::tensor::{Tensor, activation};
use serde::{Deserialize, Serialize};

/// Which GELU the hidden layers use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GeluKind {
    /// `0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))`: `jax.nn.gelu`'s default
    /// (`approximate=True`), hence what MAC-Flow/FQL train with.
    #[default]
    Tanh,
    /// `0.5 x (1 + erf(x / sqrt 2))`: PyTorch's and burn's default.
    Erf,
}

/// GELU of either form.
///
/// The tanh form is evaluated as `x σ(2u)`, `u = sqrt(2/π) (x + 0.044715 x³)`, which is the
/// same function (`(1 + tanh u) / 2 = σ(2u)`) written in the operations burn-flex runs fast:
/// burn's own `gelu_approximate` computes `x³` with a scalar `powf` and `tanh` with libm's
/// scalar `tanhf`, and the two took 47% of a MAC-Flow update under `perf`; `sigmoid` has a
/// one-pass backward in burn-flex. The erf form is burn's, whose backward is one pass too.
pub fn gelu<const D: usize>(x: Tensor<D>, kind: GeluKind) -> Tensor<D> {
    match kind {
        GeluKind::Tanh => {
            const TWO_SQRT_2_OVER_PI: f64 =
                2.0 * std::f64::consts::FRAC_2_SQRT_PI * std::f64::consts::FRAC_1_SQRT_2;
            let inner =
                (x.clone() * x.clone() * (TWO_SQRT_2_OVER_PI * 0.044715) + TWO_SQRT_2_OVER_PI) * x.clone();
            activation::sigmoid(inner) * x
        }
        GeluKind::Erf => activation::gelu(x),
    }
}
