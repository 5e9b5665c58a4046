//! Which burn CPU backend runs the networks.
use burn::tensor::Device;
use std::fmt;
use std::str::FromStr;

/// The burn backend a network runs on.
///
/// [`DeviceKind::Flex`] is the default: burn 0.22 deprecates burn-ndarray in favour of
/// burn-flex, and on this project's reference CPU (2 Xeon cores with AVX-512) burn-flex is
/// the faster of the two for our 512x4 MLPs: a batch-1 forward takes 124 µs on flex against
/// 919 µs on ndarray, and an Adam step at batch 64 13.0 ms against 17.9 ms
/// (`/work/shared/REFERENCE.md`). ndarray stays selectable for comparison. Everything in
/// [`crate::nn`] takes a [`Device`], so a GPU device can be added here behind a cargo feature
/// without touching the model code.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceKind {
    /// burn-flex, the pure-Rust CPU backend (gemm-based matmul).
    #[default]
    Flex,
    /// burn-ndarray (deprecated in burn 0.22).
    Ndarray,
}

impl DeviceKind {
    /// Every kind, in the order `FromStr` documents them.
    pub const ALL: [DeviceKind; 2] = [DeviceKind::Flex, DeviceKind::Ndarray];

    /// The name `FromStr` accepts.
    pub fn name(self) -> &'static str {
        match self {
            DeviceKind::Flex => "flex",
            DeviceKind::Ndarray => "ndarray",
        }
    }

    /// The plain (inference) device: tensors made on it record no autodiff graph.
    ///
    /// burn-flex splits its large matrix products (and some element-wise operations)
    /// over the rayon pool it is called from; run training steps through
    /// [`on_compute_pool`].
    pub fn device(self) -> Device {
        match self {
            DeviceKind::Flex => Device::flex(),
            // burn 0.22 marks `Device::ndarray` deprecated (burn-ndarray is being retired in
            // favour of burn-flex); we keep it selectable on purpose, for comparisons.
            #[allow(deprecated)]
            DeviceKind::Ndarray => Device::ndarray(),
        }
    }

    /// The same backend with autodiff enabled, for training.
    pub fn autodiff_device(self) -> Device {
        self.device().autodiff()
    }
}

impl fmt::Display for DeviceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Error for a device name that is not one of [`DeviceKind::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown device {0:?}: expected \"flex\" or \"ndarray\"")]
pub struct UnknownDevice(pub String);

impl FromStr for DeviceKind {
    type Err = UnknownDevice;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "flex" => Ok(DeviceKind::Flex),
            "ndarray" => Ok(DeviceKind::Ndarray),
            _ => Err(UnknownDevice(s.to_string())),
        }
    }
}

/// Makes this thread treat subnormal floats as zero, in inputs (DAZ) and results (FTZ),
/// as XLA does on CPU. On this project's Xeons a matrix product whose inputs are 30%
/// subnormal runs about 60 times slower (`macflow bench subnormals`), and training makes
/// them: a GELU of a pre-activation below about −10 is subnormal, and so are the gradients
/// behind it. Every compute thread and every process's main thread sets it; values below
/// `f32::MIN_POSITIVE` (1.2e-38) become 0, nothing else changes. A no-op off x86-64.
pub fn flush_subnormals() {
    set_subnormal_flush(true);
}

/// Undoes [`flush_subnormals`] on this thread (IEEE subnormals; threads inherit the flag
/// of the thread that spawns them).
pub fn keep_subnormals() {
    set_subnormal_flush(false);
}

fn set_subnormal_flush(on: bool) {
    #[cfg(target_arch = "x86_64")]
    {
        const FTZ_DAZ: u32 = (1 << 15) | (1 << 6);
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr and ldmxcsr read and write this thread's own SSE control and
        // status register through a pointer to a local; only the FTZ (bit 15) and DAZ
        // (bit 6) flags change, which decide how subnormal values are read and written
        // and nothing else (no exception is unmasked).
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags));
            csr = if on { csr | FTZ_DAZ } else { csr & !FTZ_DAZ };
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, readonly, preserves_flags));
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = on;
}

/// Whether this thread flushes subnormals to zero ([`flush_subnormals`]).
pub fn flushes_subnormals() -> bool {
    let tiny = std::hint::black_box(f32::MIN_POSITIVE);
    std::hint::black_box(tiny) / std::hint::black_box(2.0f32) == 0.0
}

/// Runs `f` on a worker of the compute pool: one thread per core, or `RAYON_NUM_THREADS`.
///
/// burn-flex hands its parallel work to the rayon pool of the calling thread. Called from
/// outside a pool (e.g. `main`), every such operation is injected into the global pool and
/// the caller blocks until a worker has run it: a cross-thread hand-off per operation, which
/// made two threads slower than one before the fused activations. From inside the pool the
/// caller's thread works too. Measured with `macflow bench train` on this project's 2-vCPU
/// machines (all variants in the same interleaved rounds): the paper-sized update inside a
/// 2-thread pool against inside a 1-thread pool (`ms_per_update_one_thread`).
pub fn on_compute_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    static POOL: std::sync::OnceLock<rayon::ThreadPool> = std::sync::OnceLock::new();
    let pool = POOL.get_or_init(|| {
        let threads = std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&n| n > 0)
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("macflow-compute-{i}"))
            .start_handler(|_| flush_subnormals())
            .build()
            .expect("building the compute thread pool")
    });
    // Already on one of its workers (nested calls): run in place.
    if pool.current_thread_index().is_some() { f() } else { pool.install(f) }
}

const BRANCH_THREAD: &str = "macflow-branch-";

/// Runs two independent pieces of training work at once, each on a pool of its own with
/// half of the current pool's threads, so that the parallel operations inside each
/// (burn-flex's large matrix products) stay on its cores instead of splitting across all
/// of them and waiting on each other. On a pool of one thread (one core, or
/// `RAYON_NUM_THREADS=1`) they run one after the other on the calling thread. Both carry
/// the caller's fused-ops switch ([`super::fused`]).
pub fn join_on_own_cores<A: Send, B: Send>(
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    static BRANCHES: std::sync::OnceLock<[rayon::ThreadPool; 2]> = std::sync::OnceLock::new();
    let fused = super::fused::enabled();
    let threads = rayon::current_num_threads();
    if threads < 2 {
        return (a(), super::fused::with_switch(fused, b));
    }
    // Nested inside a branch: split that branch's own threads.
    if std::thread::current().name().is_some_and(|n| n.starts_with(BRANCH_THREAD)) {
        return rayon::join(|| super::fused::with_switch(fused, a), || super::fused::with_switch(fused, b));
    }
    let [pa, pb] = BRANCHES.get_or_init(|| {
        [0, 1].map(|i| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads / 2)
                .thread_name(move |k| format!("{BRANCH_THREAD}{i}.{k}"))
                .start_handler(|_| flush_subnormals())
                .build()
                .expect("building a branch thread pool")
        })
    });
    rayon::join(
        || pa.install(|| super::fused::with_switch(fused, a)),
        || pb.install(|| super::fused::with_switch(fused, b)),
    )
}

/// The environment variable that pins the CPU backend's kernels: `avx2` (the same bits on
/// every x86-64 CPU with AVX2 and FMA) or `native` (the default: AVX-512 where the CPU has
/// it).
pub const KERNELS_VAR: &str = "MACFLOW_KERNELS";

/// Whether [`KERNELS_VAR`] pins the AVX2 kernels in this process. An unknown value is an
/// error naming the variable.
///
/// gemm's matrix products and burn-flex's element-wise and reduction kernels (macerator)
/// pick their vector width at run time, and a sum of 16 lanes rounds otherwise than a sum
/// of 8, so a run on an AVX-512 CPU leaves an AVX2 CPU's after one update. The copies of
/// both crates that scripts/setup patches read this variable once, at their first use,
/// and stop at AVX2 when it is `avx2`. (gemm also split its sums over k at a depth taken
/// from the CPU's L1 cache; the patched copy takes it from a fixed L1 on every CPU.) This
/// project's own kernels ([`crate::nn::fused`], [`crate::nn::infer`]) add in 16 fixed lanes
/// at every width, so they do not enter into it.
pub fn kernels_pinned_to_avx2() -> anyhow::Result<bool> {
    match std::env::var(KERNELS_VAR) {
        Err(std::env::VarError::NotPresent) => Ok(false),
        Ok(v) if v == "native" => Ok(false),
        Ok(v) if v == "avx2" => Ok(true),
        Ok(v) => anyhow::bail!("{KERNELS_VAR}={v:?}: expected \"avx2\" or \"native\""),
        Err(e) => anyhow::bail!("{KERNELS_VAR}: {e}"),
    }
}

/// The vector width of the CPU backend's kernels in this process: `"avx512"`, `"avx2"`,
/// `"sse2"` (an x86-64 CPU without AVX2 and FMA), or the architecture's name elsewhere
/// (`"aarch64"`: NEON). Results repeat bit for bit between CPUs where this is the same
/// ([`kernels_pinned_to_avx2`]). Recorded in every dataset's provenance.
pub fn kernels() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") && !kernels_pinned_to_avx2().unwrap_or(false) {
            return "avx512";
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return "avx2";
        }
        return "sse2";
    }
    #[allow(unreachable_code)]
    std::env::consts::ARCH
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Tensor;

    #[test]
    fn compute_threads_flush_subnormals_to_zero() {
        assert!(on_compute_pool(flushes_subnormals), "the pool's workers flush");
        let (a, b) = on_compute_pool(|| join_on_own_cores(flushes_subnormals, flushes_subnormals));
        assert!(a && b, "so do the branch pools'");
        std::thread::spawn(|| {
            keep_subnormals();
            assert!(!flushes_subnormals(), "IEEE subnormals");
            flush_subnormals();
            assert!(flushes_subnormals());
            assert_eq!(std::hint::black_box(1e-39f32) + 0.0, 0.0, "a subnormal input reads as zero");
        })
        .join()
        .unwrap();
    }

    #[test]
    fn parses_names_and_rejects_others() {
        assert_eq!("flex".parse::<DeviceKind>().unwrap(), DeviceKind::Flex);
        assert_eq!("NdArray".parse::<DeviceKind>().unwrap(), DeviceKind::Ndarray);
        let err = "cuda".parse::<DeviceKind>().unwrap_err();
        assert!(err.to_string().contains("\"cuda\""), "{err}");
        assert!(err.to_string().contains("flex"), "{err}");
        assert_eq!(DeviceKind::default(), DeviceKind::Flex);
        for kind in DeviceKind::ALL {
            assert_eq!(kind.name().parse::<DeviceKind>().unwrap(), kind);
        }
    }

    #[test]
    fn devices_compute_and_autodiff_is_opt_in() {
        for kind in DeviceKind::ALL {
            let plain = kind.device();
            assert!(!plain.is_autodiff());
            let ad = kind.autodiff_device();
            assert!(ad.is_autodiff());
            let x = Tensor::<1>::from_floats([1.0, 2.0, 3.0], &ad).require_grad();
            let loss = (x.clone() * x.clone()).sum();
            let grads = loss.backward();
            let g: Vec<f32> = x.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
            assert_eq!(g, vec![2.0, 4.0, 6.0], "{kind}");
        }
    }
}
