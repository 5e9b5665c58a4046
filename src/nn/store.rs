//! Saving and loading modules as safetensors (via burn-store), written atomically.
//!
//! Tensors are named by their path in the module (`layers.0.weight`, `norms.1.gamma`, ...);
//! [`save_mlp`] also records the [`MlpConfig`] as JSON in the file's metadata so
//! [`load_mlp`] can rebuild the network without being told its shape.
use crate::fsutil::atomic_write;
use crate::nn::{Mlp, MlpConfig};
use anyhow::{Context, Result, anyhow, bail};
use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use std::path::Path;

/// Metadata key holding an [`Mlp`]'s config as JSON.
pub const MLP_CONFIG_KEY: &str = "macflow.mlp_config";

/// Serializes `module`'s parameters to safetensors bytes, with extra string metadata.
pub fn module_to_bytes<M: Module>(module: &M, metadata: &[(&str, String)]) -> Result<Vec<u8>> {
    let mut store = SafetensorsStore::from_bytes(None);
    for (k, v) in metadata {
        store = store.metadata(*k, v.clone());
    }
    module.save_into(&mut store).map_err(|e| anyhow!("cannot serialize module: {e}"))?;
    store.get_bytes().map_err(|e| anyhow!("cannot serialize module: {e}"))
}

/// Loads safetensors `bytes` into `module` (which fixes the expected names and shapes):
/// every parameter must be present with its exact shape, and no tensor may be left over.
pub fn module_from_bytes<M: Module>(mut module: M, bytes: Vec<u8>) -> Result<M> {
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).validate(true).allow_partial(false);
    let result = module.load_from(&mut store).map_err(|e| anyhow!("{e}"))?;
    if !result.errors.is_empty() {
        bail!("{:?}", result.errors);
    }
    if !result.unused.is_empty() {
        bail!("tensors that the module has no parameter for: {:?}", result.unused);
    }
    Ok(module)
}

/// Saves `module`'s parameters to `path` as safetensors, atomically.
pub fn save_module<M: Module>(module: &M, path: &Path) -> Result<()> {
    let bytes = module_to_bytes(module, &[]).with_context(|| format!("saving {}", path.display()))?;
    atomic_write(path, &bytes)
}

/// Loads the parameters in the safetensors file `path` into `module`, checking that names
/// and shapes match exactly.
pub fn load_module<M: Module>(module: M, path: &Path) -> Result<M> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    module_from_bytes(module, bytes)
        .with_context(|| format!("cannot load module weights from {}", path.display()))
}

/// Saves an [`Mlp`] with its config in the file's metadata.
pub fn save_mlp(mlp: &Mlp, path: &Path) -> Result<()> {
    let config = serde_json::to_string(mlp.config())?;
    let bytes = module_to_bytes(mlp, &[(MLP_CONFIG_KEY, config)])
        .with_context(|| format!("saving {}", path.display()))?;
    atomic_write(path, &bytes)
}

/// Loads an [`Mlp`] saved by [`save_mlp`] onto `device`.
pub fn load_mlp(path: &Path, device: &Device) -> Result<Mlp> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let config =
        read_mlp_config(&bytes).with_context(|| format!("cannot load an MLP from {}", path.display()))?;
    let mlp = config.init(0, device)?;
    module_from_bytes(mlp, bytes).with_context(|| format!("cannot load MLP weights from {}", path.display()))
}

fn read_mlp_config(bytes: &[u8]) -> Result<MlpConfig> {
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| anyhow!("not safetensors: {e}"))?;
    let json = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(MLP_CONFIG_KEY))
        .ok_or_else(|| anyhow!("no {MLP_CONFIG_KEY} metadata (not written by save_mlp)"))?;
    serde_json::from_str(json).with_context(|| format!("bad {MLP_CONFIG_KEY} metadata"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::DeviceKind;
    use burn::tensor::{Distribution, Tensor};

    fn out(m: &Mlp, x: &Tensor<2>) -> Vec<f32> {
        m.forward(x.clone()).into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn round_trip_gives_identical_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let device = DeviceKind::Flex.device();
        device.seed(3);
        let x = Tensor::<2>::random([5, 7], Distribution::Normal(0.0, 1.0), &device);
        for layer_norm in [false, true] {
            let cfg = MlpConfig::new(7, &[32, 16], 3, layer_norm);
            // Train a little so LayerNorm gamma/beta and biases are not at their init values.
            let ad = DeviceKind::Flex.autodiff_device();
            let mut mlp = cfg.init(11, &ad).unwrap();
            let mut adam = crate::nn::Adam::new(&crate::nn::AdamSettings { lr: 1e-2, ..Default::default() });
            let xa = x.clone().to_device(&ad);
            for _ in 0..3 {
                let loss = mlp.forward(xa.clone()).powf_scalar(2.0).mean();
                mlp = adam.step(mlp, loss);
            }
            let mlp = mlp.valid();
            let path = dir.path().join(format!("mlp_{layer_norm}.safetensors"));
            save_module(&mlp, &path).unwrap();
            let fresh = cfg.init(99, &device).unwrap();
            assert_ne!(out(&fresh, &x), out(&mlp, &x));
            let loaded = load_module(fresh, &path).unwrap();
            assert_eq!(out(&loaded, &x), out(&mlp, &x));
            assert_eq!(loaded.export_weights(), mlp.export_weights());

            let path2 = dir.path().join(format!("mlp_cfg_{layer_norm}.safetensors"));
            save_mlp(&mlp, &path2).unwrap();
            let loaded = load_mlp(&path2, &DeviceKind::Ndarray.device()).unwrap();
            assert_eq!(loaded.config(), &cfg);
            assert_eq!(loaded.export_weights(), mlp.export_weights());
            // Plain safetensors: readable by the safetensors crate with the expected names.
            let bytes = std::fs::read(&path).unwrap();
            let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            let mut names: Vec<String> = st.names().into_iter().map(String::from).collect();
            names.sort();
            let mut want = vec!["layers.0.bias", "layers.0.weight", "layers.1.bias", "layers.1.weight"];
            want.extend(["layers.2.bias", "layers.2.weight"]);
            if layer_norm {
                want.extend(["norms.0.beta", "norms.0.gamma", "norms.1.beta", "norms.1.gamma"]);
            }
            want.sort();
            assert_eq!(names, want);
            assert_eq!(st.tensor("layers.0.weight").unwrap().shape(), &[7, 32]);
        }
        // No temporaries left behind.
        assert!(
            std::fs::read_dir(dir.path()).unwrap().all(|e| !e
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with(".tmp"))
        );
    }

    #[test]
    fn shape_mismatch_and_missing_files_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let device = DeviceKind::Flex.device();
        let path = dir.path().join("small.safetensors");
        save_module(&MlpConfig::new(7, &[32], 3, true).init(1, &device).unwrap(), &path).unwrap();
        for other in [
            MlpConfig::new(7, &[16], 3, true),
            MlpConfig::new(7, &[32], 3, false),
            MlpConfig::new(7, &[32, 32], 3, true),
        ] {
            let err = load_module(other.init(1, &device).unwrap(), &path).unwrap_err();
            let msg = format!("{err:#}");
            assert!(msg.contains("small.safetensors"), "{msg}");
        }
        let err =
            load_module(MlpConfig::new(7, &[16], 3, true).init(1, &device).unwrap(), &path).unwrap_err();
        assert!(format!("{err:#}").contains("layers.0.weight"), "{err:#}");
        let missing = dir.path().join("nope.safetensors");
        let err = load_mlp(&missing, &device).unwrap_err();
        assert!(format!("{err:#}").contains("nope.safetensors"));
        // A file without the config metadata is refused by load_mlp, with the file named.
        let err = load_mlp(&path, &device).unwrap_err();
        assert!(
            format!("{err:#}").contains("small.safetensors") && format!("{err:#}").contains(MLP_CONFIG_KEY)
        );
    }
}
