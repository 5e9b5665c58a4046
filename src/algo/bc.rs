//! Behaviour cloning (appendix F, "BC"): per-agent policies regressed on the dataset's
//! actions. Continuous: a Gaussian with unit standard deviation, whose negative
//! log-likelihood is `½‖a − μ(o_i)‖²` up to a constant; it acts with its mean. Discrete: a
//! categorical over the (legal-masked) logits, trained by cross-entropy; it acts with the
//! argmax.
use super::nets::{
    AgentMlp, Sharing, check_batch, output_to_action, pad_observations, padded_agent_obs, tensor2, to_vec,
};
use super::{Algorithm, Metrics, checkpoint};
use crate::data::batch::Batch;
use crate::env::{Action, EnvSpec};
use crate::nn::{Adam, AdamSettings, DeviceKind, Matmul, MlpConfig};
use anyhow::{Context, Result, ensure};
use burn::module::Module;
use burn::tensor::Device;
use burn::tensor::activation::log_softmax;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BcConfig {
    /// Hidden sizes of every MLP (appendix F: [512, 512, 512, 512]).
    pub hidden: Vec<usize>,
    /// LayerNorm in the policy's hidden layers (off).
    pub layer_norm: bool,
    /// Every network's Adam (appendix G.4: lr 3e-4, ε 1e-5).
    pub adam: AdamSettings,
    /// One network shared by all agents with a one-hot agent id (the default, as the reference
    /// implementations), or one network per agent.
    pub sharing: Sharing,
    /// Matrix products of the Dense layers in training: `f32`, or `bf16` on the CPU's bf16
    /// engine, AMX or AVX-512 BF16 (f32 accumulation and f32 weights; f32 where it has
    /// neither).
    pub matmul: Matmul,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            hidden: vec![512, 512, 512, 512],
            layer_norm: false,
            adam: AdamSettings::default(),
            sharing: Sharing::Shared,
            matmul: Matmul::F32,
        }
    }
}

pub struct Bc {
    cfg: BcConfig,
    spec: EnvSpec,
    device_kind: DeviceKind,
    train_device: Device,
    infer_device: Device,
    /// μ(o_i): the action mean, or the logits.
    policy: Option<AgentMlp>,
    opt: Adam,
    n: usize,
    o: usize,
    a: usize,
    discrete: bool,
}

impl Bc {
    pub fn new(spec: &EnvSpec, cfg: BcConfig, device_kind: DeviceKind, seed: u64) -> Result<Self> {
        ensure!(!cfg.hidden.is_empty(), "hidden sizes must not be empty");
        let (n, o, a) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        let train_device = device_kind.autodiff_device();
        let policy = AgentMlp::new(
            cfg.sharing,
            n,
            &MlpConfig::new(o, &cfg.hidden, a, cfg.layer_norm).with_matmul(cfg.matmul),
            seed,
            &train_device,
        )?;
        Ok(Bc {
            opt: Adam::new(&cfg.adam),
            cfg,
            spec: spec.clone(),
            device_kind,
            train_device,
            infer_device: device_kind.device(),
            policy: Some(policy),
            n,
            o,
            a,
            discrete: spec.is_discrete(),
        })
    }

    fn policy(&self) -> &AgentMlp {
        self.policy.as_ref().expect("policy present outside update")
    }
}

impl Algorithm for Bc {
    fn name(&self) -> &str {
        "bc"
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn update(&mut self, batch: &Batch, _rng: &mut ChaCha8Rng) -> Result<Metrics> {
        let (n, o, a, b) = (self.n, self.o, self.a, batch.size);
        check_batch(batch, n, o, a, self.discrete, &self.spec.id)?;
        let dev = &self.train_device;
        let policy = self.policy.take().expect("policy present");
        let out = policy.forward(tensor2(batch.obs.clone(), b * n, o, dev));
        let target = tensor2(batch.actions.clone(), b * n, a, dev);
        let loss = if self.discrete {
            let mask = batch.legal.clone().context("discrete batches carry legal masks")?;
            let penalty = tensor2(mask.iter().map(|&l| (l - 1.0) * 1e9).collect(), b * n, a, dev);
            (log_softmax(out + penalty, 1) * target).sum().neg() / b as f64
        } else {
            (out - target).square().sum() * 0.5 / b as f64
        };
        let value = loss.clone().into_scalar::<f32>() as f64;
        self.policy = Some(self.opt.step(policy, loss));
        Ok(Metrics::from([("bc_loss".to_string(), value)]))
    }

    fn act(&self, agent: usize, obs: &[f32], _noise: &[f32], legal: Option<&[bool]>) -> Result<Action> {
        let padded = padded_agent_obs(&self.spec, agent, obs, self.o)?;
        let policy = self.policy().valid();
        let row = to_vec(policy.forward_agent(agent, tensor2(padded, 1, self.o, &self.infer_device)));
        output_to_action(&self.spec, agent, &row, legal)
    }

    fn act_all(
        &self,
        obs: &[Vec<f64>],
        legal: &[Option<Vec<bool>>],
        _rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Action>> {
        ensure!(obs.len() == self.n, "expected {} observations, got {}", self.n, obs.len());
        let flat = pad_observations(obs, self.o);
        let out = to_vec(self.policy().valid().forward(tensor2(flat, self.n, self.o, &self.infer_device)));
        (0..self.n)
            .map(|i| {
                output_to_action(
                    &self.spec,
                    i,
                    &out[i * self.a..(i + 1) * self.a],
                    legal.get(i).and_then(|l| l.as_deref()),
                )
            })
            .collect()
    }

    fn noise_dim(&self, _agent: usize) -> usize {
        0
    }

    fn optimizers(&self) -> Vec<&crate::nn::Adam> {
        vec![&self.opt]
    }

    fn optimizers_mut(&mut self) -> Vec<&mut crate::nn::Adam> {
        vec![&mut self.opt]
    }

    fn save(&self, path: &Path) -> Result<()> {
        checkpoint::save(self.policy(), "bc", &self.spec, &self.cfg, self.device_kind, path)
    }

    fn deployed_weights(&self) -> Result<super::deploy::DeployedWeights> {
        let nets = self.policy();
        let mut spec =
            super::deploy::DeploySpec::for_inputs(self.o, 0, if nets.shared() { self.n } else { 0 }, self.a);
        spec.discrete = self.discrete;
        super::deploy::DeployedWeights::from_mlps(&nets.nets, spec)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let net = MlpConfig::new(self.o, &self.cfg.hidden, self.a, self.cfg.layer_norm)
            .with_matmul(self.cfg.matmul);
        let fresh = AgentMlp::new(self.cfg.sharing, self.n, &net, 0, &self.train_device)?;
        self.policy = Some(checkpoint::load(fresh, "bc", &self.spec, path)?);
        Ok(())
    }
}
