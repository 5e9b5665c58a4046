//! Offline (and online) multi-agent learners behind one [`Algorithm`] trait: MAC-Flow
//! ([`macflow`]) and its baselines and ablations.
//!
//! Every algorithm consumes a [`Batch`] per update (sampled from an offline dataset or,
//! online, from the runtime's replay buffer), acts per agent from that agent's own
//! observation, and saves and loads its weights as one safetensors checkpoint.
pub mod bc;
pub mod checkpoint;
pub mod deploy;
pub mod diffusion_bc;
pub mod flow_bc;
pub mod fql;
pub mod icq;
pub mod macflow;
pub mod macql;
pub mod matd3bc;
pub mod nets;
pub mod omar;
pub mod omiga;
pub mod phases;
pub mod tanh_policy;
pub mod unit_box;

use crate::data::batch::Batch;
use crate::env::{Action, EnvSpec};
use anyhow::Result;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::path::Path;

/// Scalar training statistics of one update, by name (losses, Q statistics, ...).
pub type Metrics = BTreeMap<String, f64>;

/// An error naming the first statistic of update `update` that is not finite: the loss
/// diverged, and training on would only write NaN weights.
pub fn ensure_finite(m: &Metrics, what: &str, update: u64) -> Result<()> {
    match m.iter().find(|(_, v)| !v.is_finite()) {
        Some((k, v)) => anyhow::bail!("{what} diverged at update {update}: {k} = {v}"),
        None => Ok(()),
    }
}

/// The noise inputs `z` of a policy at evaluation ([`crate::eval::evaluate`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalNoise {
    /// A fresh draw at every step (how the actors act).
    #[default]
    Fresh,
    /// One draw from the evaluation's seed, reused at every step of every episode (the
    /// authors' released MAC-Flow code).
    Fixed,
    /// `z = 0`: each agent's action at the mode of its noise (decentralized policies only).
    Zero,
}

/// A multi-agent learner.
pub trait Algorithm: Send {
    /// Registry name, e.g. `macflow`.
    fn name(&self) -> &str;
    fn spec(&self) -> &EnvSpec;
    /// One gradient update on `batch`.
    fn update(&mut self, batch: &Batch, rng: &mut ChaCha8Rng) -> Result<Metrics>;
    /// Agent `agent`'s action from its own observation and its own noise sample
    /// (decentralized execution). `legal` is the legal-action mask for discrete spaces.
    fn act(&self, agent: usize, obs: &[f32], noise: &[f32], legal: Option<&[bool]>) -> Result<Action>;
    /// Every agent's action. Decentralized algorithms call [`Algorithm::act`] per agent
    /// (batched, rows independent); centralized ablations override it.
    fn act_all(
        &self,
        obs: &[Vec<f64>],
        legal: &[Option<Vec<bool>>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Action>>;
    /// Length of one agent's noise vector.
    fn noise_dim(&self, agent: usize) -> usize;
    /// Writes a checkpoint (atomically) that [`Algorithm::load`] restores.
    fn save(&self, path: &Path) -> Result<()>;
    fn load(&mut self, path: &Path) -> Result<()>;
    /// The optimizers, in a fixed order: their state (Adam moments) is checkpointed with
    /// [`checkpoint::save_optimizers`] so that a resumed run continues the same optimization.
    fn optimizers(&self) -> Vec<&crate::nn::Adam>;
    fn optimizers_mut(&mut self) -> Vec<&mut crate::nn::Adam>;

    /// Sets the count of updates done so far, for a run resumed from a checkpoint written
    /// after `updates` updates. Only algorithms whose update depends on it override this
    /// (MATD3's delayed actor steps).
    fn resume_at(&mut self, updates: u64) {
        let _ = updates;
    }

    /// Switches an online behaviour learner's exploration noise (MATD3's) off for
    /// evaluation, or back on. Other algorithms' noise is part of their policy, so the
    /// default ignores it.
    fn set_exploration(&mut self, on: bool) {
        let _ = on;
    }

    /// How evaluation feeds the policy's noise inputs (a config field of the algorithms
    /// that have them).
    fn eval_noise(&self) -> EvalNoise {
        EvalNoise::Fresh
    }

    /// Offline batches in windows of this many consecutive transitions instead of i.i.d.
    /// rows ([`DatasetSampler::sample_windows`](crate::data::batch::DatasetSampler::sample_windows));
    /// the online replay samples rows either way.
    fn batch_window(&self) -> Option<usize> {
        None
    }

    /// Whether its batches must carry the data's next actions (ICQ's in-sample target):
    /// the online replay then draws only transitions whose successor has arrived.
    fn needs_next_actions(&self) -> bool {
        false
    }

    /// Every agent's decentralized policy as plain weights, for the runtime's actor
    /// processes (one forward pass per action). Algorithms whose action needs more than
    /// one pass (flows, diffusion) or a joint view are not deployable this way.
    fn deployed_weights(&self) -> Result<deploy::DeployedWeights> {
        anyhow::bail!("{} has no one-pass decentralized policy to deploy to actor processes", self.name())
    }
}

/// Every algorithm name `make` accepts, with what it is.
pub const ALGORITHMS: &[(&str, &str)] = &[
    ("macflow", "MAC-Flow: joint flow BC, IGM critics, one-step policies distilled with Q maximization"),
    (
        "macflow-released",
        "MAC-Flow as the authors' released code trains it (per-agent flows, one-step TD, one snapshot, mean distillation)",
    ),
    ("macflow-no-q", "ablation: distillation without Q maximization"),
    ("macflow-no-distill", "ablation: no Stage II, the joint flow acts (centralized execution)"),
    ("macflow-central-critic", "ablation: a centralized critic Q(o, a) instead of IGM critics"),
    ("macflow-individual-flow", "ablation: per-agent flows instead of the joint flow"),
    ("bc", "behaviour cloning: unit-variance Gaussian (continuous) or categorical (discrete) per agent"),
    ("flow-bc", "per-agent flow-matching BC policies acting by 10 Euler steps, no Q, no distillation"),
    ("diffusion-bc", "per-agent DDPM BC policies (cosine schedule, 200 steps), ancestral sampling"),
    (
        "matd3bc",
        "MATD3+BC: deterministic per-agent actors, twin IGM critics (mean mixer), BC term (continuous)",
    ),
    ("matd3", "MATD3: matd3bc without the BC term, with Gaussian exploration noise 0.1 (online)"),
    (
        "ma-fql",
        "MA-FQL: decentralized flow Q-learning, per-agent flows, critics and one-step policies (continuous)",
    ),
    (
        "macql",
        "MACQL: CQL with tanh-Gaussian actors (SAC), twin mean-mixed critics, penalty on Q_tot (continuous)",
    ),
    ("icq", "ICQ: in-sample critic targets with softmax importance weights, mixer, weighted BC (continuous)"),
    ("omar", "OMAR: independent TD3+CQL learners, actors rectified toward a CEM action search (continuous)"),
    (
        "omiga",
        "OMIGA: in-sample Q, V and mixer with global-to-local value regularization, weighted BC (continuous)",
    ),
];

/// Builds algorithm `name` for `spec`. `overrides` (JSON object) replaces fields of the
/// algorithm's config, e.g. `{"hidden": [64, 64]}`; unknown fields are an error. The
/// learners that model actions in `[-1, 1]` get an env with other boxes through
/// [`unit_box::UnitBox`].
pub fn make(
    name: &str,
    spec: &EnvSpec,
    device: crate::nn::DeviceKind,
    seed: u64,
    overrides: Option<&serde_json::Value>,
) -> Result<Box<dyn Algorithm>> {
    match unit_box_spec(name, spec) {
        Some(unit) => {
            Ok(Box::new(unit_box::UnitBox::new(build(name, &unit, device, seed, overrides)?, spec)?))
        }
        None => build(name, spec, device, seed, overrides),
    }
}

/// The `[-1, 1]` spec [`make`] builds `name` on for `spec`, where it wraps it in a
/// [`unit_box::UnitBox`].
fn unit_box_spec(name: &str, spec: &EnvSpec) -> Option<EnvSpec> {
    let in_unit_box =
        name.starts_with("macflow") || ["bc", "flow-bc", "diffusion-bc", "ma-fql"].contains(&name);
    unit_box::unit_spec(spec).filter(|_| in_unit_box)
}

/// The spec a checkpoint of `name` trained on `spec` records in its header: `spec`, or its
/// `[-1, 1]` form for a learner in a [`unit_box::UnitBox`] (MPE Spread's `[0, 1]` boxes).
pub fn checkpoint_spec(name: &str, spec: &EnvSpec) -> EnvSpec {
    unit_box_spec(name, spec).unwrap_or_else(|| spec.clone())
}

/// [`make`] without the unit-box map.
fn build(
    name: &str,
    spec: &EnvSpec,
    device: crate::nn::DeviceKind,
    seed: u64,
    overrides: Option<&serde_json::Value>,
) -> Result<Box<dyn Algorithm>> {
    use macflow::{CriticKind, FlowKind, MacFlow, MacFlowConfig};
    fn config<C: Default + serde::Serialize + serde::de::DeserializeOwned>(
        overrides: Option<&serde_json::Value>,
    ) -> Result<C> {
        overrides.map_or_else(|| Ok(C::default()), |o| merge_config(C::default(), o))
    }
    match name {
        "bc" => return Ok(Box::new(bc::Bc::new(spec, config(overrides)?, device, seed)?)),
        "flow-bc" => return Ok(Box::new(flow_bc::FlowBc::new(spec, config(overrides)?, device, seed)?)),
        "diffusion-bc" => {
            return Ok(Box::new(diffusion_bc::DiffusionBc::new(spec, config(overrides)?, device, seed)?));
        }
        _ => {}
    }
    if name == "matd3bc" || name == "matd3" {
        let base =
            if name == "matd3" { matd3bc::Matd3BcConfig::matd3() } else { matd3bc::Matd3BcConfig::default() };
        let cfg = match overrides {
            Some(o) => merge_config(base, o)?,
            None => base,
        };
        return Ok(Box::new(matd3bc::Matd3Bc::new(spec, cfg, device, seed)?));
    }
    match name {
        "macql" => return Ok(Box::new(macql::MaCql::new(spec, config(overrides)?, device, seed)?)),
        "icq" => return Ok(Box::new(icq::Icq::new(spec, config(overrides)?, device, seed)?)),
        "omar" => return Ok(Box::new(omar::Omar::new(spec, config(overrides)?, device, seed)?)),
        "omiga" => return Ok(Box::new(omiga::Omiga::new(spec, config(overrides)?, device, seed)?)),
        _ => {}
    }
    if name == "ma-fql" {
        let cfg = match overrides {
            Some(o) => merge_config(fql::MaFqlConfig::default(), o)?,
            None => fql::MaFqlConfig::default(),
        };
        return Ok(Box::new(fql::MaFql::new(spec, cfg, device, seed)?));
    }
    let mut cfg = MacFlowConfig::default();
    match name {
        "macflow" => {}
        "macflow-released" => cfg = MacFlowConfig::released(),
        "macflow-no-q" => cfg.q_max = false,
        "macflow-no-distill" => cfg.distill = false,
        "macflow-central-critic" => cfg.critic = CriticKind::Centralized,
        "macflow-individual-flow" => cfg.flow = FlowKind::Individual,
        _ => anyhow::bail!(
            "unknown algorithm '{name}'; known: {}",
            ALGORITHMS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
        ),
    }
    if let Some(o) = overrides {
        cfg = merge_config(cfg, o)?;
    }
    Ok(Box::new(MacFlow::new(spec, cfg, device, seed)?))
}

/// `base` with the fields of the JSON object `overrides` replaced (unknown fields rejected).
pub fn merge_config<C: serde::Serialize + serde::de::DeserializeOwned>(
    base: C,
    overrides: &serde_json::Value,
) -> Result<C> {
    let mut v = serde_json::to_value(base)?;
    let (Some(obj), Some(over)) = (v.as_object_mut(), overrides.as_object()) else {
        anyhow::bail!("config overrides must be a JSON object, got {overrides}");
    };
    for (k, val) in over {
        obj.insert(k.clone(), val.clone());
    }
    serde_json::from_value(v).map_err(|e| anyhow::anyhow!("config override: {e}"))
}
