//! The product on AMX tiles (`TDPBF16PS`: Intel Sapphire Rapids and later). The kernel
//! keeps a 32×32 block of C in four accumulator tiles (tmm0-3) and streams two A tiles
//! (tmm4-5) and two B tiles (tmm6-7) over K, so each loaded tile serves two products.
use super::{BLOCK, PackedA, PackedB};

/// Whether the CPU has AMX-TILE and AMX-BF16 and Linux granted this process the tile state
/// (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`; asked here, so call it once).
#[cfg(target_os = "linux")]
pub fn detect_and_request() -> bool {
    use std::arch::x86_64::__cpuid_count;
    // SAFETY: `cpuid` exists on every x86_64 CPU; leaf 7 is read only if the CPU has it.
    let (max_leaf, leaf7_edx) = (__cpuid_count(0, 0).eax, __cpuid_count(7, 0).edx);
    if max_leaf < 7 {
        return false;
    }
    let amx_bf16 = leaf7_edx & (1 << 22) != 0;
    let amx_tile = leaf7_edx & (1 << 24) != 0;
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: arch_prctl with these arguments only changes which XSAVE features this
    // process may use; it fails cleanly (returns -1) where the kernel does not allow it.
    let rc = unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) };
    rc == 0
}

#[cfg(not(target_os = "linux"))]
pub fn detect_and_request() -> bool {
    false
}

/// The tile configuration `ldtilecfg` loads (palette 1): eight 16-row tiles of 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

const TILE_CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

/// The tile loop over the 32-row blocks `row_blocks` of C, written to `c` (those blocks'
/// rows, `b.np` f32 each).
///
/// # Safety
/// [`detect_and_request`] must have answered true in this process; `c` must be valid for
/// writes of `row_blocks.len() × 32 × b.np` f32; `a` and `b` must be as their packers made them.
pub unsafe fn kernel(a: &PackedA, b: &PackedB, row_blocks: std::ops::Range<usize>, c: *mut f32) {
    use std::arch::asm;
    let (kp, np) = (a.kp, b.np);
    assert!(row_blocks.end * BLOCK * a.stride <= a.data.len() && kp / 2 * b.stride <= b.data.len());
    let a_stride = a.stride * 2; // bytes per row of A
    let b_stride = b.stride * 4; // bytes per row of B (pairs of bf16)
    let c_stride = np * 4; // bytes per row of C
    let (ap, bp, cp) = (a.data.as_ptr(), b.data.as_ptr(), c);
    // SAFETY (every block below): the tiles are configured by `ldtilecfg` first and
    // released at the end; each `tileloadd` reads 16 rows of 64 bytes at the given stride,
    // inside the padded operands (the offsets stay under their lengths, asserted); each
    // `tilestored` writes 16 rows of 16 f32 inside `c` (the caller's contract). The compiler never
    // uses the tile registers itself, so naming them in the templates clobbers nothing it
    // relies on.
    unsafe {
        asm!("ldtilecfg [{}]", in(reg) &TILE_CONFIG as *const TileConfig, options(nostack, readonly));
        for (i, mb) in row_blocks.map(|blk| blk * BLOCK).enumerate() {
            for nb in (0..np).step_by(BLOCK) {
                asm!(
                    "tilezero tmm0",
                    "tilezero tmm1",
                    "tilezero tmm2",
                    "tilezero tmm3",
                    options(nostack, nomem)
                );
                for kb in (0..kp).step_by(BLOCK) {
                    let a0 = ap.add(mb * a.stride + kb);
                    let a1 = a0.add(16 * a.stride);
                    let b0 = bp.add((kb / 2) * b.stride + nb);
                    let b1 = b0.add(16);
                    asm!(
                        "tileloadd tmm4, [{a0} + {sa}*1]",
                        "tileloadd tmm5, [{a1} + {sa}*1]",
                        "tileloadd tmm6, [{b0} + {sb}*1]",
                        "tileloadd tmm7, [{b1} + {sb}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        a0 = in(reg) a0, a1 = in(reg) a1, b0 = in(reg) b0, b1 = in(reg) b1,
                        sa = in(reg) a_stride, sb = in(reg) b_stride,
                        options(nostack, readonly),
                    );
                }
                let c0 = cp.add(i * BLOCK * np + nb);
                let c2 = c0.add(16 * np);
                asm!(
                    "tilestored [{c0} + {sc}*1], tmm0",
                    "tilestored [{c1} + {sc}*1], tmm1",
                    "tilestored [{c2} + {sc}*1], tmm2",
                    "tilestored [{c3} + {sc}*1], tmm3",
                    c0 = in(reg) c0, c1 = in(reg) c0.add(16), c2 = in(reg) c2, c3 = in(reg) c2.add(16),
                    sc = in(reg) c_stride,
                    options(nostack),
                );
            }
        }
        asm!("tilerelease", options(nostack, nomem));
    }
}

/// GFLOP/s of `TDPBF16PS` alone on this core: `iters` rounds of four products on tiles
/// already in registers (no loads), the ceiling the kernel can approach.
///
/// # Safety
/// [`detect_and_request`] must have answered true in this process.
pub unsafe fn peak_gflops(iters: usize) -> f64 {
    let t = std::time::Instant::now();
    // SAFETY: the tile state is granted (the caller's contract); the tiles are configured
    // before use and released after; nothing is read or written in memory except the tile
    // configuration.
    unsafe {
        use std::arch::asm;
        asm!("ldtilecfg [{}]", in(reg) &TILE_CONFIG as *const TileConfig, options(nostack, readonly));
        asm!("tilezero tmm4", "tilezero tmm5", "tilezero tmm6", "tilezero tmm7", options(nostack, nomem));
        for _ in 0..iters {
            asm!(
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                options(nostack, nomem),
            );
        }
        asm!("tilerelease", options(nostack, nomem));
    }
    let flops = iters as f64 * 4.0 * (16 * 16 * 32 * 2) as f64;
    flops / t.elapsed().as_secs_f64() / 1e9
}
