//! Scalar f32 math written to vectorize: the exponential, erf, both GELU forms and their
//! derivatives, LayerNorm over one row. libm's scalar `expf`/`tanhf`/`erff` would cost more
//! than the matrix products they sit between. Used by the lean inference path
//! ([`crate::nn::infer`]) and the fused training activations ([`crate::nn::fused`]).
//!
//! Every function takes `FMA`: whether `mul_add` may be used (true only inside code
//! compiled for a CPU with FMA; elsewhere `mul_add` is a slow libm call).

#[inline(always)]
pub(crate) fn fma<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// `exp(x)` for f32 without libm: Cody-Waite reduction by ln 2, degree-7 Taylor polynomial
/// on `|r| <= ln2/2` (truncation error < 1e-8 relative), exponent by bit assembly. Inputs
/// are clamped to [-87, 88] so the result stays a normal float.
#[inline(always)]
pub(crate) fn exp_f32<const FMA: bool>(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.0, 88.0);
    // Adding 1.5·2^23 rounds to the nearest integer n and leaves n in the low mantissa bits
    // of `shifted` (bits = 0x4B40_0000 + n): the exponent below is integer arithmetic on those
    // bits, because a float-to-int `as` cast saturates and checks for NaN, which keeps the
    // loops around this function from vectorizing.
    let shifted = x * std::f32::consts::LOG2_E + 12_582_912.0;
    let n = shifted - 12_582_912.0;
    let r = fma::<FMA>(-n, LN2_LO, fma::<FMA>(-n, LN2_HI, x));
    let mut p = 1.0 / 5040.0;
    p = fma::<FMA>(p, r, 1.0 / 720.0);
    p = fma::<FMA>(p, r, 1.0 / 120.0);
    p = fma::<FMA>(p, r, 1.0 / 24.0);
    p = fma::<FMA>(p, r, 1.0 / 6.0);
    p = fma::<FMA>(p, r, 0.5);
    p = fma::<FMA>(p, r, 1.0);
    p = fma::<FMA>(p, r, 1.0);
    p * f32::from_bits(shifted.to_bits().wrapping_sub(0x4B40_0000 - 127) << 23)
}

/// Tanh-approximate GELU, `0.5 x (1 + tanh(u)) = x / (1 + exp(-2u))`,
/// `u = sqrt(2/pi) (x + 0.044715 x^3)`.
#[inline(always)]
pub(crate) fn gelu_tanh<const FMA: bool>(x: f32) -> f32 {
    const K: f32 = 0.797_884_6; // sqrt(2/pi)
    let u = K * fma::<FMA>(0.044_715 * x * x, x, x);
    x / (1.0 + exp_f32::<FMA>(-2.0 * u))
}

/// `erf(x)` for f32: the rational approximation Eigen and XLA use for float erf
/// (odd degree-13 numerator over even degree-8 denominator on [-4, 4]; erf(±4) rounds to ±1
/// in f32), accurate to a few ulps.
#[inline(always)]
pub(crate) fn erf_f32<const FMA: bool>(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = -2.726_142_3e-10;
    p = fma::<FMA>(p, x2, 2.770_681_4e-8);
    p = fma::<FMA>(p, x2, -2.101_024e-6);
    p = fma::<FMA>(p, x2, -5.692_506_4e-5);
    p = fma::<FMA>(p, x2, -7.349_906_3e-4);
    p = fma::<FMA>(p, x2, -2.954_600_5e-3);
    p = fma::<FMA>(p, x2, -1.609_603_3e-2);
    let mut q = -1.456_607_2e-5;
    q = fma::<FMA>(q, x2, -2.133_740_6e-4);
    q = fma::<FMA>(q, x2, -1.682_827e-3);
    q = fma::<FMA>(q, x2, -7.373_329_5e-3);
    q = fma::<FMA>(q, x2, -1.426_474e-2);
    x * p / q
}

/// Exact GELU, `0.5 x (1 + erf(x / sqrt 2))`.
#[inline(always)]
pub(crate) fn gelu_erf<const FMA: bool>(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_f32::<FMA>(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// In-place LayerNorm over the whole vector (biased variance, as burn and Flax).
#[inline(always)]
pub(crate) fn layer_norm<const FMA: bool>(v: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) {
    let n = v.len() as f32;
    let mean = sum_lanes(v, |x| x) / n;
    let var = sum_lanes(v, |x| (x - mean) * (x - mean)) / n;
    let inv = 1.0 / (var + eps).sqrt();
    for ((x, &g), &b) in v.iter_mut().zip(gamma).zip(beta) {
        *x = fma::<FMA>((*x - mean) * inv, g, b);
    }
}

/// `Σ f(v_i)` in 16 independent lanes, so the loop vectorizes without reassociation licence.
#[inline(always)]
pub(crate) fn sum_lanes(v: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    dot_lanes(v, v, |x, _| f(x))
}

/// `Σ f(a_i, b_i)` in 16 independent lanes.
#[inline(always)]
pub(crate) fn dot_lanes(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let rest: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(&x, &y)| f(x, y)).sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..16 {
            acc[k] += f(x[k], y[k]);
        }
    }
    acc.iter().sum::<f32>() + rest
}

/// Tanh-approximate GELU and its derivative: with `s = σ(2u)`, `u = K (x + A x³)`,
/// `gelu(x) = x s` and `gelu'(x) = s + x s (1 - s) 2K (1 + 3A x²)`.
#[inline(always)]
pub(crate) fn gelu_tanh_and_grad<const FMA: bool>(x: f32) -> (f32, f32) {
    const K: f32 = 0.797_884_6; // sqrt(2/pi)
    const A: f32 = 0.044_715;
    let x2 = x * x;
    let u = K * fma::<FMA>(A * x2, x, x);
    let s = 1.0 / (1.0 + exp_f32::<FMA>(-2.0 * u));
    let du = 2.0 * K * fma::<FMA>(3.0 * A, x2, 1.0);
    (x * s, fma::<FMA>(x * s * (1.0 - s), du, s))
}

/// Exact GELU and its derivative, `Φ(x) + x φ(x)`.
#[inline(always)]
pub(crate) fn gelu_erf_and_grad<const FMA: bool>(x: f32) -> (f32, f32) {
    const INV_SQRT_2PI: f32 = 0.398_942_3;
    let cdf = 0.5 * (1.0 + erf_f32::<FMA>(x * std::f32::consts::FRAC_1_SQRT_2));
    let pdf = INV_SQRT_2PI * exp_f32::<FMA>(-0.5 * x * x);
    (x * cdf, fma::<FMA>(x, pdf, cdf))
}

/// erf in f64 by its Maclaurin series (|z| ≤ 6 / sqrt 2 in the tests), the tests' reference.
#[cfg(test)]
pub(crate) fn erf_series(z: f64) -> f64 {
    let (mut term, mut sum) = (z, z);
    for n in 1..300 {
        term *= -z * z / n as f64;
        sum += term / (2 * n + 1) as f64;
    }
    sum * 2.0 / std::f64::consts::PI.sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn elementwise_functions_are_accurate() {
        // Reference values in f64.
        let erf_ref = erf_series;
        let mut max_exp = 0.0f64;
        let mut max_erf = 0.0f64;
        let mut max_gelu = 0.0f64;
        for i in -4000..=4000 {
            let x = i as f32 / 1000.0;
            for fma in [false, true] {
                let (e, r, g) = if fma {
                    (exp_f32::<true>(x * 20.0), erf_f32::<true>(x), gelu_tanh::<true>(x * 2.0))
                } else {
                    (exp_f32::<false>(x * 20.0), erf_f32::<false>(x), gelu_tanh::<false>(x * 2.0))
                };
                let ex = ((x * 20.0) as f64).exp();
                max_exp = max_exp.max(((e as f64) - ex).abs() / ex);
                if x.abs() < 3.0 {
                    max_erf = max_erf.max((r as f64 - erf_ref(x as f64)).abs());
                }
                let z = (x * 2.0) as f64;
                let gr = 0.5
                    * z
                    * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (z + 0.044715 * z * z * z)).tanh());
                max_gelu = max_gelu.max((g as f64 - gr).abs() / gr.abs().max(1.0));
            }
        }
        assert!(max_exp < 5e-7, "exp rel err {max_exp}");
        assert!(max_erf < 5e-7, "erf abs err {max_erf}");
        assert!(max_gelu < 5e-7, "gelu err {max_gelu}");
        assert_eq!(erf_f32::<false>(10.0), 1.0);
        assert!(gelu_tanh::<false>(-50.0).abs() < 1e-30);
        assert_eq!(gelu_tanh::<false>(50.0), 50.0);
    }

    #[test]
    fn gelu_derivatives_match_finite_differences() {
        let tanh_ref = |z: f64| {
            0.5 * z * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (z + 0.044715 * z * z * z)).tanh())
        };
        let erf_ref = |z: f64| z * 0.5 * (1.0 + erf_series(z / std::f64::consts::SQRT_2));
        type Kernel = fn(f32) -> (f32, f32);
        let kernels: [(Kernel, &dyn Fn(f64) -> f64); 2] =
            [(gelu_tanh_and_grad::<false>, &tanh_ref), (gelu_erf_and_grad::<false>, &erf_ref)];
        for i in -600..=600 {
            let x = i as f32 / 100.0;
            let (xd, h) = (x as f64, 1e-3);
            for (f, r) in kernels {
                let (v, d) = f(x);
                let want_d = (r(xd + h) - r(xd - h)) / (2.0 * h);
                assert!((v as f64 - r(xd)).abs() < 1e-5 * r(xd).abs().max(1.0), "value at {x}");
                // Central differences are exact to O(h² |gelu'''|), about 1e-6 here.
                assert!((d as f64 - want_d).abs() < 1e-5, "derivative at {x}: {d} vs {want_d}");
            }
        }
    }
}
