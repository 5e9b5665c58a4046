//! GELU, and GELU followed by LayerNorm, as single training ops with hand-written backward
//! passes, added to burn as a backend extension (`burn::backend::backend_extension`).
//!
//! Why: under autodiff burn evaluates LayerNorm as about eight primitive operations and our
//! GELU as six, each a pass over the activations with its own allocation, and backward
//! adds twice as many. At the paper's sizes (rows of 512, 384 rows per critic batch) those
//! passes, not the matrix products, were most of an update (`macflow bench train`,
//! `phases_ms`). Here each hidden layer's activation is one pass forward and one backward.
//!
//! Per row of width d, with `h` the layer's pre-activation:
//!
//! * forward: `g = gelu(h)`, `μ = mean g`, `r = 1 / sqrt(mean (g - μ)² + ε)`,
//!   `x̂ = (g - μ) r`, `y = γ x̂ + β` (biased variance, as burn's and Flax's LayerNorm);
//! * backward from `dy`: `dβ = Σ_rows dy`, `dγ = Σ_rows dy x̂`, `dx̂ = γ dy`,
//!   `dg = r (dx̂ - mean dx̂ - x̂ mean(dx̂ x̂))`, `dh = gelu'(h) dg`.
//!
//! Without LayerNorm, `y = gelu(h)` and `dh = gelu'(h) dy`. The backward recomputes `g` from
//! the saved `h` instead of keeping it. The kernels work on host slices, so every CPU
//! backend (flex, ndarray) runs the same code; tests check values and gradients against
//! burn's own composition of primitive operations.
#![allow(deprecated)] // burn-ndarray, kept selectable (see `nn::device`)

use crate::nn::elementwise::{dot_lanes, gelu_erf_and_grad, gelu_tanh_and_grad, sum_lanes};
use crate::nn::gelu::GeluKind;
use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, NdArray, TensorMetadata, backend_extension};
use burn::tensor::{Tensor, TensorData, read_sync};
use std::borrow::Cow;
use std::cell::Cell;

thread_local! {
    static ENABLED: Cell<bool> = const { Cell::new(true) };
}

/// Whether this thread uses the fused ops ([`crate::nn::Mlp::forward`] checks at every
/// call, [`crate::nn::Adam::new`] when it builds an optimizer). On by default; off gives
/// burn's own operations (`burn::nn::LayerNorm`, `burn::optim::Adam`), which `macflow bench
/// train` times in the same run as a baseline. Per thread, so that a benchmark never
/// changes what code on other threads (e.g. concurrent tests) computes.
pub fn set_enabled(on: bool) {
    ENABLED.with(|e| e.set(on));
}

pub fn enabled() -> bool {
    ENABLED.with(Cell::get)
}

/// Runs `f` with the switch set to `on`, then restores the thread's own setting (for work
/// handed to another thread).
pub fn with_switch<R>(on: bool, f: impl FnOnce() -> R) -> R {
    let before = enabled();
    set_enabled(on);
    let r = f();
    set_enabled(before);
    r
}

#[backend_extension(Flex, NdArray, Autodiff)]
pub trait FusedActivation: Backend {
    /// `gelu(h)`, erf form if `erf`, else the tanh approximation.
    fn fused_gelu(h: FloatTensor<Self>, erf: bool) -> FloatTensor<Self>;
    /// `LayerNorm(gelu(h))` over the last axis with `gamma`, `beta` and `epsilon`.
    fn fused_gelu_layer_norm(
        h: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        erf: bool,
    ) -> FloatTensor<Self>;
}

/// `gelu(h)` as one op (see the module docs).
pub fn gelu<const D: usize>(h: Tensor<D>, kind: GeluKind) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as FusedActivation>::fused_gelu(h.into_dispatch(), kind == GeluKind::Erf))
}

/// `LayerNorm(gelu(h))` as one op (see the module docs).
pub fn gelu_layer_norm<const D: usize>(
    h: Tensor<D>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    epsilon: f64,
    kind: GeluKind,
) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as FusedActivation>::fused_gelu_layer_norm(
        h.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        epsilon,
        kind == GeluKind::Erf,
    ))
}

/// The concrete CPU backends run the host kernels ([`forward`]).
macro_rules! host_forward {
    ($backend:ty) => {
        impl FusedActivation for $backend {
            fn fused_gelu(h: FloatTensor<Self>, erf: bool) -> FloatTensor<Self> {
                forward::<Self>(h, None, erf)
            }
            fn fused_gelu_layer_norm(
                h: FloatTensor<Self>,
                gamma: FloatTensor<Self>,
                beta: FloatTensor<Self>,
                epsilon: f64,
                erf: bool,
            ) -> FloatTensor<Self> {
                forward::<Self>(h, Some((gamma, beta, epsilon)), erf)
            }
        }
    };
}
host_forward!(Flex);
host_forward!(NdArray);

/// How the kernels see a backend's tensors: as host f32 slices.
pub trait HostTensor: Backend {
    /// The shape and the values in row-major order, borrowed where the layout allows.
    fn values(t: &FloatTensor<Self>) -> (Vec<usize>, Cow<'_, [f32]>);
    /// A tensor of `values` with `shape` on the device of `like`.
    fn tensor(values: Vec<f32>, shape: Vec<usize>, like: &FloatTensor<Self>) -> FloatTensor<Self>;
}

impl HostTensor for Flex {
    fn values(t: &FloatTensor<Self>) -> (Vec<usize>, Cow<'_, [f32]>) {
        let shape = t.layout().shape().to_vec();
        match t.as_slice::<f32>() {
            // Contiguous f32: read in place (autodiff keeps `h` alive, so taking it by value
            // would copy it).
            Some(v) => (shape, Cow::Borrowed(v)),
            None => (shape, Cow::Owned(copy_out::<Self>(t.clone()))),
        }
    }
    fn tensor(values: Vec<f32>, shape: Vec<usize>, _like: &FloatTensor<Self>) -> FloatTensor<Self> {
        burn::backend::flex::FlexTensor::from_data(TensorData::new(values, shape))
    }
}

impl HostTensor for NdArray {
    fn values(t: &FloatTensor<Self>) -> (Vec<usize>, Cow<'_, [f32]>) {
        (t.shape().to_vec(), Cow::Owned(copy_out::<Self>(t.clone())))
    }
    fn tensor(values: Vec<f32>, shape: Vec<usize>, like: &FloatTensor<Self>) -> FloatTensor<Self> {
        Self::float_from_data(TensorData::new(values, shape), &like.device())
    }
}

fn copy_out<B: Backend>(t: FloatTensor<B>) -> Vec<f32> {
    let data = read_sync(B::float_into_data(t)).expect("reading a CPU tensor cannot fail");
    data.convert::<f32>().try_into_vec::<f32>().expect("f32 after convert")
}

/// The backward step of [`FusedActivation::fused_gelu`]; its state is `h`.
#[derive(Debug)]
struct GeluBackward {
    erf: bool,
}

impl<B: HostTensor> Backward<B, 1> for GeluBackward {
    type State = FloatTensor<B>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_h] = ops.parents;
        let dy = grads.consume::<B>(&ops.node);
        if let Some(node) = node_h {
            let g = backward::<B>(ops.state, None, dy, self.erf);
            grads.register::<B>(node.id, g.dh);
        }
    }
}

/// The backward step of [`FusedActivation::fused_gelu_layer_norm`]; its state is `h` and
/// `gamma`.
#[derive(Debug)]
struct GeluLayerNormBackward {
    epsilon: f64,
    erf: bool,
}

impl<B: HostTensor> Backward<B, 3> for GeluLayerNormBackward {
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_h, node_gamma, node_beta] = ops.parents;
        let dy = grads.consume::<B>(&ops.node);
        let (h, gamma) = ops.state;
        let g = backward::<B>(h, Some((gamma, self.epsilon)), dy, self.erf);
        let (dgamma, dbeta) = g.norm.expect("LayerNorm gradients");
        for (node, grad) in [(node_h, g.dh), (node_gamma, dgamma), (node_beta, dbeta)] {
            if let Some(node) = node {
                grads.register::<B>(node.id, grad);
            }
        }
    }
}

impl<B: FusedActivation + HostTensor, C: CheckpointStrategy> FusedActivation for Autodiff<B, C> {
    fn fused_gelu(h: FloatTensor<Self>, erf: bool) -> FloatTensor<Self> {
        let step = GeluBackward { erf };
        match step.prepare::<C>([h.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let h = h.into_primitive();
                prep.finish(h.clone(), B::fused_gelu(h, erf))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_gelu(h.into_primitive(), erf)),
        }
    }

    fn fused_gelu_layer_norm(
        h: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        erf: bool,
    ) -> FloatTensor<Self> {
        let step = GeluLayerNormBackward { epsilon, erf };
        match step.prepare::<C>([h.node(), gamma.node(), beta.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (h, gamma) = (h.into_primitive(), gamma.into_primitive());
                let y =
                    B::fused_gelu_layer_norm(h.clone(), gamma.clone(), beta.into_primitive(), epsilon, erf);
                prep.finish((h, gamma), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_gelu_layer_norm(
                h.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
                epsilon,
                erf,
            )),
        }
    }
}

fn forward<B: HostTensor>(
    h: FloatTensor<B>,
    norm: Option<(FloatTensor<B>, FloatTensor<B>, f64)>,
    erf: bool,
) -> FloatTensor<B> {
    let (shape, values) = B::values(&h);
    let d = *shape.last().expect("an activation has at least one axis");
    let mut y = vec![0.0f32; values.len()];
    match &norm {
        None => kernels::forward(&values, d, None, erf, &mut y),
        Some((gamma, beta, eps)) => {
            let ((_, gamma), (_, beta)) = (B::values(gamma), B::values(beta));
            assert!(gamma.len() == d && beta.len() == d, "LayerNorm of width {} on rows of {d}", gamma.len());
            kernels::forward(&values, d, Some((&gamma, &beta, *eps as f32)), erf, &mut y);
        }
    }
    B::tensor(y, shape, &h)
}

/// Gradients of one fused op: `dh`, and `(dγ, dβ)` with LayerNorm.
struct Grads<B: Backend> {
    dh: FloatTensor<B>,
    norm: Option<(FloatTensor<B>, FloatTensor<B>)>,
}

fn backward<B: HostTensor>(
    h: FloatTensor<B>,
    norm: Option<(FloatTensor<B>, f64)>,
    dy: FloatTensor<B>,
    erf: bool,
) -> Grads<B> {
    let (shape, values) = B::values(&h);
    let (_, dy_values) = B::values(&dy);
    let d = *shape.last().expect("an activation has at least one axis");
    let mut dh = vec![0.0f32; values.len()];
    let norm = norm.map(|(gamma, eps)| {
        let (_, gamma_values) = B::values(&gamma);
        let (mut dgamma, mut dbeta) = (vec![0.0f32; d], vec![0.0f32; d]);
        kernels::backward(
            &values,
            d,
            Some((&gamma_values, eps as f32, &mut dgamma, &mut dbeta)),
            &dy_values,
            erf,
            &mut dh,
        );
        (B::tensor(dgamma, vec![d], &h), B::tensor(dbeta, vec![d], &h))
    });
    if norm.is_none() {
        kernels::backward(&values, d, None, &dy_values, erf, &mut dh);
    }
    Grads { dh: B::tensor(dh, shape, &h), norm }
}

/// The row kernels, compiled for AVX-512, AVX2+FMA and baseline x86-64 and picked at run
/// time (as in [`crate::nn::infer`]).
mod kernels {
    use super::*;

    type NormIn<'a> = Option<(&'a [f32], &'a [f32], f32)>;
    type NormOut<'a> = Option<(&'a [f32], f32, &'a mut [f32], &'a mut [f32])>;

    pub(super) fn forward(h: &[f32], d: usize, norm: NormIn<'_>, erf: bool, y: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("fma") {
                // SAFETY: the features were detected at run time.
                return unsafe { forward_avx512(h, d, norm, erf, y) };
            }
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                // SAFETY: as above.
                return unsafe { forward_avx2(h, d, norm, erf, y) };
            }
        }
        forward_erf_or_tanh::<false>(h, d, norm, erf, y)
    }

    pub(super) fn backward(h: &[f32], d: usize, norm: NormOut<'_>, dy: &[f32], erf: bool, dh: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("fma") {
                // SAFETY: the features were detected at run time.
                return unsafe { backward_avx512(h, d, norm, dy, erf, dh) };
            }
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                // SAFETY: as above.
                return unsafe { backward_avx2(h, d, norm, dy, erf, dh) };
            }
        }
        backward_erf_or_tanh::<false>(h, d, norm, dy, erf, dh)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    fn forward_avx512(h: &[f32], d: usize, norm: NormIn<'_>, erf: bool, y: &mut [f32]) {
        forward_erf_or_tanh::<true>(h, d, norm, erf, y)
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn forward_avx2(h: &[f32], d: usize, norm: NormIn<'_>, erf: bool, y: &mut [f32]) {
        forward_erf_or_tanh::<true>(h, d, norm, erf, y)
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    fn backward_avx512(h: &[f32], d: usize, norm: NormOut<'_>, dy: &[f32], erf: bool, dh: &mut [f32]) {
        backward_erf_or_tanh::<true>(h, d, norm, dy, erf, dh)
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn backward_avx2(h: &[f32], d: usize, norm: NormOut<'_>, dy: &[f32], erf: bool, dh: &mut [f32]) {
        backward_erf_or_tanh::<true>(h, d, norm, dy, erf, dh)
    }

    // The GELU form is a type parameter, not a run-time flag, so that the loops hold no
    // branch and vectorize.
    #[inline(always)]
    fn forward_erf_or_tanh<const FMA: bool>(h: &[f32], d: usize, norm: NormIn<'_>, erf: bool, y: &mut [f32]) {
        if erf { forward_body::<FMA, true>(h, d, norm, y) } else { forward_body::<FMA, false>(h, d, norm, y) }
    }

    #[inline(always)]
    fn backward_erf_or_tanh<const FMA: bool>(
        h: &[f32],
        d: usize,
        norm: NormOut<'_>,
        dy: &[f32],
        erf: bool,
        dh: &mut [f32],
    ) {
        if erf {
            backward_body::<FMA, true>(h, d, norm, dy, dh)
        } else {
            backward_body::<FMA, false>(h, d, norm, dy, dh)
        }
    }

    /// `(gelu(x), gelu'(x))` in the chosen form.
    #[inline(always)]
    fn gelu<const FMA: bool, const ERF: bool>(x: f32) -> (f32, f32) {
        if ERF { gelu_erf_and_grad::<FMA>(x) } else { gelu_tanh_and_grad::<FMA>(x) }
    }

    /// Mean and `1 / sqrt(var + eps)` of one row.
    #[inline(always)]
    fn moments(g: &[f32], eps: f32) -> (f32, f32) {
        let n = g.len() as f32;
        let mean = sum_lanes(g, |x| x) / n;
        let var = sum_lanes(g, |x| (x - mean) * (x - mean)) / n;
        (mean, 1.0 / (var + eps).sqrt())
    }

    #[inline(always)]
    fn forward_body<const FMA: bool, const ERF: bool>(h: &[f32], d: usize, norm: NormIn<'_>, y: &mut [f32]) {
        for (h_row, y_row) in h.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
            for (yj, &hj) in y_row.iter_mut().zip(h_row) {
                *yj = gelu::<FMA, ERF>(hj).0;
            }
            if let Some((gamma, beta, eps)) = norm {
                let (mean, r) = moments(y_row, eps);
                for ((yj, &g), &b) in y_row.iter_mut().zip(gamma).zip(beta) {
                    *yj = ((*yj - mean) * r) * g + b;
                }
            }
        }
    }

    #[inline(always)]
    fn backward_body<const FMA: bool, const ERF: bool>(
        h: &[f32],
        d: usize,
        norm: NormOut<'_>,
        dy: &[f32],
        dh: &mut [f32],
    ) {
        let Some((gamma, eps, dgamma, dbeta)) = norm else {
            for ((o, &x), &g) in dh.iter_mut().zip(h).zip(dy) {
                *o = gelu::<FMA, ERF>(x).1 * g;
            }
            return;
        };
        // Per row: `dh` holds g, then x̂, then the gradient; `slope` holds gelu'(h) times r;
        // `dxhat` holds γ dy.
        let (mut slope, mut dxhat) = (vec![0.0f32; d], vec![0.0f32; d]);
        let n = d as f32;
        for ((h_row, dy_row), dh_row) in h.chunks_exact(d).zip(dy.chunks_exact(d)).zip(dh.chunks_exact_mut(d))
        {
            for ((o, s), &x) in dh_row.iter_mut().zip(slope.iter_mut()).zip(h_row) {
                (*o, *s) = gelu::<FMA, ERF>(x);
            }
            let (mean, r) = moments(dh_row, eps);
            for ((((x, s), t), &g), (&dyj, (dg, db))) in dh_row
                .iter_mut()
                .zip(slope.iter_mut())
                .zip(dxhat.iter_mut())
                .zip(gamma)
                .zip(dy_row.iter().zip(dgamma.iter_mut().zip(dbeta.iter_mut())))
            {
                *x = (*x - mean) * r;
                *s *= r;
                *t = g * dyj;
                *dg += dyj * *x;
                *db += dyj;
            }
            let m1 = sum_lanes(&dxhat, |t| t) / n;
            let m2 = dot_lanes(&dxhat, dh_row, |t, x| t * x) / n;
            for ((o, &s), &t) in dh_row.iter_mut().zip(&slope).zip(&dxhat) {
                *o = s * (t - m1 - *o * m2);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::DeviceKind;
    use burn::tensor::Distribution;

    /// burn's own composition: the reference the fused ops must reproduce.
    fn composed<const D: usize>(
        h: Tensor<D>,
        norm: Option<(Tensor<1>, Tensor<1>)>,
        eps: f64,
        kind: GeluKind,
    ) -> Tensor<D> {
        let g = crate::nn::gelu::gelu(h, kind);
        match norm {
            None => g,
            Some((gamma, beta)) => {
                let mean = g.clone().mean_dim(D - 1);
                let c = g - mean;
                let var = c.clone().square().mean_dim(D - 1);
                c / (var + eps).sqrt() * gamma.unsqueeze() + beta.unsqueeze()
            }
        }
    }

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().into_vec::<f32>().unwrap()
    }

    fn close(got: &[f32], want: &[f32], tol: f32, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-3);
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() <= tol * scale, "{what}[{i}]: {g} vs {w} (scale {scale})");
        }
    }

    #[test]
    fn values_and_gradients_match_burns_composition() {
        for kind in [DeviceKind::Flex, DeviceKind::Ndarray] {
            let device = kind.device().autodiff();
            for gelu_kind in [GeluKind::Tanh, GeluKind::Erf] {
                for with_norm in [false, true] {
                    let what = format!("{kind:?} {gelu_kind:?} norm={with_norm}");
                    let h0 = Tensor::<2>::random([37, 29], Distribution::Uniform(-4.0, 4.0), &device);
                    let gamma0 = Tensor::<1>::random([29], Distribution::Uniform(0.5, 1.5), &device);
                    let beta0 = Tensor::<1>::random([29], Distribution::Uniform(-0.5, 0.5), &device);
                    // A fixed random cotangent, so every output element's gradient path counts.
                    let w = Tensor::<2>::random([37, 29], Distribution::Uniform(-1.0, 1.0), &device);
                    let run = |fused: bool| {
                        let h = h0.clone().detach().require_grad();
                        let gamma = gamma0.clone().detach().require_grad();
                        let beta = beta0.clone().detach().require_grad();
                        let y = match (fused, with_norm) {
                            (true, false) => gelu(h.clone(), gelu_kind),
                            (true, true) => {
                                gelu_layer_norm(h.clone(), gamma.clone(), beta.clone(), 1e-6, gelu_kind)
                            }
                            (false, n) => {
                                composed(h.clone(), n.then(|| (gamma.clone(), beta.clone())), 1e-6, gelu_kind)
                            }
                        };
                        let grads = (y.clone() * w.clone()).sum().backward();
                        let mut out = vec![values(y), values(h.grad(&grads).unwrap())];
                        if with_norm {
                            out.push(values(gamma.grad(&grads).unwrap()));
                            out.push(values(beta.grad(&grads).unwrap()));
                        }
                        out
                    };
                    let (got, want) = (run(true), run(false));
                    // burn-ndarray's erf-GELU gradient is off the exact one by up to ~5e-4 of
                    // scale (flex's agrees with ours to 2e-5, and ours with f64 finite
                    // differences to 1e-5, `elementwise::tests`): no tighter than the reference.
                    let tol =
                        if kind == DeviceKind::Ndarray && gelu_kind == GeluKind::Erf { 1e-3 } else { 2e-5 };
                    for (k, name) in ["value", "dh", "dgamma", "dbeta"].iter().enumerate().take(got.len()) {
                        close(&got[k], &want[k], tol, &format!("{what} {name}"));
                    }
                }
            }
        }
    }

    #[test]
    fn inference_devices_and_higher_ranks_work_too() {
        let device = DeviceKind::Flex.device();
        let h = Tensor::<3>::random([2, 5, 8], Distribution::Uniform(-3.0, 3.0), &device);
        let gamma = Tensor::<1>::random([8], Distribution::Uniform(0.5, 1.5), &device);
        let beta = Tensor::<1>::random([8], Distribution::Uniform(-0.5, 0.5), &device);
        let got = values(gelu_layer_norm(h.clone(), gamma.clone(), beta.clone(), 1e-6, GeluKind::Tanh));
        let want = values(composed(h, Some((gamma, beta)), 1e-6, GeluKind::Tanh));
        close(&got, &want, 2e-5, "rank 3, no autodiff");
    }
}
