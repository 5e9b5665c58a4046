//! Flow BC (appendix F, "Flow BC"): per-agent flow-matching policies `v_φ(t, o_i, x)`
//! trained by the single-policy flow-BC loss of Section 2 (`\label{flowBC}`, eq. 5 in the
//! LaTeX source; MAC-Flow's Stage I is its joint form) on each agent's own observation,
//! `‖v(t, o_i, x_t) − (a_i − x_0)‖²` with `x_t = (1 − t) x_0 + t a_i`, on the dataset's
//! actions, with neither Q maximization nor distillation: the trained flow itself acts,
//! by `flow_steps` Euler steps (Algorithm 2) from the agent's own noise `z_i ~ N(0, I)`.
//! The flows are individual (one per agent, or one shared with a one-hot agent id) so
//! that execution is decentralized, which also means the policy is a product of
//! marginals: it cannot express a coupling between agents' actions (see the XOR test).
//! The loss and sampler are MAC-Flow's own ([`flow_matching_loss`], [`euler`]): the
//! appendix builds Flow BC "on top of the same codebase ... sharing the same
//! flow-matching implementation".
//!
//! Discrete actions are handled as MAC-Flow does (appendix E): the flow runs from noise
//! to the one-hot action, and the agent takes the argmax of the integrated flow over its
//! legal actions.
use super::nets::{
    AgentMlp, OneAgent, Sharing, check_action_spaces, check_batch, euler, flow_matching_loss, normal,
    output_to_action, pad_observations, padded_agent_obs, tensor2, to_vec, uniform,
};
use super::{Algorithm, Metrics, checkpoint};
use crate::data::batch::Batch;
use crate::env::{Action, EnvSpec};
use crate::nn::{Adam, AdamSettings, DeviceKind, InferenceMlp, Matmul, MlpConfig};
use anyhow::{Result, ensure};
use burn::module::Module;
use burn::tensor::Device;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::path::Path;

/// Every hyperparameter of Flow BC, with the paper's defaults (appendix F: 512x4 MLPs,
/// 10 flow steps; the optimizer and sharing as MAC-Flow's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlowBcConfig {
    /// Hidden sizes of every MLP (appendix F: [512, 512, 512, 512]).
    pub hidden: Vec<usize>,
    /// LayerNorm in the policy's hidden layers (off).
    pub layer_norm: bool,
    /// Every network's Adam (appendix G.4: lr 3e-4, ε 1e-5).
    pub adam: AdamSettings,
    /// Euler steps M of Algorithm 2 at act time.
    pub flow_steps: usize,
    /// One network shared by all agents with a one-hot agent id (the default, as the reference
    /// implementations), or one network per agent.
    pub sharing: Sharing,
    /// Matrix products of the Dense layers in training: `f32`, or `bf16` on the CPU's bf16
    /// engine, AMX or AVX-512 BF16 (f32 accumulation and f32 weights; f32 where it has
    /// neither).
    pub matmul: Matmul,
    /// The noise inputs at evaluation: `fresh` at every step, `fixed` (one draw reused),
    /// or `zero`.
    pub eval_noise: super::EvalNoise,
}

impl Default for FlowBcConfig {
    fn default() -> Self {
        FlowBcConfig {
            hidden: vec![512, 512, 512, 512],
            layer_norm: false,
            adam: AdamSettings::default(),
            flow_steps: 10,
            sharing: Sharing::Shared,
            matmul: Matmul::F32,
            eval_noise: super::EvalNoise::Fresh,
        }
    }
}

impl FlowBcConfig {
    fn net(&self, o: usize, a: usize) -> MlpConfig {
        // Input [o_i, x, t], output the velocity.
        MlpConfig::new(o + a + 1, &self.hidden, a, self.layer_norm).with_matmul(self.matmul)
    }
}

pub struct FlowBc {
    cfg: FlowBcConfig,
    spec: EnvSpec,
    device_kind: DeviceKind,
    train_device: Device,
    infer_device: Device,
    flow: Option<AgentMlp>,
    opt: Adam,
    /// Inference copy (no autodiff), rebuilt after each update when first needed.
    deploy: RefCell<Option<AgentMlp>>,
    n: usize,
    o: usize,
    a: usize,
    discrete: bool,
}

impl FlowBc {
    pub fn new(spec: &EnvSpec, cfg: FlowBcConfig, device_kind: DeviceKind, seed: u64) -> Result<Self> {
        ensure!(!cfg.hidden.is_empty() && cfg.hidden.iter().all(|&h| h > 0), "hidden sizes must be positive");
        ensure!(cfg.flow_steps >= 1, "flow_steps must be at least 1");
        let discrete = check_action_spaces(spec)?;
        let (n, o, a) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        let train_device = device_kind.autodiff_device();
        let flow = AgentMlp::new(cfg.sharing, n, &cfg.net(o, a), seed, &train_device)?;
        Ok(FlowBc {
            opt: Adam::new(&cfg.adam),
            cfg,
            spec: spec.clone(),
            device_kind,
            train_device,
            infer_device: device_kind.device(),
            flow: Some(flow),
            deploy: RefCell::new(None),
            n,
            o,
            a,
            discrete,
        })
    }

    fn flow(&self) -> &AgentMlp {
        self.flow.as_ref().expect("flow present outside update")
    }

    fn with_deploy<R>(&self, f: impl FnOnce(&AgentMlp) -> R) -> R {
        f(self.deploy.borrow_mut().get_or_insert_with(|| self.flow().valid()))
    }

    /// `samples` draws of agent `agent`'s flow at observation `obs`: `[samples, A]` flat,
    /// the raw integrated flow (unclipped; a one-hot relaxation for discrete spaces).
    pub fn sample(&self, agent: usize, obs: &[f64], samples: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
        let (o, a) = (self.o, self.a);
        let cond = pad_observations(&[obs.to_vec()], o).repeat(samples);
        let z = normal(rng, samples * a);
        let d = &self.infer_device;
        self.with_deploy(|flow| {
            to_vec(euler(
                &OneAgent(flow, agent),
                tensor2(cond, samples, o, d),
                tensor2(z, samples, a, d),
                self.cfg.flow_steps,
            ))
        })
    }

    /// Agent `agent`'s flow policy on the lean batch-1 path ([`InferenceMlp`]),
    /// numerically the same Euler rollout as [`Algorithm::act`].
    pub fn deployed_policy(&self, agent: usize) -> Result<DeployedFlow> {
        ensure!(agent < self.n, "agent {agent} out of range ({} agents)", self.n);
        let flow = self.flow();
        let shared = flow.shared();
        let net = InferenceMlp::from_mlp(&flow.nets[if shared { 0 } else { agent }]);
        let (o, a) = (self.o, self.a);
        let mut input = vec![0.0f32; o + a + 1 + if shared { self.n } else { 0 }];
        if shared {
            input[o + a + 1 + agent] = 1.0;
        }
        Ok(DeployedFlow { net, input, x: vec![0.0; a], o, a, steps: self.cfg.flow_steps })
    }
}

impl Algorithm for FlowBc {
    fn name(&self) -> &str {
        "flow-bc"
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn eval_noise(&self) -> super::EvalNoise {
        self.cfg.eval_noise
    }

    fn update(&mut self, batch: &Batch, rng: &mut ChaCha8Rng) -> Result<Metrics> {
        check_batch(batch, self.n, self.o, self.a, self.discrete, &self.spec.id)?;
        let (n, o, a, b) = (self.n, self.o, self.a, batch.size);
        let dev = &self.train_device;
        // Independent flows: each agent row draws its own x_0 and t.
        let (x0, t) = (normal(rng, b * n * a), uniform(rng, b * n));
        let flow = self.flow.take().expect("flow present");
        let loss = flow_matching_loss(
            &flow,
            tensor2(batch.obs.clone(), b * n, o, dev),
            tensor2(batch.actions.clone(), b * n, a, dev),
            tensor2(x0, b * n, a, dev),
            tensor2(t, b * n, 1, dev),
        );
        let value = loss.clone().into_scalar::<f32>() as f64;
        self.flow = Some(self.opt.step(flow, loss));
        *self.deploy.borrow_mut() = None;
        Ok(Metrics::from([("flow_loss".to_string(), value)]))
    }

    fn act(&self, agent: usize, obs: &[f32], noise: &[f32], legal: Option<&[bool]>) -> Result<Action> {
        let (o, a) = (self.o, self.a);
        let padded = padded_agent_obs(&self.spec, agent, obs, o)?;
        ensure!(noise.len() == a, "agent {agent} noise has {} values, expected {a}", noise.len());
        let d = &self.infer_device;
        let row = self.with_deploy(|flow| {
            to_vec(euler(
                &OneAgent(flow, agent),
                tensor2(padded, 1, o, d),
                tensor2(noise.to_vec(), 1, a, d),
                self.cfg.flow_steps,
            ))
        });
        output_to_action(&self.spec, agent, &row, legal)
    }

    fn act_all(
        &self,
        obs: &[Vec<f64>],
        legal: &[Option<Vec<bool>>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Action>> {
        let (n, o, a) = (self.n, self.o, self.a);
        ensure!(obs.len() == n, "expected {n} observations, got {}", obs.len());
        let d = &self.infer_device;
        let (flat, z) = (pad_observations(obs, o), normal(rng, n * a));
        // One batch of N rows; row i depends only on o_i and z_i.
        let out = self.with_deploy(|flow| {
            to_vec(euler(flow, tensor2(flat, n, o, d), tensor2(z, n, a, d), self.cfg.flow_steps))
        });
        (0..n)
            .map(|i| {
                output_to_action(
                    &self.spec,
                    i,
                    &out[i * a..(i + 1) * a],
                    legal.get(i).and_then(|l| l.as_deref()),
                )
            })
            .collect()
    }

    fn noise_dim(&self, _agent: usize) -> usize {
        self.a
    }

    fn optimizers(&self) -> Vec<&crate::nn::Adam> {
        vec![&self.opt]
    }

    fn optimizers_mut(&mut self) -> Vec<&mut crate::nn::Adam> {
        vec![&mut self.opt]
    }

    fn save(&self, path: &Path) -> Result<()> {
        checkpoint::save(self.flow(), "flow-bc", &self.spec, &self.cfg, self.device_kind, path)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let fresh =
            AgentMlp::new(self.cfg.sharing, self.n, &self.cfg.net(self.o, self.a), 0, &self.train_device)?;
        self.flow = Some(checkpoint::load(fresh, "flow-bc", &self.spec, path)?);
        *self.deploy.borrow_mut() = None;
        Ok(())
    }
}

/// One agent's flow policy on the lean inference path: `steps` Euler steps of
/// [`InferenceMlp`] with the input buffer `[o_i, x, t, id]` preallocated.
pub struct DeployedFlow {
    net: InferenceMlp,
    input: Vec<f32>,
    x: Vec<f32>,
    o: usize,
    a: usize,
    steps: usize,
}

impl DeployedFlow {
    /// The integrated flow from `noise` at `obs` (zero-padded): the action before its clip
    /// to [-1, 1], or the one-hot relaxation of a discrete action.
    pub fn sample(&mut self, obs: &[f32], noise: &[f32]) -> &[f32] {
        let (o, a) = (self.o, self.a);
        self.input[..obs.len()].copy_from_slice(obs);
        self.input[obs.len()..o].fill(0.0);
        self.x.copy_from_slice(noise);
        let dt = 1.0 / self.steps as f32;
        for k in 0..self.steps {
            self.input[o..o + a].copy_from_slice(&self.x);
            self.input[o + a] = k as f32 * dt;
            let v = self.net.forward(&self.input);
            for (x, v) in self.x.iter_mut().zip(v) {
                *x += v * dt;
            }
        }
        &self.x
    }
}
