//! The product on AVX-512 BF16 (`VDPBF16PS`: AMD Zen 4 and later, Intel Cooper Lake and
//! Sapphire Rapids). One instruction multiplies 16 pairs of bf16 and adds each pair's sum
//! into one of 16 f32 lanes: twice the multiply-adds of an f32 FMA of the same width, where
//! AMX's tiles do about ten times. It reads the operands the tile kernel reads: a pair of
//! A's row (two neighbouring K) is broadcast to every lane and multiplied with one row of
//! B's pairs (16 columns), so the packers serve both engines.
use super::{BLOCK, PackedA, PackedB};
use std::arch::x86_64::*;

/// Rows of C per register block. With two 16-column vectors per row that is 16
/// accumulators, two B loads and one broadcast per pair of K: 19 of the 32 registers.
const MR: usize = 8;

/// 32 bf16 (16 pairs) as the instruction's operand type.
#[inline(always)]
fn bf16x32(v: __m512i) -> __m512bh {
    // SAFETY: both are 64 bytes of plain data; every bit pattern is a valid bf16 vector.
    unsafe { std::mem::transmute::<__m512i, __m512bh>(v) }
}

/// Whether the CPU has AVX-512F and AVX512-BF16.
pub fn detected() -> bool {
    is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16")
}

/// The product over the 32-row blocks `row_blocks` of C, written to `c` (those blocks'
/// rows, `b.np` f32 each), as [`super::amx::kernel`].
///
/// # Safety
/// The CPU must have AVX-512F and AVX512-BF16 ([`detected`]); `c` must be valid for writes
/// of `row_blocks.len() × 32 × b.np` f32; `a` and `b` must be as their packers made them.
#[target_feature(enable = "avx512f,avx512bf16")]
pub unsafe fn kernel(a: &PackedA, b: &PackedB, row_blocks: std::ops::Range<usize>, c: *mut f32) {
    let (pairs, np) = (a.kp / 2, b.np);
    assert!(row_blocks.end * BLOCK * a.stride <= a.data.len() && pairs * b.stride <= b.data.len());
    let (ap, bp) = (a.data.as_ptr(), b.data.as_ptr());
    for (i, mb) in row_blocks.map(|blk| blk * BLOCK).enumerate() {
        for nb in (0..np).step_by(BLOCK) {
            for r0 in (0..BLOCK).step_by(MR) {
                let mut acc = [[_mm512_setzero_ps(); 2]; MR];
                for p in 0..pairs {
                    // SAFETY: row p of B holds `b.stride >= np` pairs and nb + 32 <= np; rows
                    // mb + r0 + r < 32 × row_blocks.end of A hold `a.stride >= kp` bf16 and
                    // 2p + 2 <= kp (bounds asserted above). A pair of bf16 is read as one
                    // unaligned u32, the layout VDPBF16PS takes.
                    unsafe {
                        let row = bp.add(p * b.stride + nb);
                        let b0 = bf16x32(_mm512_loadu_si512(row as *const __m512i));
                        let b1 = bf16x32(_mm512_loadu_si512(row.add(16) as *const __m512i));
                        for (r, acc) in acc.iter_mut().enumerate() {
                            let pair =
                                (ap.add((mb + r0 + r) * a.stride + 2 * p) as *const u32).read_unaligned();
                            let av = bf16x32(_mm512_set1_epi32(pair as i32));
                            acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                            acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
                        }
                    }
                }
                for (r, acc) in acc.iter().enumerate() {
                    // SAFETY: row i·32 + r0 + r of C's blocks holds np f32 and nb + 32 <= np
                    // (the caller's contract).
                    unsafe {
                        let out = c.add((i * BLOCK + r0 + r) * np + nb);
                        _mm512_storeu_ps(out, acc[0]);
                        _mm512_storeu_ps(out.add(16), acc[1]);
                    }
                }
            }
        }
    }
}

/// GFLOP/s of `VDPBF16PS` alone on this core (twelve independent accumulators, operands in
/// registers), the ceiling the kernel can approach. None without AVX512-BF16.
pub fn peak_gflops(iters: usize) -> Option<f64> {
    if !detected() {
        return None;
    }
    #[target_feature(enable = "avx512f,avx512bf16")]
    fn run(iters: usize) -> f32 {
        let mut acc = [_mm512_setzero_ps(); 12];
        // Pairs of bf16 1.0 and about 1e-3.
        let (x, y) = (bf16x32(_mm512_set1_epi32(0x3f80_3f80)), bf16x32(_mm512_set1_epi32(0x3a83_3a83)));
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm512_dpbf16_ps(*a, x, y);
            }
        }
        acc.iter().map(|a| _mm512_reduce_add_ps(*a)).sum()
    }
    let t = std::time::Instant::now();
    // SAFETY: AVX-512F and AVX512-BF16 were detected at run time.
    let sink = unsafe { run(iters) };
    let s = t.elapsed().as_secs_f64();
    std::hint::black_box(sink);
    // Each instruction: 16 lanes × 2 products × (multiply + add).
    Some(iters as f64 * 12.0 * 16.0 * 2.0 * 2.0 / s / 1e9)
}
