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
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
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
    pub fn device(self) -> Device {
        init_thread_pool();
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

/// Sizes rayon's global pool, on which burn-flex runs its large matrix products, to one
/// thread unless `RAYON_NUM_THREADS` says otherwise (rayon reads that variable itself).
///
/// One is the measured choice on this project's 2-vCPU machines: `macflow bench train`
/// took 268 and 274 ms per update with one thread against 396 and 343 ms with two
/// (alternating runs), because the two vCPUs give about 1.4x one's throughput and rayon's
/// hand-offs eat the rest. The runtime's processes share the cores as well. On a machine
/// with real cores to spare, `RAYON_NUM_THREADS=N` parallelizes the matrix products.
pub fn init_thread_pool() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            // Fails only if the pool was already built (then it has its size already).
            let _ = rayon::ThreadPoolBuilder::new().num_threads(1).build_global();
        }
    });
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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Tensor;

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
