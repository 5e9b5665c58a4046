//! Lean batch-1 inference for deployment: an [`Mlp`]'s weights in plain `Vec<f32>`s,
//! preallocated activations, no allocation or dispatch per call. A batched pass (an actor
//! serving several env instances) runs the same one-row kernels layer by layer, so each
//! row's output is bit for bit that of a pass of the row alone.
//!
//! Same arithmetic as the burn model ([`Mlp::forward`]): `Dense -> GELU -> LayerNorm` per
//! hidden layer with the config's GELU form and LayerNorm epsilon. GELU and LayerNorm are
//! written so they vectorize (the exponential and erf are polynomial/rational
//! approximations accurate to a few f32 ulps; libm's scalar `tanhf`/`erff` would cost more
//! than the matrix products at this size). The whole forward pass is compiled three times,
//! for AVX-512, AVX2+FMA and baseline x86-64, and picked at run time.
//!
//! Weights can also be held as IEEE half floats ([`Precision::F16`], converted to f32 in
//! registers as they are read): a 512x4 policy is 3.2 MB in f32, more than this project's
//! CPUs' 2 MB of L2 per core, so a batch-1 pass streams its weights from L3; in f16 they
//! are 1.6 MB. The arithmetic stays f32. [`Precision::Int8`] goes further for the hidden
//! layers ([`crate::nn::int8`]).
use crate::nn::elementwise::{fma, gelu_erf, gelu_tanh, layer_norm};
use crate::nn::int8::{self, Int8Layer};
use crate::nn::{GeluKind, LayerWeights, Mlp};
use anyhow::{Result, ensure};
use half::f16;

/// How the lean path multiplies a vector by a weight matrix.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatVec {
    /// Hand-written row-axpy loop (`y += x_i W_i`, four rows at a time), vectorized over
    /// the outputs. The default: faster than gemm at batch 1 (see `bench_forward`).
    Loop,
    /// The `gemm` crate (what burn-flex uses) with `m = 1`.
    Gemm,
}

/// How the lean path stores the weights it evaluates (in configs: `"f32"`, `"f16"`, `"int8"`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// As trained.
    #[default]
    F32,
    /// Rounded to the nearest IEEE half float ([`to_f16_bits`]); arithmetic in f32.
    F16,
    /// Hidden-to-hidden layers in int8 with per-column scales, their inputs quantized per
    /// call (see [`crate::nn::int8`]); input and output layers in f32.
    Int8,
}

/// Rounds f32 parameters to IEEE half floats (nearest, ties to even), as bit patterns.
pub fn to_f16_bits(flat: &[f32]) -> Vec<u16> {
    flat.iter().map(|&v| f16::from_f32(v).to_bits()).collect()
}

/// The parameters a pass reads: the trained f32 ones, or their half-float bit patterns.
#[derive(Clone, Copy)]
enum Flat<'a> {
    F32(&'a [f32]),
    F16(&'a [u16]),
}

impl<'a> Flat<'a> {
    fn len(&self) -> usize {
        match self {
            Flat::F32(f) => f.len(),
            Flat::F16(f) => f.len(),
        }
    }

    /// `len` parameters from `at` as f32: borrowed, or converted into `scratch`.
    fn f32s<'s>(&self, at: usize, len: usize, scratch: &'s mut [f32]) -> &'s [f32]
    where
        'a: 's,
    {
        match *self {
            Flat::F32(f) => &f[at..at + len],
            Flat::F16(f) => {
                for (d, &h) in scratch[..len].iter_mut().zip(&f[at..at + len]) {
                    *d = f16::from_bits(h).to_f32();
                }
                &scratch[..len]
            }
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Isa {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    Portable,
}

impl Isa {
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("fma") {
                return Isa::Avx512;
            }
            // F16C too, for the half-float weights (every AVX2 CPU has it in practice).
            if is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
                && is_x86_feature_detected!("f16c")
            {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }
}

/// One layer of an [`MlpLayout`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerShape {
    pub input: usize,
    pub output: usize,
    pub layer_norm: bool,
}

/// Where each layer's parameters sit in one flat `f32` buffer: per layer, in order, the
/// row-major `[input, output]` kernel, the bias, then LayerNorm's gamma and beta if it has
/// one. One flat buffer is what the runtime publishes as a single shared-memory sample,
/// which every actor evaluates in place ([`InferenceMlp::forward_with`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MlpLayout {
    pub layers: Vec<LayerShape>,
}

impl MlpLayout {
    /// Floats in the flat buffer.
    pub fn len(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.input * l.output + l.output + if l.layer_norm { 2 * l.output } else { 0 })
            .sum()
    }

    pub fn is_empty(&self) -> bool {
        self.layers.is_empty()
    }
}

/// Offsets of one layer's parameters in the flat buffer.
#[derive(Clone, Copy, Debug)]
struct Layer {
    input: usize,
    output: usize,
    weight: usize,
    bias: usize,
    norm: Option<(usize, usize)>,
}

/// A batch-1 (or layer-by-layer batched) MLP evaluator built from an [`Mlp`]'s exported weights.
#[derive(Clone, Debug)]
pub struct InferenceMlp {
    layers: Vec<Layer>,
    layout: MlpLayout,
    flat: Vec<f32>,
    /// `flat` rounded to half floats when [`Precision::F16`] is chosen, else empty.
    flat16: Vec<u16>,
    /// Per layer, its int8 kernel when [`Precision::Int8`] is chosen; else empty.
    int8: Vec<Option<Int8Layer>>,
    vnni: bool,
    gelu: GeluKind,
    eps: f32,
    /// Activations, ping-ponged between layers: `rows` rows of `widest` values each.
    a: Vec<f32>,
    b: Vec<f32>,
    /// Widest layer input or output: the row stride of `a` and `b`.
    widest: usize,
    /// Rows of the last pass.
    rows: usize,
    /// The last batched pass's outputs, row after row.
    batch_out: Vec<f32>,
    /// Bias, gamma and beta of one layer converted from f16.
    params: Vec<f32>,
    kernel: MatVec,
    isa: Isa,
    out_in_a: bool,
}

impl InferenceMlp {
    /// Copies `mlp`'s current weights.
    pub fn from_mlp(mlp: &Mlp) -> Self {
        let cfg = mlp.config();
        Self::from_weights(mlp.export_weights(), cfg.gelu, cfg.layer_norm_eps)
            .expect("an Mlp's weights are consistent")
    }

    /// Builds from per-layer weights (input layer first; row-major `[input, output]`
    /// kernels), the GELU form and LayerNorm epsilon.
    pub fn from_weights(weights: Vec<LayerWeights>, gelu: GeluKind, layer_norm_eps: f64) -> Result<Self> {
        ensure!(!weights.is_empty(), "an MLP needs at least one layer");
        let last = weights.len() - 1;
        let mut shapes = Vec::with_capacity(weights.len());
        let mut flat = Vec::new();
        for (i, w) in weights.into_iter().enumerate() {
            ensure!(
                w.weight.len() == w.input * w.output,
                "layer {i}: kernel has {} values, not {}x{}",
                w.weight.len(),
                w.input,
                w.output
            );
            ensure!(
                w.bias.len() == w.output,
                "layer {i}: bias has {} values, not {}",
                w.bias.len(),
                w.output
            );
            if let Some(prev) = shapes.last().map(|l: &LayerShape| l.output) {
                ensure!(
                    prev == w.input,
                    "layer {i} takes {} inputs but layer {} gives {prev}",
                    w.input,
                    i - 1
                );
            }
            if let Some((g, b)) = &w.norm {
                ensure!(i < last, "the output layer has no LayerNorm");
                ensure!(
                    g.len() == w.output && b.len() == w.output,
                    "layer {i}: LayerNorm size differs from {}",
                    w.output
                );
            }
            shapes.push(LayerShape { input: w.input, output: w.output, layer_norm: w.norm.is_some() });
            flat.extend_from_slice(&w.weight);
            flat.extend_from_slice(&w.bias);
            if let Some((g, b)) = &w.norm {
                flat.extend_from_slice(g);
                flat.extend_from_slice(b);
            }
        }
        let mut net = Self::from_layout(MlpLayout { layers: shapes }, gelu, layer_norm_eps)?;
        net.flat = flat;
        Ok(net)
    }

    /// An evaluator for networks of `layout` whose parameters live elsewhere (e.g. in a
    /// shared-memory sample): use it with [`forward_with`](Self::forward_with). Its own
    /// parameters are zeros.
    pub fn from_layout(layout: MlpLayout, gelu: GeluKind, layer_norm_eps: f64) -> Result<Self> {
        ensure!(!layout.layers.is_empty(), "an MLP needs at least one layer");
        let last = layout.layers.len() - 1;
        let (mut widest, mut at) = (0, 0);
        let mut layers = Vec::with_capacity(layout.layers.len());
        for (i, l) in layout.layers.iter().enumerate() {
            ensure!(l.input > 0 && l.output > 0, "layer {i} has a zero size");
            ensure!(!(l.layer_norm && i == last), "the output layer has no LayerNorm");
            if i > 0 {
                ensure!(
                    layout.layers[i - 1].output == l.input,
                    "layer {i} input differs from layer {}",
                    i - 1
                );
            }
            let weight = at;
            let bias = weight + l.input * l.output;
            at = bias + l.output;
            let norm = l.layer_norm.then(|| {
                at += 2 * l.output;
                (bias + l.output, bias + 2 * l.output)
            });
            layers.push(Layer { input: l.input, output: l.output, weight, bias, norm });
            widest = widest.max(l.output).max(l.input);
        }
        Ok(Self {
            layers,
            flat: vec![0.0; layout.len()],
            flat16: Vec::new(),
            int8: Vec::new(),
            vnni: int8::vnni_detected(),
            layout,
            gelu,
            eps: layer_norm_eps as f32,
            a: vec![0.0; widest],
            b: vec![0.0; widest],
            widest,
            rows: 1,
            batch_out: Vec::new(),
            params: vec![0.0; 3 * widest],
            kernel: MatVec::Loop,
            isa: Isa::detect(),
            out_in_a: false,
        })
    }

    pub fn layout(&self) -> &MlpLayout {
        &self.layout
    }

    /// The parameters in [`MlpLayout`] order.
    pub fn flat_weights(&self) -> &[f32] {
        &self.flat
    }

    pub fn gelu(&self) -> GeluKind {
        self.gelu
    }

    pub fn layer_norm_eps(&self) -> f32 {
        self.eps
    }

    /// Chooses the matrix-vector kernel.
    pub fn with_kernel(mut self, kernel: MatVec) -> Self {
        self.kernel = kernel;
        self
    }

    /// Chooses how [`forward`](Self::forward) stores this network's own weights.
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.derive(precision);
        self
    }

    /// Builds `flat`'s form in `precision`.
    fn derive(&mut self, precision: Precision) {
        self.flat16 = match precision {
            Precision::F16 => to_f16_bits(&self.flat),
            Precision::F32 | Precision::Int8 => Vec::new(),
        };
        self.int8 = match precision {
            Precision::Int8 => {
                let n = self.layers.len();
                let flat = &self.flat;
                let layers = self.layers.iter().enumerate();
                layers
                    .map(|(i, l)| {
                        int8::quantizes(i, n).then(|| {
                            Int8Layer::quantize(
                                &flat[l.weight..l.weight + l.input * l.output],
                                l.input,
                                l.output,
                            )
                        })
                    })
                    .collect()
            }
            Precision::F32 | Precision::F16 => Vec::new(),
        };
    }

    /// Replaces this network's own parameters (in its [`MlpLayout`]) and re-derives their
    /// reduced-precision form, if one was chosen.
    pub fn set_weights(&mut self, flat: &[f32]) {
        assert_eq!(flat.len(), self.layout.len(), "InferenceMlp parameter count");
        self.flat.copy_from_slice(flat);
        self.derive(self.precision());
    }

    pub fn precision(&self) -> Precision {
        if !self.flat16.is_empty() {
            Precision::F16
        } else if !self.int8.is_empty() {
            Precision::Int8
        } else {
            Precision::F32
        }
    }

    /// Input features.
    pub fn input_len(&self) -> usize {
        self.layers[0].input
    }

    /// Output features.
    pub fn output_len(&self) -> usize {
        self.layers[self.layers.len() - 1].output
    }

    /// Evaluates the network on one input vector; the result lives until the next call.
    pub fn forward(&mut self, x: &[f32]) -> &[f32] {
        if self.flat16.is_empty() {
            let flat = std::mem::take(&mut self.flat);
            let mut int8 = std::mem::take(&mut self.int8);
            self.run(Flat::F32(&flat), &mut int8, x, 1);
            (self.flat, self.int8) = (flat, int8);
        } else {
            let flat = std::mem::take(&mut self.flat16);
            self.run(Flat::F16(&flat), &mut [], x, 1);
            self.flat16 = flat;
        }
        self.output()
    }

    /// Evaluates the network on `rows` input vectors laid end to end in `xs`, layer by
    /// layer (each layer's weights are read once for all rows while they sit in cache);
    /// returns the `rows` outputs end to end. Each row's result is bit for bit what
    /// [`forward`](Self::forward) gives for it alone: every row goes through the same
    /// per-row kernels in the same order.
    pub fn forward_batch(&mut self, xs: &[f32], rows: usize) -> &[f32] {
        if self.flat16.is_empty() {
            let flat = std::mem::take(&mut self.flat);
            let mut int8 = std::mem::take(&mut self.int8);
            self.run(Flat::F32(&flat), &mut int8, xs, rows);
            (self.flat, self.int8) = (flat, int8);
        } else {
            let flat = std::mem::take(&mut self.flat16);
            self.run(Flat::F16(&flat), &mut [], xs, rows);
            self.flat16 = flat;
        }
        self.batch_output()
    }

    /// [`forward_batch`](Self::forward_batch) with the parameters `flat` read where they
    /// are, as [`forward_with`](Self::forward_with).
    pub fn forward_batch_with(&mut self, flat: &[f32], xs: &[f32], rows: usize) -> &[f32] {
        assert_eq!(flat.len(), self.layout.len(), "InferenceMlp parameter count");
        self.run(Flat::F32(flat), &mut [], xs, rows);
        self.batch_output()
    }

    /// The last pass's rows, compacted from the activation stride.
    fn batch_output(&mut self) -> &[f32] {
        let (n_out, w) = (self.output_len(), self.widest);
        let src = if self.out_in_a { &self.a } else { &self.b };
        self.batch_out.clear();
        for r in 0..self.rows {
            self.batch_out.extend_from_slice(&src[r * w..r * w + n_out]);
        }
        &self.batch_out
    }

    /// Evaluates the network with the parameters `flat` (in this network's
    /// [`MlpLayout`]) instead of its own, reading them where they are.
    pub fn forward_with(&mut self, flat: &[f32], x: &[f32]) -> &[f32] {
        assert_eq!(flat.len(), self.layout.len(), "InferenceMlp parameter count");
        self.run(Flat::F32(flat), &mut [], x, 1);
        self.output()
    }

    /// [`forward_with`](Self::forward_with) for half-float parameters ([`to_f16_bits`]).
    pub fn forward_with_f16(&mut self, flat: &[u16], x: &[f32]) -> &[f32] {
        assert_eq!(flat.len(), self.layout.len(), "InferenceMlp parameter count");
        self.run(Flat::F16(flat), &mut [], x, 1);
        self.output()
    }

    fn output(&self) -> &[f32] {
        let n_out = self.output_len();
        if self.out_in_a { &self.a[..n_out] } else { &self.b[..n_out] }
    }

    /// One pass over `rows` inputs; `int8` holds the layers evaluated in int8 (empty: none).
    fn run(&mut self, flat: Flat<'_>, int8: &mut [Option<Int8Layer>], x: &[f32], rows: usize) {
        assert!(rows > 0, "InferenceMlp pass of no rows");
        assert_eq!(x.len(), rows * self.input_len(), "InferenceMlp input length");
        debug_assert_eq!(flat.len(), self.layout.len());
        if self.a.len() < rows * self.widest {
            self.a.resize(rows * self.widest, 0.0);
            self.b.resize(rows * self.widest, 0.0);
        }
        self.rows = rows;
        let Self { layers, gelu, eps, a, b, params, kernel, isa, vnni, widest, .. } = self;
        let (gelu, eps, kernel, isa, vnni, stride) = (*gelu, *eps, *kernel, *isa, *vnni, *widest);
        let args = Args { layers, flat, int8, vnni, gelu, eps, kernel, isa, x, rows, stride, a, b, params };
        let in_a = match isa {
            // SAFETY: the features these functions are compiled for were detected at run time.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { forward_avx512(args) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { forward_avx2(args) },
            Isa::Portable => forward_body::<false>(args),
        };
        self.out_in_a = in_a;
    }

    /// Like [`forward`](Self::forward), copying the result into `out`.
    pub fn forward_into(&mut self, x: &[f32], out: &mut [f32]) {
        out.copy_from_slice(self.forward(x));
    }
}

struct Args<'a> {
    layers: &'a [Layer],
    flat: Flat<'a>,
    int8: &'a mut [Option<Int8Layer>],
    vnni: bool,
    gelu: GeluKind,
    eps: f32,
    kernel: MatVec,
    isa: Isa,
    x: &'a [f32],
    rows: usize,
    /// Row stride of `a` and `b`.
    stride: usize,
    a: &'a mut [f32],
    b: &'a mut [f32],
    params: &'a mut [f32],
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn forward_avx512(args: Args<'_>) -> bool {
    forward_body::<true>(args)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn forward_avx2(args: Args<'_>) -> bool {
    forward_body::<true>(args)
}

/// Runs every layer over every row, ping-ponging between `a` and `b` (row r of a layer's
/// activations at `r * stride`); returns whether the output is in `a`. A layer's
/// parameters are converted once and then applied to the rows one by one with the
/// one-row kernels, so a row's result does not depend on the others.
#[inline(always)]
fn forward_body<const FMA: bool>(args: Args<'_>) -> bool {
    let Args { layers, flat, int8, vnni, gelu, eps, kernel, isa, x, rows, stride, a, b, params } = args;
    let last = layers.len() - 1;
    let mut in_a = false; // where the current input lives (initially `x`)
    for (i, layer) in layers.iter().enumerate() {
        let (bias_buf, rest) = params.split_at_mut(layer.output);
        let (gamma_buf, beta_buf) = rest.split_at_mut(layer.output);
        let bias = flat.f32s(layer.bias, layer.output, bias_buf);
        let norm = layer
            .norm
            .map(|(g, be)| (flat.f32s(g, layer.output, gamma_buf), flat.f32s(be, layer.output, beta_buf)));
        let (w_at, w_len) = (layer.weight, layer.input * layer.output);
        for r in 0..rows {
            let at = r * stride;
            let (src, dst): (&[f32], &mut [f32]) = if i == 0 {
                (&x[r * layer.input..(r + 1) * layer.input], &mut a[at..at + layer.output])
            } else if in_a {
                (&a[at..at + layer.input], &mut b[at..at + layer.output])
            } else {
                (&b[at..at + layer.input], &mut a[at..at + layer.output])
            };
            match (flat, kernel) {
                _ if int8.get(i).is_some_and(Option::is_some) => {
                    int8[i].as_mut().expect("checked").matvec(vnni, src, bias, dst)
                }
                (Flat::F32(f), MatVec::Loop) => matvec::<FMA>(src, &f[w_at..w_at + w_len], bias, dst),
                (Flat::F32(f), MatVec::Gemm) => matvec_gemm(src, &f[w_at..w_at + w_len], bias, dst),
                (Flat::F16(f), _) => matvec_f16(isa, src, &f[w_at..w_at + w_len], bias, dst),
            }
            if i < last {
                match gelu {
                    GeluKind::Tanh => dst.iter_mut().for_each(|v| *v = gelu_tanh::<FMA>(*v)),
                    GeluKind::Erf => dst.iter_mut().for_each(|v| *v = gelu_erf::<FMA>(*v)),
                }
                if let Some((gamma, beta)) = norm {
                    layer_norm::<FMA>(dst, gamma, beta, eps);
                }
            }
        }
        in_a = if i == 0 { true } else { !in_a };
    }
    in_a
}

/// `y = x W + bias` with `W` as half-float bit patterns, widened to f32 as it is loaded.
fn matvec_f16(isa: Isa, x: &[f32], w: &[u16], bias: &[f32], y: &mut [f32]) {
    assert_eq!(w.len(), x.len() * y.len());
    match isa {
        // SAFETY: `isa` was detected at run time (AVX-512F implies F16C's zmm form).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { matvec_f16_avx512(x, w, bias, y) },
        // SAFETY: AVX2, FMA and F16C were detected at run time (`Isa::detect`).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { matvec_f16_avx2(x, w, bias, y) },
        Isa::Portable => {
            y.copy_from_slice(bias);
            for (&xi, wi) in x.iter().zip(w.chunks_exact(y.len())) {
                for (yj, &h) in y.iter_mut().zip(wi) {
                    *yj += xi * f16::from_bits(h).to_f32();
                }
            }
        }
    }
}

/// One shape for both widths: four weight rows per pass over `y`, `LANES` outputs per
/// register, the ragged end of each row in scalar code.
macro_rules! matvec_f16_simd {
    ($name:ident, $features:literal, $lanes:literal, $load:expr, $splat:expr, $fma:expr, $loadf:expr, $store:expr) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        fn $name(x: &[f32], w: &[u16], bias: &[f32], y: &mut [f32]) {
            let n = y.len();
            y.copy_from_slice(bias);
            let vec_n = n / $lanes * $lanes;
            let full = x.len() / 4 * 4;
            let yp = y.as_mut_ptr();
            let wp = w.as_ptr();
            let tail = |y: &mut [f32], r: usize, xr: f32| {
                for j in vec_n..n {
                    y[j] += xr * f16::from_bits(w[r * n + j]).to_f32();
                }
            };
            for r in (0..full).step_by(4) {
                let xs = [$splat(x[r]), $splat(x[r + 1]), $splat(x[r + 2]), $splat(x[r + 3])];
                let mut j = 0;
                while j < vec_n {
                    // SAFETY: rows r..r+4 exist (r + 3 < full <= x.len()) and j + LANES <= n,
                    // so every read is inside `w` (x.len() * n values) and `y` (n values).
                    unsafe {
                        let mut acc = $loadf(yp.add(j));
                        for (k, &xk) in xs.iter().enumerate() {
                            acc = $fma(xk, $load(wp.add((r + k) * n + j)), acc);
                        }
                        $store(yp.add(j), acc);
                    }
                    j += $lanes;
                }
                for k in 0..4 {
                    tail(y, r + k, x[r + k]);
                }
            }
            for r in full..x.len() {
                let xr = $splat(x[r]);
                let mut j = 0;
                while j < vec_n {
                    // SAFETY: as above, for the single row r < x.len().
                    unsafe { $store(yp.add(j), $fma(xr, $load(wp.add(r * n + j)), $loadf(yp.add(j)))) };
                    j += $lanes;
                }
                tail(y, r, x[r]);
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64 as x86;

matvec_f16_simd!(
    matvec_f16_avx512,
    "avx512f",
    16,
    |p: *const u16| x86::_mm512_cvtph_ps(x86::_mm256_loadu_si256(p as *const x86::__m256i)),
    |v: f32| x86::_mm512_set1_ps(v),
    |a, b, c| x86::_mm512_fmadd_ps(a, b, c),
    |p: *const f32| x86::_mm512_loadu_ps(p),
    |p: *mut f32, v| x86::_mm512_storeu_ps(p, v)
);

matvec_f16_simd!(
    matvec_f16_avx2,
    "avx2,fma,f16c",
    8,
    |p: *const u16| x86::_mm256_cvtph_ps(x86::_mm_loadu_si128(p as *const x86::__m128i)),
    |v: f32| x86::_mm256_set1_ps(v),
    |a, b, c| x86::_mm256_fmadd_ps(a, b, c),
    |p: *const f32| x86::_mm256_loadu_ps(p),
    |p: *mut f32, v| x86::_mm256_storeu_ps(p, v)
);

/// `y = x W + bias`, `W` row-major `[x.len(), y.len()]`.
#[inline(always)]
fn matvec<const FMA: bool>(x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    let n = y.len();
    y.copy_from_slice(bias);
    let full = x.len() / 4 * 4;
    for (xs, w4) in x[..full].chunks_exact(4).zip(w.chunks_exact(4 * n)) {
        let (w0, rest) = w4.split_at(n);
        let (w1, rest) = rest.split_at(n);
        let (w2, w3) = rest.split_at(n);
        let (x0, x1, x2, x3) = (xs[0], xs[1], xs[2], xs[3]);
        for ((((yj, &a), &b), &c), &d) in y.iter_mut().zip(w0).zip(w1).zip(w2).zip(w3) {
            *yj = fma::<FMA>(x3, d, fma::<FMA>(x2, c, fma::<FMA>(x1, b, fma::<FMA>(x0, a, *yj))));
        }
    }
    for (&xi, wi) in x[full..].iter().zip(w[full * n..].chunks_exact(n)) {
        for (yj, &wj) in y.iter_mut().zip(wi) {
            *yj = fma::<FMA>(xi, wj, *yj);
        }
    }
}

fn matvec_gemm(x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    let (k, n) = (x.len(), y.len());
    assert_eq!(w.len(), k * n);
    y.copy_from_slice(bias);
    // SAFETY: dst is 1 x n (row stride n, column stride 1), lhs 1 x k, rhs k x n row-major;
    // the slices have exactly those lengths (checked above and by the caller).
    unsafe {
        gemm::gemm(
            1,
            n,
            k,
            y.as_mut_ptr(),
            1,
            n as isize,
            true,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            1,
            n as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{DeviceKind, MlpConfig};
    use burn::tensor::{Tensor, TensorData};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Randomizes biases and LayerNorm parameters too (they start at 0 and 1).
    fn perturbed(cfg: &MlpConfig, seed: u64) -> Mlp {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let device = DeviceKind::Flex.device();
        let mut w = cfg.init(seed, &device).unwrap().export_weights();
        for l in &mut w {
            l.bias.iter_mut().for_each(|b| *b = rng.random_range(-0.2..0.2));
            if let Some((g, b)) = &mut l.norm {
                g.iter_mut().for_each(|v| *v = rng.random_range(0.5..1.5));
                b.iter_mut().for_each(|v| *v = rng.random_range(-0.3..0.3));
            }
        }
        let mut mlp = cfg.init(seed, &device).unwrap();
        for (layer, lw) in mlp.layers.iter_mut().zip(&w) {
            let bias = Tensor::<1>::from_data(TensorData::new(lw.bias.clone(), [lw.output]), &device);
            layer.bias = layer.bias.take().map(|p| p.map(|_| bias));
        }
        for (norm, lw) in mlp.norms.iter_mut().zip(&w) {
            let (g, b) = lw.norm.clone().unwrap();
            let g = Tensor::<1>::from_data(TensorData::new(g, [lw.output]), &device);
            let b = Tensor::<1>::from_data(TensorData::new(b, [lw.output]), &device);
            norm.gamma = norm.gamma.clone().map(|_| g);
            norm.beta = norm.beta.take().map(|p| p.map(|_| b));
        }
        assert_eq!(mlp.export_weights(), w);
        mlp
    }

    fn check(cfg: &MlpConfig, seed: u64) {
        let mlp = perturbed(cfg, seed);
        let device = DeviceKind::Flex.device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
        for kernel in [MatVec::Loop, MatVec::Gemm] {
            let mut lean = InferenceMlp::from_mlp(&mlp).with_kernel(kernel);
            for _ in 0..5 {
                let x: Vec<f32> = (0..cfg.input).map(|_| rng.random_range(-3.0..3.0)).collect();
                let want: Vec<f32> = mlp
                    .forward(Tensor::<2>::from_data(TensorData::new(x.clone(), [1, cfg.input]), &device))
                    .into_data()
                    .try_to_vec::<f32>()
                    .unwrap();
                let got = lean.forward(&x).to_vec();
                assert_eq!(got.len(), cfg.output);
                let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                assert!(scale > 1e-3, "degenerate test output {want:?}");
                for (g, w) in got.iter().zip(&want) {
                    assert!(
                        (g - w).abs() <= 1e-5 * w.abs().max(scale),
                        "{cfg:?} {kernel:?}: {g} vs {w} (scale {scale})"
                    );
                }
            }
        }
    }

    #[test]
    fn matches_burn_on_the_deployment_net() {
        for layer_norm in [true, false] {
            for gelu in [GeluKind::Tanh, GeluKind::Erf] {
                let mut cfg = MlpConfig::new(20, &[512, 512, 512, 512], 6, layer_norm);
                cfg.gelu = gelu;
                check(&cfg, 1);
            }
        }
    }

    #[test]
    fn matches_burn_on_small_nets() {
        for layer_norm in [true, false] {
            for gelu in [GeluKind::Tanh, GeluKind::Erf] {
                let mut cfg = MlpConfig::new(5, &[7, 3], 2, layer_norm);
                cfg.gelu = gelu;
                check(&cfg, 2);
                cfg.hidden = vec![];
                check(&cfg, 3);
            }
        }
    }

    /// Every instruction set this machine runs, portable first.
    fn isas() -> Vec<Isa> {
        let mut all = vec![Isa::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
                && is_x86_feature_detected!("f16c")
            {
                all.push(Isa::Avx2);
            }
            if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("fma") {
                all.push(Isa::Avx512);
            }
        }
        all
    }

    #[test]
    fn f16_weights_compute_what_f32_does_on_the_rounded_weights() {
        // Odd widths exercise the scalar ends of the SIMD rows (16 and 8 lanes) and the
        // rows left over after groups of four.
        for (cfg, seed) in [
            (MlpConfig::new(20, &[512, 512, 512, 512], 6, true), 4),
            (MlpConfig::new(7, &[37, 19], 3, true), 5),
            (MlpConfig::new(5, &[], 2, false), 6),
        ] {
            let mlp = perturbed(&cfg, seed);
            let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
            let x: Vec<f32> = (0..cfg.input).map(|_| rng.random_range(-3.0..3.0)).collect();
            for isa in isas() {
                let mut half = InferenceMlp::from_mlp(&mlp).with_precision(Precision::F16);
                half.isa = isa;
                assert_eq!(half.precision(), Precision::F16);
                let mut rounded = InferenceMlp::from_mlp(&mlp);
                rounded.isa = isa;
                rounded.flat = rounded.flat.iter().map(|&v| f16::from_f32(v).to_f32()).collect();
                let want = rounded.forward(&x).to_vec();
                let got = half.forward(&x).to_vec();
                let from_bits = half.clone().forward_with_f16(&to_f16_bits(&rounded.flat), &x).to_vec();
                let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                for ((g, b), w) in got.iter().zip(&from_bits).zip(&want) {
                    assert!((g - w).abs() <= 1e-5 * scale, "{cfg:?} {isa:?}: {g} vs {w}");
                    assert_eq!(g, b, "{cfg:?} {isa:?}: own weights vs the same bits passed in");
                }
                // Against the f32 network itself, the rounding shows: ~2^-11 per weight.
                let exact = InferenceMlp::from_mlp(&mlp).forward(&x).to_vec();
                let err = got.iter().zip(&exact).fold(0.0f32, |m, (g, e)| m.max((g - e).abs()));
                assert!(err > 0.0 && err <= 2e-2 * scale, "{cfg:?} {isa:?}: f16 error {err} (scale {scale})");
            }
        }
    }

    #[test]
    fn int8_hidden_layers_stay_close_to_f32() {
        for (cfg, seed) in [
            (MlpConfig::new(20, &[512, 512, 512, 512], 6, true), 8),
            (MlpConfig::new(7, &[37, 19], 3, true), 9),
        ] {
            let mlp = perturbed(&cfg, seed);
            let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
            let mut exact = InferenceMlp::from_mlp(&mlp);
            let mut quant = InferenceMlp::from_mlp(&mlp).with_precision(Precision::Int8);
            assert_eq!(quant.precision(), Precision::Int8);
            let quantized = quant.int8.iter().filter(|l| l.is_some()).count();
            assert_eq!(quantized, cfg.hidden.len() - 1, "hidden-to-hidden layers only");
            for _ in 0..5 {
                let x: Vec<f32> = (0..cfg.input).map(|_| rng.random_range(-3.0..3.0)).collect();
                let want = exact.forward(&x).to_vec();
                quant.vnni = false;
                let portable = quant.forward(&x).to_vec();
                if int8::vnni_detected() {
                    quant.vnni = true;
                    assert_eq!(quant.forward(&x), &portable[..], "{cfg:?}: VNNI vs portable");
                }
                let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let err = portable.iter().zip(&want).fold(0.0f32, |m, (g, e)| m.max((g - e).abs()));
                assert!(err > 0.0 && err <= 3e-2 * scale, "{cfg:?}: int8 error {err} (scale {scale})");
            }
            // Parameters passed in are f32 and evaluated as such.
            let flat = exact.flat_weights().to_vec();
            let x: Vec<f32> = (0..cfg.input).map(|_| rng.random_range(-3.0..3.0)).collect();
            assert_eq!(quant.forward_with(&flat, &x), exact.forward(&x));
        }
    }

    #[test]
    fn a_batched_pass_gives_each_row_what_a_pass_of_that_row_alone_does() {
        // Odd widths (the SIMD rows' scalar ends), the paper's policy size, and no hidden
        // layer; every precision and both f32 kernels; one pass of a batch after a pass of
        // another size, so stale activations of a longer batch cannot leak in.
        for (cfg, seed) in [
            (MlpConfig::new(7, &[37, 19], 3, true), 11),
            (MlpConfig::new(20, &[512, 512, 512, 512], 6, true), 12),
            (MlpConfig::new(5, &[], 2, false), 13),
        ] {
            let mlp = perturbed(&cfg, seed);
            let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
            let nets = [
                InferenceMlp::from_mlp(&mlp),
                InferenceMlp::from_mlp(&mlp).with_kernel(MatVec::Gemm),
                InferenceMlp::from_mlp(&mlp).with_precision(Precision::F16),
                InferenceMlp::from_mlp(&mlp).with_precision(Precision::Int8),
            ];
            for mut net in nets {
                let (flat, precision) = (net.flat_weights().to_vec(), net.precision());
                for rows in [5, 3, 1] {
                    let xs: Vec<f32> = (0..rows * cfg.input).map(|_| rng.random_range(-3.0..3.0)).collect();
                    let alone: Vec<f32> =
                        xs.chunks(cfg.input).flat_map(|x| net.forward(x).to_vec()).collect();
                    assert_eq!(net.forward_batch(&xs, rows), &alone[..], "{cfg:?} {precision:?}");
                    let alone_with: Vec<f32> =
                        xs.chunks(cfg.input).flat_map(|x| net.forward_with(&flat, x).to_vec()).collect();
                    assert_eq!(net.forward_batch_with(&flat, &xs, rows), &alone_with[..], "{cfg:?} in place");
                }
            }
        }
    }

    #[test]
    fn rejects_inconsistent_weights() {
        let cfg = MlpConfig::new(3, &[4], 2, true);
        let mut w = cfg.init(0, &DeviceKind::Flex.device()).unwrap().export_weights();
        w[1].input = 5;
        assert!(InferenceMlp::from_weights(w, GeluKind::Tanh, 1e-6).is_err());
        assert!(InferenceMlp::from_weights(vec![], GeluKind::Tanh, 1e-6).is_err());
    }
}
