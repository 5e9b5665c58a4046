//! Checkpoints: one safetensors file per trained algorithm, its networks' parameters
//! plus, in the header, the algorithm name, its config and the env spec, so that
//! `macflow eval` can rebuild the algorithm from the file alone.
//!
//! For resuming training, the optimizers' state (Adam moments and step counts) goes to a
//! second safetensors file ([`save_optimizers`]), one byte tensor per optimizer, tagged with
//! the update count it belongs to. Optimizer state is keyed by parameter id, so the
//! checkpoint also records its parameters' ids and [`load`] gives them back to the loaded
//! networks.
use crate::env::EnvSpec;
use crate::nn::{Adam, DeviceKind, module_from_bytes, module_to_bytes};
use anyhow::{Context, Result, bail, ensure};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::Tensor;
use serde::Serialize;
use std::path::Path;

/// What a checkpoint's header says about itself.
#[derive(Debug)]
pub struct CheckpointHeader {
    pub algo: String,
    pub spec: EnvSpec,
    pub config: serde_json::Value,
    pub device: String,
    /// The parameters' ids, in visit order (absent in older checkpoints).
    pub param_ids: Option<Vec<u64>>,
}

pub const KEY_ALGO: &str = "macflow.algo";
pub const KEY_SPEC: &str = "macflow.env_spec";
pub const KEY_CONFIG: &str = "macflow.config";
pub const KEY_DEVICE: &str = "macflow.device";
/// The networks' parameter ids in visit order (a JSON array of integers).
pub const KEY_PARAM_IDS: &str = "macflow.param_ids";
/// In an optimizer-state file: the update count the state belongs to.
pub const KEY_UPDATES: &str = "macflow.updates";

/// Parameter ids in visit order.
#[derive(Default)]
struct Ids(Vec<u64>);

impl ModuleVisitor for Ids {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.id.val());
    }
}

/// Gives the parameters, in visit order, the ids of `ids`.
struct SetIds(std::vec::IntoIter<u64>);

impl ModuleMapper for SetIds {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (_, value, mapper) = param.consume();
        let id = self.0.next().expect("id count was checked");
        Param::from_mapped_value(ParamId::from(id), value, mapper)
    }
}

fn param_ids<M: Module>(module: &M) -> Vec<u64> {
    let mut ids = Ids::default();
    module.visit(&mut ids);
    ids.0
}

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
        param_ids: m
            .get(KEY_PARAM_IDS)
            .map(|v| serde_json::from_str(v))
            .transpose()
            .context("metadata 'macflow.param_ids'")?,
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
    let mut meta = metadata(algo, spec, cfg, device)?;
    meta.push((KEY_PARAM_IDS.into(), serde_json::to_string(&param_ids(module))?));
    let meta: Vec<(&str, String)> = meta.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
    let bytes =
        module_to_bytes(module, &meta).with_context(|| format!("saving checkpoint {}", path.display()))?;
    crate::fsutil::atomic_write(path, &bytes)
}

/// Reads the checkpoint at `path` into `fresh` (which fixes the expected tensors), after
/// checking that it holds algorithm `algo` trained on `spec`; every error names the file.
/// The loaded parameters get the ids they had when saved (checkpoints written before ids
/// were recorded keep `fresh`'s).
pub fn load<M: Module>(fresh: M, algo: &str, spec: &EnvSpec, path: &Path) -> Result<M> {
    let in_file = || format!("checkpoint {}", path.display());
    let bytes = std::fs::read(path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    let header = read_header(&bytes).with_context(in_file)?;
    header.check(algo, spec).with_context(in_file)?;
    let ids = header.param_ids.clone();
    let module = module_from_bytes(fresh, bytes).with_context(in_file)?;
    match ids {
        None => Ok(module),
        Some(ids) => {
            let count = param_ids(&module).len();
            ensure!(ids.len() == count, "{}: {} parameter ids for {count} parameters", in_file(), ids.len());
            Ok(module.map(&mut SetIds(ids.into_iter())))
        }
    }
}

/// Writes the state of `optimizers` (in this order) to `path`, tagged with `updates`,
/// atomically.
pub fn save_optimizers(optimizers: &[&Adam], updates: u64, path: &Path) -> Result<()> {
    let states = optimizers.iter().map(|o| o.state_bytes()).collect::<Result<Vec<_>>>()?;
    let views = states
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::U8, vec![b.len()], b)?;
            Ok((format!("optimizer.{i}"), view))
        })
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()
        .map_err(|e| anyhow::anyhow!("optimizer state: {e}"))?;
    let meta = std::collections::HashMap::from([(KEY_UPDATES.to_string(), updates.to_string())]);
    let bytes =
        safetensors::serialize(views, Some(meta)).map_err(|e| anyhow::anyhow!("optimizer state: {e}"))?;
    crate::fsutil::atomic_write(path, &bytes)
}

/// Restores [`save_optimizers`]' state into `optimizers` if `path` holds the state of
/// update `updates` for as many optimizers; returns whether it did. A file from another
/// update (a crash between the two writes of a checkpoint) is left unused.
pub fn load_optimizers(optimizers: &mut [&mut Adam], updates: u64, path: &Path) -> Result<bool> {
    let in_file = || format!("optimizer state {}", path.display());
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", in_file()))?;
    let file =
        safetensors::SafeTensors::deserialize(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", in_file()))?;
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", in_file()))?;
    let tag = meta.metadata().as_ref().and_then(|m| m.get(KEY_UPDATES)).and_then(|v| v.parse::<u64>().ok());
    if tag != Some(updates) || file.len() != optimizers.len() {
        return Ok(false);
    }
    for (i, opt) in optimizers.iter_mut().enumerate() {
        let t = file.tensor(&format!("optimizer.{i}")).map_err(|e| anyhow::anyhow!("{}: {e}", in_file()))?;
        if t.dtype() != safetensors::Dtype::U8 {
            bail!("{}: optimizer.{i} is not a byte tensor", in_file());
        }
        opt.load_state_bytes(t.data().to_vec()).with_context(in_file)?;
    }
    Ok(true)
}
