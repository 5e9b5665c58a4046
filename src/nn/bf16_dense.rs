//! The Dense layer `y = x·W + b` with its three matrix products in bf16 on the CPU's bf16
//! engine ([`crate::nn::bf16_matmul`]), as one training op with a hand-written backward, added to burn as
//! a backend extension the way [`crate::nn::fused`] adds the activations.
//!
//! Forward `y = x·W + b`; backward from `dy`: `dx = dy·Wᵀ`, `dW = xᵀ·dy`, `db = Σ_rows dy`.
//! Each product rounds its two inputs to bf16 (nearest even) and accumulates in f32; `x`,
//! `W`, `b`, `y` and every gradient stay f32 tensors, so Adam, LayerNorm and the
//! activations see f32 as before. A gradient nobody asked for is not computed: a frozen
//! critic (the actor's loss differentiates through it with its weights detached) costs
//! only `dx`.
//!
//! [`crate::nn::Mlp`] uses this op for its layers when its config says
//! [`crate::nn::Matmul::Bf16`] and the CPU has a bf16 engine; elsewhere it keeps burn's f32 `Linear`.
//! The host code falls back to [`crate::nn::bf16_matmul::matmul_emulated`] without one, so the
//! tests check this op's values and gradients on every machine.
#![allow(deprecated)] // burn-ndarray, kept selectable (see `nn::device`)

use crate::nn::bf16_matmul;
use crate::nn::fused::HostTensor;
use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, NdArray, backend_extension};
use burn::tensor::Tensor;

#[backend_extension(Flex, NdArray, Autodiff)]
pub trait Bf16Dense: Backend {
    /// `x·W + b` over the last axis of `x`, the product in bf16 with f32 accumulation.
    fn bf16_dense(x: FloatTensor<Self>, w: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// `x·W + b` with the product in bf16 (see the module docs); `w` is `[in, out]`, `b` `[out]`.
pub fn dense<const D: usize>(x: Tensor<D>, w: Tensor<2>, b: Tensor<1>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as Bf16Dense>::bf16_dense(
        x.into_dispatch(),
        w.into_dispatch(),
        b.into_dispatch(),
    ))
}

macro_rules! host_forward {
    ($backend:ty) => {
        impl Bf16Dense for $backend {
            fn bf16_dense(
                x: FloatTensor<Self>,
                w: FloatTensor<Self>,
                b: FloatTensor<Self>,
            ) -> FloatTensor<Self> {
                forward::<Self>(x, w, b)
            }
        }
    };
}
host_forward!(Flex);
host_forward!(NdArray);

fn forward<B: HostTensor>(x: FloatTensor<B>, w: FloatTensor<B>, b: FloatTensor<B>) -> FloatTensor<B> {
    let (mut shape, xv) = B::values(&x);
    let (wshape, wv) = B::values(&w);
    let (_, bv) = B::values(&b);
    let (input, output) = (wshape[0], wshape[1]);
    assert_eq!(*shape.last().expect("Dense input has an axis"), input, "Dense input width");
    assert_eq!(bv.len(), output, "Dense bias width");
    let rows = xv.len() / input.max(1);
    let mut y = with_packed(|a, b| {
        bf16_matmul::pack_a_into(a, &xv, rows, input, false);
        bf16_matmul::pack_b_into(b, &wv, input, output, false);
        bf16_matmul::product_vec(a, b)
    });
    for row in y.chunks_exact_mut(output.max(1)) {
        for (v, bias) in row.iter_mut().zip(bv.iter()) {
            *v += bias;
        }
    }
    *shape.last_mut().unwrap() = output;
    B::tensor(y, shape, &x)
}

thread_local! {
    /// The packed operands, reused by every product on this thread.
    static PACKED: std::cell::RefCell<(bf16_matmul::PackedA, bf16_matmul::PackedB)> = std::cell::RefCell::default();
}

fn with_packed<R>(f: impl FnOnce(&mut bf16_matmul::PackedA, &mut bf16_matmul::PackedB) -> R) -> R {
    PACKED.with_borrow_mut(|(a, b)| f(a, b))
}

/// The backward step; its state is `x` and `W`.
#[derive(Debug)]
struct DenseBackward;

impl<B: HostTensor> Backward<B, 3> for DenseBackward {
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_w, node_b] = ops.parents;
        let dy = grads.consume::<B>(&ops.node);
        let (x, w) = ops.state;
        let (xshape, xv) = B::values(&x);
        let (wshape, wv) = B::values(&w);
        let (_, dyv) = B::values(&dy);
        let (input, output) = (wshape[0], wshape[1]);
        let rows = xv.len() / input.max(1);
        if let Some(node) = node_x {
            // dx = dy · Wᵀ: W [in × out] read transposed as the [out × in] right operand.
            let dx = with_packed(|a, b| {
                bf16_matmul::pack_a_into(a, &dyv, rows, output, false);
                bf16_matmul::pack_b_into(b, &wv, output, input, true);
                bf16_matmul::product_vec(a, b)
            });
            grads.register::<B>(node.id, B::tensor(dx, xshape, &x));
        }
        if let Some(node) = node_w {
            // dW = xᵀ · dy: x [rows × in] read transposed as the [in × rows] left operand.
            let dw = with_packed(|a, b| {
                bf16_matmul::pack_a_into(a, &xv, input, rows, true);
                bf16_matmul::pack_b_into(b, &dyv, rows, output, false);
                bf16_matmul::product_vec(a, b)
            });
            grads.register::<B>(node.id, B::tensor(dw, vec![input, output], &x));
        }
        if let Some(node) = node_b {
            let mut db = vec![0.0f32; output];
            for row in dyv.chunks_exact(output.max(1)) {
                for (d, g) in db.iter_mut().zip(row) {
                    *d += g;
                }
            }
            grads.register::<B>(node.id, B::tensor(db, vec![output], &x));
        }
    }
}

impl<B: Bf16Dense + HostTensor, C: CheckpointStrategy> Bf16Dense for Autodiff<B, C> {
    fn bf16_dense(x: FloatTensor<Self>, w: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self> {
        match DenseBackward.prepare::<C>([x.node(), w.node(), b.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (x, w) = (x.into_primitive(), w.into_primitive());
                let y = B::bf16_dense(x.clone(), w.clone(), b.into_primitive());
                prep.finish((x, w), y)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::bf16_dense(x.into_primitive(), w.into_primitive(), b.into_primitive()))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::DeviceKind;
    use burn::tensor::{Distribution, TensorData};

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().into_vec::<f32>().unwrap()
    }

    fn round(v: &[f32]) -> Vec<f64> {
        v.iter().map(|&x| bf16_matmul::from_bf16(bf16_matmul::to_bf16(x)) as f64).collect()
    }

    /// `a [m × k] · b [k × n]` in f64.
    fn product(a: &[f64], b: &[f64], m: usize, k: usize, n: usize) -> Vec<f64> {
        (0..m * n).map(|ij| (0..k).map(|p| a[ij / n * k + p] * b[p * n + ij % n]).sum()).collect()
    }

    fn transpose(x: &[f64], rows: usize, cols: usize) -> Vec<f64> {
        (0..rows * cols).map(|ij| x[(ij % rows) * cols + ij / rows]).collect()
    }

    fn close(got: &[f32], want: &[f64], tol: f64, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((*g as f64 - w).abs() <= tol * (1.0 + w.abs()), "{what}[{i}]: {g} vs {w}");
        }
    }

    /// Values and all three gradients against the f64 products of the bf16-rounded inputs,
    /// on a ragged batch, through burn's autodiff, on both CPU backends (with the bf16 engine where the
    /// machine has it, its emulation elsewhere).
    #[test]
    fn values_and_gradients_are_the_rounded_products() {
        let (rows, input, output) = (37, 45, 19);
        for kind in [DeviceKind::Flex, DeviceKind::Ndarray] {
            let device = kind.autodiff_device();
            let x =
                Tensor::<2>::random([rows, input], Distribution::Uniform(-2.0, 2.0), &device).require_grad();
            let w = Tensor::<2>::random([input, output], Distribution::Uniform(-1.0, 1.0), &device)
                .require_grad();
            let b = Tensor::<1>::random([output], Distribution::Uniform(-1.0, 1.0), &device).require_grad();
            let cot = Tensor::<2>::random([rows, output], Distribution::Uniform(-1.0, 1.0), &device);
            let y = dense(x.clone(), w.clone(), b.clone());
            let grads = (y.clone() * cot.clone()).sum().backward();
            let (xv, wv, bv, cv) = (values(x.clone()), values(w.clone()), values(b.clone()), values(cot));
            let (xr, wr, cr) = (round(&xv), round(&wv), round(&cv));
            let mut want_y = product(&xr, &wr, rows, input, output);
            for (i, v) in want_y.iter_mut().enumerate() {
                *v += bv[i % output] as f64;
            }
            let tol = 1e-5;
            close(&values(y), &want_y, tol, &format!("{kind:?} y"));
            let want_dx = product(&cr, &transpose(&wr, input, output), rows, output, input);
            close(&values(x.grad(&grads).unwrap()), &want_dx, tol, &format!("{kind:?} dx"));
            let want_dw = product(&transpose(&xr, rows, input), &cr, input, rows, output);
            close(&values(w.grad(&grads).unwrap()), &want_dw, tol, &format!("{kind:?} dW"));
            let want_db: Vec<f64> =
                (0..output).map(|j| (0..rows).map(|r| cv[r * output + j] as f64).sum()).collect();
            close(&values(b.grad(&grads).unwrap()), &want_db, tol, &format!("{kind:?} db"));
        }
    }

    #[test]
    fn higher_ranks_and_untracked_weights() {
        // A rank-3 input without autodiff, and a detached W under autodiff: only dx and db.
        let device = DeviceKind::Flex.device();
        let x = Tensor::<3>::random([2, 3, 5], Distribution::Uniform(-1.0, 1.0), &device);
        let w = Tensor::<2>::from_data(
            TensorData::new((0..20).map(|i| i as f32 / 8.0).collect(), [5, 4]),
            &device,
        );
        let b = Tensor::<1>::zeros([4], &device);
        let y = values(dense(x.clone(), w.clone(), b.clone()));
        let want = product(&round(&values(x.clone())), &round(&values(w.clone())), 6, 5, 4);
        close(&y, &want, 1e-5, "rank 3");
        let ad = DeviceKind::Flex.autodiff_device();
        let x = Tensor::<2>::random([6, 5], Distribution::Uniform(-1.0, 1.0), &ad).require_grad();
        let w = Tensor::<2>::from_data(TensorData::new(values(w), [5, 4]), &ad);
        let grads = dense(x.clone(), w.clone(), Tensor::<1>::zeros([4], &ad)).sum().backward();
        assert!(x.grad(&grads).is_some());
        assert!(w.grad(&grads).is_none());
    }
}
