//! Checkpoints: one safetensors file per trained algorithm, its networks' parameters
//! plus, in the header, the algorithm name, its config and the env spec, so that
//! `macflow eval` can rebuild the algorithm from the file alone.
use crate::env::EnvSpec;
use crate::nn::{DeviceKind, module_from_bytes, module_to_bytes};
use anyhow::{Context, Result, ensure};
use burn::module::Module;
use serde::Serialize;
use std::path::Path;

/// What a checkpoint's header says about itself.
#[derive(Debug)]
pub struct CheckpointHeader {
    pub algo: String,
    pub spec: EnvSpec,
    pub config: serde_json::Value,
    pub device: String,
}

pub const KEY_ALGO: &str = "macflow.algo";
pub const KEY_SPEC: &str = "macflow.env_spec";
pub const KEY_CONFIG: &str = "macflow.config";
pub const KEY_DEVICE: &str = "macflow.device";

fn metadata(
    algo: &str,
    spec: &EnvSpec,
    cfg: &impl Serialize,
    device: DeviceKind,
) -> Result<Vec<(String, String)>> {
    Ok(vec![
        (KEY_ALGO.into(), algo.into()),
        (KEY_SPEC.into(), serde_json::to_string(spec)?),
        (KEY_CONFIG.into(), serde_json::to_string(cfg)?),
        (KEY_DEVICE.into(), device.name().into()),
    ])
}

pub fn read_header(bytes: &[u8]) -> Result<CheckpointHeader> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| anyhow::anyhow!("not a valid safetensors checkpoint: {e}"))?;
    let m = meta.metadata().as_ref().context("no metadata: not a macflow checkpoint")?;
    let get =
        |k: &str| m.get(k).with_context(|| format!("metadata key '{k}' missing: not a macflow checkpoint"));
    Ok(CheckpointHeader {
        algo: get(KEY_ALGO)?.clone(),
        spec: serde_json::from_str(get(KEY_SPEC)?).context("metadata 'macflow.env_spec'")?,
        config: serde_json::from_str(get(KEY_CONFIG)?).context("metadata 'macflow.config'")?,
        device: get(KEY_DEVICE)?.clone(),
    })
}

impl CheckpointHeader {
    pub fn check(&self, algo: &str, spec: &EnvSpec) -> Result<()> {
        ensure!(self.algo == algo, "holds algorithm '{}', not '{algo}'", self.algo);
        ensure!(
            self.spec == *spec,
            "was trained on env '{}' with a different spec than '{}'",
            self.spec.id,
            spec.id
        );
        Ok(())
    }
}

/// Writes `module` with its provenance header, atomically.
pub fn save<M: Module>(
    module: &M,
    algo: &str,
    spec: &EnvSpec,
    cfg: &impl Serialize,
    device: DeviceKind,
    path: &Path,
) -> Result<()> {
    let meta = metadata(algo, spec, cfg, device)?;
    let meta: Vec<(&str, String)> = meta.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
    let bytes =
        module_to_bytes(module, &meta).with_context(|| format!("saving checkpoint {}", path.display()))?;
    crate::fsutil::atomic_write(path, &bytes)
}

/// Reads the checkpoint at `path` into `fresh` (which fixes the expected tensors), after
/// checking that it holds algorithm `algo` trained on `spec`; every error names the file.
pub fn load<M: Module>(fresh: M, algo: &str, spec: &EnvSpec, path: &Path) -> Result<M> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    let header = read_header(&bytes).with_context(|| format!("checkpoint {}", path.display()))?;
    header.check(algo, spec).with_context(|| format!("checkpoint {}", path.display()))?;
    module_from_bytes(fresh, bytes).with_context(|| format!("checkpoint {}", path.display()))
}
