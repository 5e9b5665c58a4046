//! Int8 hidden layers for the lean batch-1 path ([`crate::nn::Precision::Int8`]).
//!
//! At batch 1 a 512x4 policy is bound by how fast its weights stream from cache, not by
//! arithmetic (measured with `macflow bench inference`: f16 weights, half the bytes of f32,
//! were twice as fast). Int8 halves the bytes again, and AVX-512 VNNI's `vpdpbusd`
//! multiplies 64 byte pairs into 16 i32 sums per instruction.
//!
//! * **Weights**: symmetric, one scale per output column, `w ≈ s_c · q` with `q` in
//!   [-127, 127] and `s_c = max_r |w_rc| / 127`.
//! * **Activations**: the layer input `x` (a LayerNorm output) is quantized per call to
//!   16 bits, asymmetric over its own range, `x ≈ lo + h · u` with `u` in [0, 65535],
//!   split into a high and a low byte, `u = 256 u_hi + u_lo`, because `vpdpbusd` takes
//!   unsigned bytes on one side. Each weight register feeds two `vpdpbusd`s: arithmetic is
//!   not the bound, and with 8-bit activations their rounding (1/255 of the range) was the
//!   larger of the two errors; with 16 bits the weights' rounding is all that is left
//!   (`infer::tests::int8_hidden_layers_stay_close_to_f32` bounds the sum).
//! * So `Σ_r x_r w_rc ≈ s_c · (h · (256 Σ_r u_hi,r q_rc + Σ_r u_lo,r q_rc) + lo · Σ_r q_rc)`;
//!   the column sums `Σ_r q_rc` are computed once. The integer dot products are exact, so
//!   the VNNI and the portable kernel give the same result bit for bit.
//!
//! Only hidden-to-hidden layers are quantized (see `quantizes`): the input layer sees raw
//! observations, whose features differ in scale by orders of magnitude (one range for all
//! of them would erase the small ones), and the output layer produces the action. Together
//! they hold about 2% of a 512x4 policy's weights.
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64 as x86;

/// Outputs per pass over the input: 8 AVX-512 registers of 16 i32 accumulators.
const BLOCK: usize = 128;
/// Inputs per `vpdpbusd` lane.
const QUAD: usize = 4;

/// Whether layer `index` of `layers` is held in int8.
pub(crate) fn quantizes(index: usize, layers: usize) -> bool {
    index > 0 && index + 1 < layers
}

/// Whether this CPU has the VNNI kernel's instructions.
pub(crate) fn vnni_detected() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// One quantized `[input, output]` kernel, packed for the matrix-vector product: per block
/// of [`BLOCK`] outputs, per group of four inputs, the four weights of each output next to
/// each other (what one `vpdpbusd` lane reads). Outputs are padded to a multiple of 16 and
/// inputs to a multiple of 4, with zero weights.
#[derive(Clone, Debug)]
pub(crate) struct Int8Layer {
    input: usize,
    output: usize,
    padded_output: usize,
    packed: Vec<i8>,
    scale: Vec<f32>,
    column_sum: Vec<i32>,
    /// The quantized input's high and low bytes, four per group: scratch for each call.
    input_quads: [Vec<u32>; 2],
    /// Integer sums of one call against the high and the low bytes: scratch.
    sums: [Vec<i32>; 2],
}

impl Int8Layer {
    /// Quantizes a row-major `[input, output]` kernel.
    pub(crate) fn quantize(weight: &[f32], input: usize, output: usize) -> Self {
        assert_eq!(weight.len(), input * output);
        let padded_output = output.div_ceil(16) * 16;
        let quads = input.div_ceil(QUAD);
        let scale: Vec<f32> = (0..output)
            .map(|c| {
                let max = (0..input).fold(0.0f32, |m, r| m.max(weight[r * output + c].abs()));
                if max > 0.0 { max / 127.0 } else { 1.0 }
            })
            .collect();
        let q = |r: usize, c: usize| -> i8 {
            if r < input && c < output {
                (weight[r * output + c] / scale[c]).round().clamp(-127.0, 127.0) as i8
            } else {
                0
            }
        };
        let mut packed = Vec::with_capacity(quads * QUAD * padded_output);
        for start in (0..padded_output).step_by(BLOCK) {
            let width = BLOCK.min(padded_output - start);
            for g in 0..quads {
                for c in start..start + width {
                    packed.extend((0..QUAD).map(|e| q(g * QUAD + e, c)));
                }
            }
        }
        let column_sum = (0..output).map(|c| (0..input).map(|r| q(r, c) as i32).sum()).collect();
        Self {
            input,
            output,
            padded_output,
            packed,
            scale,
            column_sum,
            input_quads: [vec![0; quads], vec![0; quads]],
            sums: [vec![0; padded_output], vec![0; padded_output]],
        }
    }

    /// `y = x W + bias` on the quantized kernel; `vnni` picks the AVX-512 VNNI kernel
    /// (only if [`vnni_detected`]), else portable code with the same result.
    pub(crate) fn matvec(&mut self, vnni: bool, x: &[f32], bias: &[f32], y: &mut [f32]) {
        assert_eq!(x.len(), self.input, "Int8Layer input length");
        assert_eq!(y.len(), self.output, "Int8Layer output length");
        let (lo, hi) = x.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
        // A constant input is `lo` exactly: every `u` is 0 and only the column sums count.
        let step = if hi > lo { (hi - lo) / 65535.0 } else { 1.0 };
        let inv = 1.0 / step;
        let [high, low] = &mut self.input_quads;
        for (g, (h, l)) in high.iter_mut().zip(low.iter_mut()).enumerate() {
            (*h, *l) = (0..QUAD).fold((0u32, 0u32), |(h, l), e| {
                let u =
                    x.get(g * QUAD + e).map_or(0, |&v| ((v - lo) * inv).round().clamp(0.0, 65535.0) as u32);
                (h | (u >> 8) << (8 * e), l | (u & 0xff) << (8 * e))
            });
        }
        match vnni {
            // SAFETY: the caller checked `vnni_detected` before asking for this kernel.
            #[cfg(target_arch = "x86_64")]
            true => unsafe { self.sums_vnni() },
            _ => self.sums_portable(),
        }
        let [high, low] = &self.sums;
        for c in 0..self.output {
            let sum = 256.0 * high[c] as f32 + low[c] as f32;
            let dot = step * sum + lo * self.column_sum[c] as f32;
            y[c] = bias[c] + self.scale[c] * dot;
        }
    }

    fn sums_portable(&mut self) {
        for (sums, quads) in self.sums.iter_mut().zip(&self.input_quads) {
            let mut at = 0;
            for start in (0..self.padded_output).step_by(BLOCK) {
                let width = BLOCK.min(self.padded_output - start);
                let sums = &mut sums[start..start + width];
                sums.fill(0);
                for &quad in quads {
                    let u = quad.to_le_bytes();
                    for (s, w) in sums.iter_mut().zip(self.packed[at..at + width * QUAD].chunks_exact(QUAD)) {
                        *s += (0..QUAD).map(|e| u[e] as i32 * w[e] as i32).sum::<i32>();
                    }
                    at += width * QUAD;
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    fn sums_vnni(&mut self) {
        let mut at = 0;
        for start in (0..self.padded_output).step_by(BLOCK) {
            let vectors = BLOCK.min(self.padded_output - start) / 16;
            let mut high = [x86::_mm512_setzero_si512(); BLOCK / 16];
            let mut low = high;
            for (&h, &l) in self.input_quads[0].iter().zip(&self.input_quads[1]) {
                let (uh, ul) = (x86::_mm512_set1_epi32(h as i32), x86::_mm512_set1_epi32(l as i32));
                // SAFETY: this group's `vectors * 64` bytes start at `at`, inside `packed`
                // (its length is `quads * 4 * padded_output`, laid out as `quantize` says).
                unsafe {
                    let w = self.packed.as_ptr().add(at);
                    for v in 0..vectors {
                        let wv = x86::_mm512_loadu_si512(w.add(v * 64) as *const x86::__m512i);
                        high[v] = x86::_mm512_dpbusd_epi32(high[v], uh, wv);
                        low[v] = x86::_mm512_dpbusd_epi32(low[v], ul, wv);
                    }
                }
                at += vectors * 64;
            }
            for (sums, acc) in self.sums.iter_mut().zip([high, low]) {
                for (v, a) in acc.iter().enumerate().take(vectors) {
                    // SAFETY: `start + 16 (v + 1) <= padded_output = sums.len()`.
                    unsafe {
                        x86::_mm512_storeu_si512(
                            sums.as_mut_ptr().add(start + v * 16) as *mut x86::__m512i,
                            *a,
                        )
                    };
                }
            }
        }
    }

    /// Bytes of weights this layer reads per call.
    #[cfg(test)]
    fn weight_bytes(&self) -> usize {
        self.packed.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn exact(x: &[f32], w: &[f32], bias: &[f32]) -> Vec<f32> {
        let n = bias.len();
        (0..n).map(|c| bias[c] + x.iter().enumerate().map(|(r, v)| v * w[r * n + c]).sum::<f32>()).collect()
    }

    #[test]
    fn hand_computed_two_by_two() {
        // W = [[1, -2], [0.5, 4]]: column scales 1/127 and 4/127, q = [[127, -64], [64, 127]]
        // (-2 / (4/127) = -63.5 rounds away from zero to -64).
        let w = [1.0, -2.0, 0.5, 4.0];
        let mut layer = Int8Layer::quantize(&w, 2, 2);
        assert_eq!(layer.column_sum, vec![127 + 64, -64 + 127]);
        // x = [0, 1]: lo 0, step 1/255, u = [0, 255]; y_c = s_c * (255/255) * q_1c = w_1c.
        let mut y = [0.0; 2];
        layer.matvec(false, &[0.0, 1.0], &[0.25, 0.0], &mut y);
        assert!((y[0] - (0.25 + 64.0 / 127.0)).abs() < 1e-6, "{y:?}");
        assert!((y[1] - 4.0).abs() < 1e-6, "{y:?}");
        // A constant input goes through the column sums alone.
        layer.matvec(false, &[2.0, 2.0], &[0.0, 0.0], &mut y);
        assert!((y[0] - 2.0 * 191.0 / 127.0).abs() < 1e-5, "{y:?}");
        assert!((y[1] - 2.0 * 63.0 * 4.0 / 127.0).abs() < 1e-5, "{y:?}");
    }

    #[test]
    fn vnni_and_portable_agree_and_stay_close_to_f32() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // 300 outputs: two full blocks and a partial one; 13 inputs: a ragged last group.
        for (input, output) in [(512, 512), (13, 300), (4, 16)] {
            let w: Vec<f32> = (0..input * output).map(|_| rng.random_range(-0.1..0.1)).collect();
            let bias: Vec<f32> = (0..output).map(|_| rng.random_range(-0.2..0.2)).collect();
            let x: Vec<f32> = (0..input).map(|_| rng.random_range(-2.0..2.0)).collect();
            let mut layer = Int8Layer::quantize(&w, input, output);
            assert_eq!(layer.weight_bytes(), input.div_ceil(4) * 4 * output.div_ceil(16) * 16);
            let mut portable = vec![0.0; output];
            layer.matvec(false, &x, &bias, &mut portable);
            if vnni_detected() {
                let mut vnni = vec![0.0; output];
                layer.matvec(true, &x, &bias, &mut vnni);
                assert_eq!(vnni, portable, "{input}x{output}");
            }
            let want = exact(&x, &w, &bias);
            let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let err = portable.iter().zip(&want).fold(0.0f32, |m, (g, e)| m.max((g - e).abs()));
            // Per product the two roundings are ~0.4% of its size; over `input` terms of
            // random sign they add up like a random walk.
            assert!(err > 0.0 && err <= 2e-2 * scale, "{input}x{output}: error {err} (scale {scale})");
        }
    }
}
