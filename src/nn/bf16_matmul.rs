//! Matrix products with bf16 inputs (rounded to nearest even), f32 accumulation and f32
//! output, on the CPU's bf16 engine: AMX tiles ([`amx`]) or AVX-512 BF16 ([`avx512`]).
//!
//! Why: a MAC-Flow or MATD3 update is mostly matrix products. On AVX-512 f32 FMAs one
//! core peaks near 110-190 GFLOP/s; `TDPBF16PS` on four accumulator tiles reaches about ten
//! times that, and `VDPBF16PS` twice (`macflow bench matmul` measures them on the machine
//! at hand). Only the products' inputs are rounded; master weights, gradients, optimizer
//! state and activations stay f32 (see [`crate::nn::bf16_dense`], which runs the Dense
//! layers on these kernels).
//!
//! Layout. A product `C[M×N] = A[M×K] · B[K×N]` is computed on packed operands, the same
//! for both engines:
//! * [`PackedA`]: A as bf16, row-major, zero-padded to multiples of 32 rows and 32 columns
//!   (a tile row is 32 bf16 = 64 bytes), rows [`PackedA::stride`] apart;
//! * [`PackedB`]: B in the pair-interleaved ("VNNI") layout both instructions want: row `r`
//!   holds the pairs `(B[2r][n], B[2r+1][n])` for every column `n`, zero-padded to 32
//!   columns, rows [`PackedB::stride`] pairs apart.
//!
//! Both packers read a row-major f32 source either as it is or transposed, which covers
//! the three products of a Dense layer: forward `X·W`, and backward `dY·Wᵀ` and `Xᵀ·dY`.
//!
//! [`matmul_emulated`] computes the same product in plain f32 from the same rounded
//! inputs and in the same summation order over K pairs, so each engine is checked against
//! it where the CPU has it, and the rounding and packing on every machine.
use std::sync::OnceLock;

#[cfg(target_arch = "x86_64")]
pub mod amx;
#[cfg(target_arch = "x86_64")]
pub mod avx512;

/// Rows and columns of the tile grid: operands are padded to multiples of this.
pub const BLOCK: usize = 32;

fn round_up(x: usize, to: usize) -> usize {
    x.div_ceil(to) * to
}

/// `x` as bf16 bits, rounded to nearest even (NaN stays a quiet NaN).
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    (bits.wrapping_add(round) >> 16) as u16
}

/// The f32 a bf16 stands for (exact).
#[inline(always)]
pub fn from_bf16(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// The hardware that runs the bf16 products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Engine {
    /// AMX tiles (`TDPBF16PS`).
    Amx,
    /// AVX-512 BF16 (`VDPBF16PS`).
    Avx512Bf16,
}

impl Engine {
    /// The name reports, the CLI and `MACFLOW_BF16_ENGINE` use.
    pub fn name(self) -> &'static str {
        match self {
            Engine::Amx => "amx",
            Engine::Avx512Bf16 => "avx512-bf16",
        }
    }
}

/// The engine this process runs bf16 products on: AMX where the CPU has it and Linux grants
/// the tile state (asked once per process, on the first call), else AVX-512 BF16 where the
/// CPU has it, else none (the Dense layers then keep the f32 path). `MACFLOW_BF16_ENGINE`
/// in the environment chooses instead: `none` (the f32 path on any CPU), `amx` or
/// `avx512-bf16` (each none where the CPU lacks it).
///
/// # Panics
/// On another value of `MACFLOW_BF16_ENGINE`, naming it.
pub fn engine() -> Option<Engine> {
    static ENGINE: OnceLock<Option<Engine>> = OnceLock::new();
    *ENGINE.get_or_init(|| {
        let wanted = std::env::var("MACFLOW_BF16_ENGINE").ok();
        let (amx_ok, avx_ok) = match wanted.as_deref() {
            None | Some("") => (true, true),
            Some("none") => (false, false),
            Some("amx") => (true, false),
            Some("avx512-bf16") => (false, true),
            Some(other) => panic!("MACFLOW_BF16_ENGINE={other:?}: expected none, amx or avx512-bf16"),
        };
        #[cfg(target_arch = "x86_64")]
        {
            if amx_ok && amx::detect_and_request() {
                return Some(Engine::Amx);
            }
            if avx_ok && avx512::detected() {
                return Some(Engine::Avx512Bf16);
            }
        }
        let _ = (amx_ok, avx_ok);
        None
    })
}

/// Whether bf16 products run in hardware here ([`engine`] is some).
pub fn available() -> bool {
    engine().is_some()
}

/// [`engine`]'s name, `"none"` where there is none: what reports record.
pub fn engine_name() -> &'static str {
    engine().map_or("none", Engine::name)
}

/// The left operand, packed (see the module docs).
#[derive(Clone, Debug, Default)]
pub struct PackedA {
    pub rows: usize,
    pub k: usize,
    /// `[round_up(rows, 32) × stride]` bf16 bits.
    pub data: Vec<u16>,
    /// `k` rounded up to 32.
    pub kp: usize,
    /// Elements per row: `kp` plus one tile row, so that the 16 rows a tile load reads do
    /// not fall into the same few L1 sets when `kp` is a power of two.
    pub stride: usize,
}

/// The right operand, packed pair-interleaved (see the module docs).
#[derive(Clone, Debug, Default)]
pub struct PackedB {
    pub k: usize,
    pub cols: usize,
    /// `[kp / 2 × stride]` pairs of bf16 bits: the low half is the even row of B.
    pub data: Vec<u32>,
    pub kp: usize,
    /// `cols` rounded up to 32.
    pub np: usize,
    /// Pairs per row: `np` plus one tile row (as [`PackedA::stride`]).
    pub stride: usize,
}

/// Packs `A[rows × k]` from row-major `src`: `src` is `[rows × k]`, or `[k × rows]` read
/// transposed if `transposed`.
pub fn pack_a(src: &[f32], rows: usize, k: usize, transposed: bool) -> PackedA {
    let mut packed = PackedA::default();
    pack_a_into(&mut packed, src, rows, k, transposed);
    packed
}

/// [`pack_a`] into `dst`, reusing its memory (only the padding is zeroed, not the whole
/// buffer).
pub fn pack_a_into(dst: &mut PackedA, src: &[f32], rows: usize, k: usize, transposed: bool) {
    assert_eq!(src.len(), rows * k, "pack_a: {} values for a {rows}×{k} operand", src.len());
    let (mp, kp) = (round_up(rows, BLOCK), round_up(k, BLOCK));
    let stride = kp + BLOCK;
    let data = &mut dst.data;
    data.resize(mp * stride, 0);
    for row in data.chunks_exact_mut(stride).take(rows) {
        row[k..].fill(0);
    }
    data[rows * stride..].fill(0);
    if rows > 0 && k > 0 {
        if transposed {
            TMP16.with_borrow_mut(|rounded| {
                rounded.resize(src.len(), 0);
                round_into(src, rounded);
                // rounded[j * rows + i] = A[i][j].
                transpose_into(rounded, k, rows, data, stride);
            });
        } else {
            for (dst, src_row) in data.chunks_exact_mut(stride).zip(src.chunks_exact(k)) {
                round_into(src_row, &mut dst[..k]);
            }
        }
    }
    (dst.rows, dst.k, dst.kp, dst.stride) = (rows, k, kp, stride);
}

thread_local! {
    /// Staging for the transposing packers, kept per thread so that packing allocates
    /// nothing once a thread has seen its largest operand.
    static TMP16: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
    static TMP32: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Packs `B[k × cols]` from row-major `src`: `src` is `[k × cols]`, or `[cols × k]` read
/// transposed if `transposed`.
pub fn pack_b(src: &[f32], k: usize, cols: usize, transposed: bool) -> PackedB {
    let mut packed = PackedB::default();
    pack_b_into(&mut packed, src, k, cols, transposed);
    packed
}

/// [`pack_b`] into `dst`, reusing its memory (only the padding is zeroed).
pub fn pack_b_into(dst: &mut PackedB, src: &[f32], k: usize, cols: usize, transposed: bool) {
    assert_eq!(src.len(), k * cols, "pack_b: {} values for a {k}×{cols} operand", src.len());
    let (kp, np) = (round_up(k, BLOCK), round_up(cols, BLOCK));
    let half = k.div_ceil(2);
    let stride = np + BLOCK / 2;
    let data = &mut dst.data;
    data.resize(kp / 2 * stride, 0);
    for row in data.chunks_exact_mut(stride).take(half) {
        row[cols..].fill(0);
    }
    data[half * stride..].fill(0);
    if k > 0 && cols > 0 {
        if transposed {
            // src row n is column n of B; two neighbours in it are one pair. Round every
            // row into an even-length row of pairs, then transpose the pairs.
            TMP16.with_borrow_mut(|row| {
                TMP32.with_borrow_mut(|pairs| {
                    row.resize(2 * half, 0);
                    row[k..].fill(0);
                    pairs.resize(cols * half, 0);
                    for (dst, src_row) in pairs.chunks_exact_mut(half).zip(src.chunks_exact(k)) {
                        round_into(src_row, &mut row[..k]);
                        for (d, p) in dst.iter_mut().zip(row.chunks_exact(2)) {
                            *d = p[0] as u32 | (p[1] as u32) << 16;
                        }
                    }
                    transpose_u32_into(pairs, cols, half, data, stride);
                })
            });
        } else {
            let zeros = vec![0.0f32; if k % 2 == 1 { cols } else { 0 }];
            for (p, dst) in data.chunks_exact_mut(stride).enumerate().take(half) {
                let even = &src[2 * p * cols..(2 * p + 1) * cols];
                let odd = if 2 * p + 1 < k { &src[(2 * p + 1) * cols..(2 * p + 2) * cols] } else { &zeros };
                interleave_into(even, odd, &mut dst[..cols]);
            }
        }
    }
    (dst.k, dst.cols, dst.kp, dst.np, dst.stride) = (k, cols, kp, np, stride);
}

/// `dst[i] = to_bf16(src[i])`, sixteen at a time where the CPU has AVX-512.
fn round_into(src: &[f32], dst: &mut [u16]) {
    assert_eq!(src.len(), dst.len());
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") {
        // SAFETY: the features were detected at run time.
        return unsafe { simd::round_into(src, dst) };
    }
    for (d, &x) in dst.iter_mut().zip(src) {
        *d = to_bf16(x);
    }
}

/// `dst[n] = to_bf16(even[n]) | to_bf16(odd[n]) << 16`.
fn interleave_into(even: &[f32], odd: &[f32], dst: &mut [u32]) {
    assert!(even.len() == dst.len() && odd.len() == dst.len());
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") {
        // SAFETY: the features were detected at run time.
        return unsafe { simd::interleave_into(even, odd, dst) };
    }
    for ((d, &e), &o) in dst.iter_mut().zip(even).zip(odd) {
        *d = to_bf16(e) as u32 | (to_bf16(o) as u32) << 16;
    }
}

/// [`transpose_into`] for the pairs of the transposed right operand (`dY·Wᵀ`'s `Wᵀ`, a
/// Dense layer's largest repacking), whole 16×16 blocks in registers where the CPU has
/// AVX-512.
fn transpose_u32_into(src: &[u32], rows: usize, cols: usize, dst: &mut [u32], dst_stride: usize) {
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx512f") {
        assert!(src.len() >= rows * cols && (cols == 0 || dst.len() >= (cols - 1) * dst_stride + rows));
        let (full_r, full_c) = (rows / 16 * 16, cols / 16 * 16);
        for r0 in (0..full_r).step_by(16) {
            for c0 in (0..full_c).step_by(16) {
                // SAFETY: AVX-512F was detected; the block's rows r0..r0+16 of `src` hold
                // columns c0..c0+16 (r0 + 16 <= rows, c0 + 16 <= cols), and `dst` holds
                // rows c0..c0+16 up to column r0 + 16 <= rows (asserted above).
                unsafe {
                    simd::transpose16(
                        src.as_ptr().add(r0 * cols + c0),
                        cols,
                        dst.as_mut_ptr().add(c0 * dst_stride + r0),
                        dst_stride,
                    )
                };
            }
        }
        // The ragged right and bottom edges.
        for r in 0..rows {
            let from = if r < full_r { full_c } else { 0 };
            for c in from..cols {
                dst[c * dst_stride + r] = src[r * cols + c];
            }
        }
        return;
    }
    transpose_into(src, rows, cols, dst, dst_stride)
}

/// `dst[c * dst_stride + r] = src[r * cols + c]` for the `[rows × cols]` matrix `src`, in
/// 16×16 blocks so that both sides stay in cache.
fn transpose_into<T: Copy>(src: &[T], rows: usize, cols: usize, dst: &mut [T], dst_stride: usize) {
    const T_BLOCK: usize = 16;
    assert!(src.len() >= rows * cols && (cols == 0 || dst.len() >= (cols - 1) * dst_stride + rows));
    for r0 in (0..rows).step_by(T_BLOCK) {
        let r1 = (r0 + T_BLOCK).min(rows);
        for c0 in (0..cols).step_by(T_BLOCK) {
            for c in c0..(c0 + T_BLOCK).min(cols) {
                let out = &mut dst[c * dst_stride + r0..c * dst_stride + r1];
                for (o, r) in out.iter_mut().zip(r0..r1) {
                    *o = src[r * cols + c];
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::*;

    /// Sixteen f32 as bf16 bits in the low halves of 32-bit lanes, exactly as
    /// [`super::to_bf16`]: add `0x7fff` plus the lowest kept bit, keep the top half; NaNs
    /// keep their top half with the quiet bit set.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw")]
    fn round16(x: __m512) -> __m512i {
        let bits = _mm512_castps_si512(x);
        let top = _mm512_srli_epi32::<16>(bits);
        let lsb = _mm512_and_si512(top, _mm512_set1_epi32(1));
        let rounded =
            _mm512_srli_epi32::<16>(_mm512_add_epi32(bits, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff))));
        let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(x, x);
        _mm512_mask_or_epi32(rounded, nan, top, _mm512_set1_epi32(0x40))
    }

    /// The 16×16 block of u32 at `src` (rows `src_stride` apart) transposed into `dst`
    /// (rows `dst_stride` apart): interleave 32-bit then 64-bit neighbours within each
    /// 128-bit lane, which leaves 4×4 sub-blocks, then transpose those across lanes.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `src` must be valid for reads of 16 rows of 16 u32 and
    /// `dst` for writes of 16 rows of 16 u32, at their strides.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transpose16(src: *const u32, src_stride: usize, dst: *mut u32, dst_stride: usize) {
        // SAFETY: the reads and writes stay in the 16 rows of 16 the caller promises.
        unsafe {
            let r: [__m512i; 16] =
                std::array::from_fn(|i| _mm512_loadu_si512(src.add(i * src_stride) as *const __m512i));
            // a[2k] lane L: (r[2k]₀, r[2k+1]₀, r[2k]₁, r[2k+1]₁) of columns 4L..; a[2k+1]: ₂, ₃.
            let a: [__m512i; 16] = std::array::from_fn(|i| {
                let (x, y) = (r[i & !1], r[i | 1]);
                if i % 2 == 0 { _mm512_unpacklo_epi32(x, y) } else { _mm512_unpackhi_epi32(x, y) }
            });
            // b[4k + c] lane L: rows 4k..4k+4 of column 4L + c.
            let b: [__m512i; 16] = std::array::from_fn(|i| {
                let (k, c) = (i / 4, i % 4);
                let (x, y) = (a[4 * k + c / 2], a[4 * k + 2 + c / 2]);
                if c % 2 == 0 { _mm512_unpacklo_epi64(x, y) } else { _mm512_unpackhi_epi64(x, y) }
            });
            // Column 4L + c is lane L of b[c], b[4 + c], b[8 + c], b[12 + c]: a 4×4
            // transpose of 128-bit lanes.
            for c in 0..4 {
                let (x0, x1, x2, x3) = (b[c], b[4 + c], b[8 + c], b[12 + c]);
                let s0 = _mm512_shuffle_i32x4::<0x44>(x0, x1);
                let s1 = _mm512_shuffle_i32x4::<0xee>(x0, x1);
                let s2 = _mm512_shuffle_i32x4::<0x44>(x2, x3);
                let s3 = _mm512_shuffle_i32x4::<0xee>(x2, x3);
                let out = [
                    _mm512_shuffle_i32x4::<0x88>(s0, s2),
                    _mm512_shuffle_i32x4::<0xdd>(s0, s2),
                    _mm512_shuffle_i32x4::<0x88>(s1, s3),
                    _mm512_shuffle_i32x4::<0xdd>(s1, s3),
                ];
                for (l, o) in out.into_iter().enumerate() {
                    _mm512_storeu_si512(dst.add((4 * l + c) * dst_stride) as *mut __m512i, o);
                }
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) fn round_into(src: &[f32], dst: &mut [u16]) {
        let n = src.len();
        let mut i = 0;
        while i + 16 <= n {
            // SAFETY: i + 16 <= n for both slices (equal lengths, checked by the caller).
            unsafe {
                let r = round16(_mm512_loadu_ps(src.as_ptr().add(i)));
                _mm256_storeu_si256(dst.as_mut_ptr().add(i) as *mut __m256i, _mm512_cvtepi32_epi16(r));
            }
            i += 16;
        }
        for j in i..n {
            dst[j] = super::to_bf16(src[j]);
        }
    }

    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) fn interleave_into(even: &[f32], odd: &[f32], dst: &mut [u32]) {
        let n = dst.len();
        let mut i = 0;
        while i + 16 <= n {
            // SAFETY: i + 16 <= n for all three slices (equal lengths, checked by the caller).
            unsafe {
                let e = round16(_mm512_loadu_ps(even.as_ptr().add(i)));
                let o = round16(_mm512_loadu_ps(odd.as_ptr().add(i)));
                let pair = _mm512_or_si512(e, _mm512_slli_epi32::<16>(o));
                _mm512_storeu_si512(dst.as_mut_ptr().add(i) as *mut __m512i, pair);
            }
            i += 16;
        }
        for j in i..n {
            dst[j] = super::to_bf16(even[j]) as u32 | (super::to_bf16(odd[j]) as u32) << 16;
        }
    }
}

/// `out[rows × cols] = A · B` (overwritten), on the [`engine`]. Large products are split by rows
/// over the calling rayon pool's threads (two at most: the kernel is near its peak on one
/// core, and the callers already run independent networks on their own cores).
///
/// # Panics
/// If the operands do not fit each other or `out`, or if there is no [`engine`].
pub fn matmul(a: &PackedA, b: &PackedB, out: &mut [f32]) {
    check_shapes(a, b, out.len());
    // SAFETY: `out` holds rows × cols f32 (checked).
    unsafe { matmul_raw(a, b, out.as_mut_ptr()) }
}

/// `A · B` as a new `[rows × cols]` vector (written once, never zeroed first).
pub fn product_vec(a: &PackedA, b: &PackedB) -> Vec<f32> {
    let n = a.rows * b.cols;
    if !available() {
        let mut out = vec![0.0f32; n];
        matmul_emulated(a, b, &mut out);
        return out;
    }
    let mut out = Vec::with_capacity(n);
    // SAFETY: the capacity holds n f32; `matmul_raw` writes every one of them, after which
    // the length may cover them.
    unsafe {
        matmul_raw(a, b, out.as_mut_ptr());
        out.set_len(n);
    }
    out
}

/// # Safety
/// `out` must be valid for writes of `a.rows × b.cols` f32.
unsafe fn matmul_raw(a: &PackedA, b: &PackedB, out: *mut f32) {
    let engine = engine().expect("bf16 matmul called where the CPU has no bf16 engine");
    // SAFETY: the engine is this process's; `out` as the caller promised.
    unsafe { matmul_on(engine, a, b, out) }
}

/// # Safety
/// `engine` must be present in this process (AMX only as [`engine`]'s answer, since it
/// needs the tile state granted); `out` must be valid for writes of `a.rows × b.cols` f32.
unsafe fn matmul_on(engine: Engine, a: &PackedA, b: &PackedB, out: *mut f32) {
    check_shapes(a, b, a.rows * b.cols);
    let (mp, np) = (round_up(a.rows, BLOCK), b.np);
    if a.rows == 0 || b.cols == 0 {
        return;
    }
    if a.k == 0 {
        // SAFETY: `out` is valid for rows × cols writes (the caller's contract).
        unsafe { std::ptr::write_bytes(out, 0, a.rows * b.cols) };
        return;
    }
    // The kernel writes whole 32×32 blocks: straight into `out` when its shape is a whole
    // number of blocks, else into a per-thread padded buffer whose corner is then copied.
    let direct = mp == a.rows && np == b.cols;
    PADDED_C.with_borrow_mut(|padded| {
        let c = if direct {
            out
        } else {
            padded.resize(mp * np, 0.0);
            padded.as_mut_ptr()
        };
        let blocks = mp / BLOCK;
        let flops = 2 * mp * a.kp * np;
        if blocks >= 2 && flops >= PARALLEL_FLOPS && rayon::current_num_threads() > 1 {
            let half = blocks / 2;
            // Raw pointers are not Send; the two halves are disjoint rows of C.
            let (top, bottom) = (c as usize, c.wrapping_add(half * BLOCK * np) as usize);
            // SAFETY: the engine is present (the caller's contract); each half of C holds its row
            // blocks' 32 × np f32; the packed operands are padded by their packers.
            rayon::join(
                || unsafe { kernel(engine, a, b, 0..half, top as *mut f32) },
                || unsafe { kernel(engine, a, b, half..blocks, bottom as *mut f32) },
            );
        } else {
            // SAFETY: as above, with all of C.
            unsafe { kernel(engine, a, b, 0..blocks, c) };
        }
        if !direct {
            for (i, src) in padded.chunks_exact(np).take(a.rows).enumerate() {
                // SAFETY: row i of `out` has b.cols f32 (the caller's contract).
                unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), out.add(i * b.cols), b.cols) };
            }
        }
    });
}

thread_local! {
    /// The padded product of a shape that is not a whole number of blocks, per thread.
    static PADDED_C: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Products below this many flops stay on one thread (splitting costs more than it saves).
const PARALLEL_FLOPS: usize = 1 << 24;

/// [`matmul`] where there is an [`engine`], else [`matmul_emulated`]: the same numbers
/// (within the hardware's summation rounding) on every machine, fast only on ones with a
/// bf16 engine.
pub fn product(a: &PackedA, b: &PackedB, out: &mut [f32]) {
    if available() { matmul(a, b, out) } else { matmul_emulated(a, b, out) }
}

fn check_shapes(a: &PackedA, b: &PackedB, out_len: usize) {
    assert_eq!(a.k, b.k, "matmul: A has {} columns, B {} rows", a.k, b.k);
    assert_eq!(out_len, a.rows * b.cols, "matmul: output of {out_len} for {}×{}", a.rows, b.cols);
}

/// The engine's kernel over the 32-row blocks `row_blocks` of C, written to `c` (those
/// blocks' rows, `b.np` f32 each).
///
/// # Safety
/// `engine` must be present in this process (as for `matmul_on`); `c` must be valid for writes of
/// `row_blocks.len() × 32 × b.np` f32; `a` and `b` must be as their packers made them.
unsafe fn kernel(engine: Engine, a: &PackedA, b: &PackedB, row_blocks: std::ops::Range<usize>, c: *mut f32) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the engine was detected in this process (the caller's contract), the rest is
    // passed on as each kernel requires it.
    unsafe {
        match engine {
            Engine::Amx => amx::kernel(a, b, row_blocks, c),
            Engine::Avx512Bf16 => avx512::kernel(a, b, row_blocks, c),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("no bf16 engine off x86_64 ({engine:?}, {}, {}, {row_blocks:?}, {c:?})", a.rows, b.cols)
}

/// GFLOP/s of the [`engine`]'s instruction alone on this core (operands in registers), the
/// ceiling its kernel can approach. None where there is no engine.
pub fn peak_gflops(iters: usize) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    match engine()? {
        // SAFETY: `engine` answered Amx, so the tile state was granted.
        Engine::Amx => Some(unsafe { amx::peak_gflops(iters) }),
        Engine::Avx512Bf16 => avx512::peak_gflops(iters),
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = iters;
        None
    }
}

/// The engines' reference in plain f32: the same rounded inputs, summed over K in the
/// kernel's order (pairs of K in order, each pair `a₀b₀ + a₁b₁` added to the running f32
/// sum). Runs on every machine.
pub fn matmul_emulated(a: &PackedA, b: &PackedB, out: &mut [f32]) {
    check_shapes(a, b, out.len());
    for i in 0..a.rows {
        let arow = &a.data[i * a.stride..i * a.stride + a.kp];
        for n in 0..b.cols {
            let mut acc = 0.0f32;
            for p in 0..a.kp / 2 {
                let pair = b.data[p * b.stride + n];
                acc += from_bf16(arow[2 * p]) * from_bf16(pair as u16);
                acc += from_bf16(arow[2 * p + 1]) * from_bf16((pair >> 16) as u16);
            }
            out[i * b.cols + n] = acc;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-2.0f32..2.0)).collect()
    }

    #[test]
    fn bf16_rounds_to_nearest_even() {
        // 1 + 2^-8 lies halfway between bf16 neighbours 1 and 1 + 2^-7: ties go to even (1).
        assert_eq!(to_bf16(1.0 + 2f32.powi(-8)), 0x3f80);
        // 1 + 3·2^-8 is halfway between 1 + 2^-7 (odd) and 1 + 2^-6: goes up to even.
        assert_eq!(to_bf16(1.0 + 3.0 * 2f32.powi(-8)), 0x3f82);
        // Just above the halfway point rounds up.
        assert_eq!(to_bf16(1.0 + 2f32.powi(-8) + 2f32.powi(-20)), 0x3f81);
        assert_eq!(to_bf16(-2.5), 0xc020);
        assert_eq!(from_bf16(to_bf16(3.140625)), 3.140625);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
        // The largest finite f32 rounds to infinity, as round-to-nearest-even must.
        assert_eq!(from_bf16(to_bf16(f32::MAX)), f32::INFINITY);
    }

    #[test]
    fn the_vector_rounding_is_the_scalar_rounding() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut xs: Vec<f32> = (0..1000).map(|_| f32::from_bits(rng.random())).collect();
        xs.extend([0.0, -0.0, 1e-40, -1e-40, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, f32::MAX]);
        xs.extend((0..64).map(|i| 1.0 + (2 * i + 1) as f32 * 2f32.powi(-8)));
        let mut got = vec![0u16; xs.len()];
        round_into(&xs, &mut got);
        for (x, g) in xs.iter().zip(&got) {
            assert_eq!(*g, to_bf16(*x), "{x:e} ({:#x})", x.to_bits());
        }
        let (even, odd) = (&xs[..500], &xs[500..1000]);
        let mut pairs = vec![0u32; 500];
        interleave_into(even, odd, &mut pairs);
        for ((p, e), o) in pairs.iter().zip(even).zip(odd) {
            assert_eq!(*p, to_bf16(*e) as u32 | (to_bf16(*o) as u32) << 16);
        }
    }

    /// f64 product of the bf16-rounded operands.
    fn exact_product(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f64> {
        let r = |x: f32| from_bf16(to_bf16(x)) as f64;
        (0..m * n).map(|ij| (0..k).map(|p| r(a[ij / n * k + p]) * r(b[p * n + ij % n])).sum()).collect()
    }

    fn transpose(x: &[f32], rows: usize, cols: usize) -> Vec<f32> {
        (0..rows * cols).map(|ij| x[(ij % rows) * cols + ij / rows]).collect()
    }

    #[test]
    fn packing_and_emulation_match_the_rounded_product_on_ragged_shapes() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for &(m, k, n) in &[(1, 1, 1), (3, 5, 7), (33, 65, 31), (16, 32, 16), (40, 9, 70), (64, 100, 1)] {
            let (a, b) = (random(&mut rng, m * k), random(&mut rng, k * n));
            let want = exact_product(&a, &b, m, k, n);
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let pa = if ta { pack_a(&transpose(&a, m, k), m, k, true) } else { pack_a(&a, m, k, false) };
                let pb = if tb { pack_b(&transpose(&b, k, n), k, n, true) } else { pack_b(&b, k, n, false) };
                let mut got = vec![0.0f32; m * n];
                matmul_emulated(&pa, &pb, &mut got);
                for (g, w) in got.iter().zip(&want) {
                    assert!(
                        (*g as f64 - w).abs() <= 1e-5 * (k as f64).sqrt() * 4.0,
                        "{m}×{k}×{n}: {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_vector_transpose_is_the_scalar_transpose() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for &(rows, cols, stride) in
            &[(16usize, 16usize, 16usize), (48, 32, 56), (37, 70, 41), (5, 19, 8), (16, 3, 20), (0, 4, 1)]
        {
            let src: Vec<u32> = (0..rows * cols).map(|_| rng.random()).collect();
            let len = cols.saturating_sub(1) * stride + rows;
            let (mut want, mut got) = (vec![0u32; len], vec![0u32; len]);
            transpose_into(&src, rows, cols, &mut want, stride);
            transpose_u32_into(&src, rows, cols, &mut got, stride);
            assert_eq!(got, want, "{rows}×{cols}, stride {stride}");
        }
    }

    #[test]
    fn reused_buffers_pack_as_fresh_ones() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (mut pa, mut pb) = (PackedA::default(), PackedB::default());
        for &(m, k, n, t) in &[(70, 90, 50, false), (5, 7, 3, false), (70, 90, 50, true), (9, 33, 17, true)] {
            let (a, b) = (random(&mut rng, m * k), random(&mut rng, k * n));
            pack_a_into(&mut pa, &a, m, k, t);
            pack_b_into(&mut pb, &b, k, n, t);
            let (fa, fb) = (pack_a(&a, m, k, t), pack_b(&b, k, n, t));
            assert_eq!((pa.data.as_slice(), pa.kp), (fa.data.as_slice(), fa.kp), "A {m}×{k} {t}");
            assert_eq!((pb.data.as_slice(), pb.np), (fb.data.as_slice(), fb.np), "B {k}×{n} {t}");
        }
    }

    #[test]
    fn each_engine_the_cpu_has_matches_the_emulation() {
        let mut engines = Vec::new();
        if engine() == Some(Engine::Amx) {
            engines.push(Engine::Amx);
        }
        #[cfg(target_arch = "x86_64")]
        if avx512::detected() {
            engines.push(Engine::Avx512Bf16);
        }
        if engines.is_empty() {
            eprintln!(
                "no bf16 engine here: the kernels' comparison is skipped (the emulation is tested above)"
            );
        }
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for &(m, k, n) in &[
            (1, 1, 1),
            (32, 32, 32),
            (33, 65, 31),
            (256, 512, 512),
            (7, 300, 96),
            (64, 512, 1),
            (96, 64, 200),
        ] {
            let (a, b) = (random(&mut rng, m * k), random(&mut rng, k * n));
            let (pa, pb) = (pack_a(&a, m, k, false), pack_b(&b, k, n, false));
            let mut emu = vec![0.0f32; m * n];
            matmul_emulated(&pa, &pb, &mut emu);
            for &e in &engines {
                let mut got = vec![f32::NAN; m * n];
                // SAFETY: `e` is present here (AMX only as `engine`'s answer); `got` holds m × n.
                unsafe { matmul_on(e, &pa, &pb, got.as_mut_ptr()) };
                if Some(e) == engine() {
                    assert_eq!(product_vec(&pa, &pb), got, "{e:?} {m}×{k}×{n}: product_vec");
                }
                let scale: f32 = (k as f32) * 4.0;
                for (x, y) in got.iter().zip(&emu) {
                    // Same inputs; the hardware may add a pair's two products in the other
                    // order, or round their sum once, so allow a few f32 ulps of the sum's
                    // scale.
                    assert!((x - y).abs() <= scale * 4.0 * f32::EPSILON, "{e:?} {m}×{k}×{n}: {x} vs {y}");
                }
            }
        }
    }
}
