//! OMIGA (appendix F; Wang et al., 2023, "Offline Multi-Agent RL with Implicit
//! Global-to-Local Value Regularization", the authors' `OMIGA.py`): per-agent `Q_i` and
//! `V_i` on each agent's own observation, a state-dependent mixer with non-negative
//! weights `w_i(s)` and bias `b(s)` ([`MixNet`]) giving `Q_tot = Σ_i w_i Q_i + b` and
//! `V_tot = Σ_i w_i V_i + b`, all trained in-sample: no action outside the dataset is
//! ever evaluated.
//!
//! One [`Omiga::update`], as the authors' `train` step (policy, then Q, then V):
//! * `z_i = clip(w̄_i(s) (Q̄_i(o_i, a_i) − V_i(o_i)) / α, −10, 10)` with the target
//!   critics (the minimum of the twin heads) and target mixer, `a` the data's actions;
//! * **actor** (weighted BC): `−E[min(exp z_i, 100) log π_i(a_i | o_i)]` (exp z detached);
//! * **Q and mixer**: `Σ_k E (Σ_i w_i(s) Q_k,i(o_i, a_i) + b(s) − y)²` with the in-sample
//!   target `y = mean_i r_i + γ (1 − d) V̄_tot(s')`, `V̄_tot(s') = Σ_i w̄_i(s') V̄_i(o'_i) + b̄(s')`;
//! * **V**: `E[exp(z_i − z_max) + exp(−z_max) w̄_i V_i / α]`, `z_max = max(max z, −1)`
//!   (detached): the implicit global-to-local regularization, whose minimizer is the
//!   in-sample soft maximum `E[exp(w̄_i (Q̄_i − V_i) / α)] = 1`;
//! * gradient norms clipped at 1.0, then Polyak (τ = 0.005) of the target Q, mixer and V.
//!
//! Choices: twin Q heads (appendix F; the authors' code has one), the minimum of the
//! target heads in `z`; the mixer sees the joint observation (the datasets here store no
//! other state); the reward is the mean over agents (the team reward of MA-MuJoCo); the
//! discount is 0.995 and the critics carry LayerNorm, as for every method here.
use super::nets::{
    AgentMlp, MixNet, MixedCritic, Sharing, TanhGaussian, TwinCritic, check_batch, ensemble_min, joint_obs,
    mix, tensor2, to_vec,
};
use super::tanh_policy::TanhPolicy;
use super::{Algorithm, Metrics, checkpoint};
use crate::data::batch::Batch;
use crate::env::{Action, EnvSpec};
use crate::nn::{Adam, AdamSettings, DeviceKind, Matmul, MlpConfig, polyak_update};
use crate::seeds::{Net, net_init};
use anyhow::{Result, ensure};
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// OMIGA's hyperparameters; defaults are appendix F's and the authors'.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OmigaConfig {
    /// Actor, Q and V MLPs (appendix F: [512, 512, 512, 512]).
    pub hidden: Vec<usize>,
    /// The mixer's hidden layer (appendix F: 128).
    pub mixer_hidden: Vec<usize>,
    /// LayerNorm in the actor's hidden layers (off: FQL's default, as in MAC-Flow).
    pub actor_layer_norm: bool,
    /// LayerNorm in every critic's hidden layers (on: appendix G.4, for every method here).
    pub critic_layer_norm: bool,
    /// Every network's Adam (appendix G.4: lr 3e-4, ε 1e-5).
    pub adam: AdamSettings,
    /// Discount γ of the TD target (appendix G.4: 0.995).
    pub discount: f64,
    /// Polyak rate of the target Q, mixer and V (0.005).
    pub tau: f64,
    /// α, the regularization's temperature (appendix F and the authors': 10).
    pub alpha: f64,
    /// The largest weight `exp z` of a data action in the actor's loss (appendix F: 100).
    pub max_weight: f64,
    /// Gradient-norm clip of every network (appendix F: 1.0); `null` for none.
    pub grad_clip: Option<f64>,
    /// Std of the noise added to `tanh(mean)` online (0 offline).
    pub exploration_noise: f64,
    /// Matrix products of the Dense layers in training (`f32`, or `bf16` on the CPU's bf16 engine).
    pub matmul: Matmul,
    /// The critics' products, if they differ from `matmul`.
    pub critic_matmul: Option<Matmul>,
    /// One network shared by all agents with a one-hot agent id (the default, as the reference
    /// implementations), or one network per agent.
    pub sharing: Sharing,
}

impl Default for OmigaConfig {
    fn default() -> Self {
        OmigaConfig {
            hidden: vec![512, 512, 512, 512],
            mixer_hidden: vec![128],
            actor_layer_norm: false,
            critic_layer_norm: true,
            adam: AdamSettings::default(),
            discount: 0.995,
            tau: 0.005,
            alpha: 10.0,
            max_weight: 100.0,
            grad_clip: Some(1.0),
            exploration_noise: 0.0,
            matmul: Matmul::F32,
            critic_matmul: None,
            sharing: Sharing::Shared,
        }
    }
}

impl OmigaConfig {
    pub fn critic_matmul(&self) -> Matmul {
        self.critic_matmul.unwrap_or(self.matmul)
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            !self.hidden.is_empty() && self.hidden.iter().all(|&h| h > 0),
            "hidden sizes must be positive"
        );
        ensure!(self.mixer_hidden.iter().all(|&h| h > 0), "mixer_hidden sizes must be positive");
        ensure!((0.0..=1.0).contains(&self.discount), "discount must be in [0, 1], got {}", self.discount);
        ensure!((0.0..=1.0).contains(&self.tau), "tau must be in [0, 1], got {}", self.tau);
        ensure!(self.alpha > 0.0 && self.alpha.is_finite(), "alpha must be positive, got {}", self.alpha);
        ensure!(self.max_weight > 0.0, "max_weight must be positive");
        ensure!(self.grad_clip.is_none_or(|c| c > 0.0), "grad_clip must be positive");
        ensure!(self.exploration_noise >= 0.0, "exploration_noise must be >= 0");
        Ok(())
    }
}

/// `z_i = clip(w_i (q_i − v_i) / α, −10, 10)`, `[B, N]`, from `w` `[B, N]` and per-agent
/// `q`, `v` `[B · N, 1]`.
pub fn omiga_z(w: Tensor<2>, q: Tensor<2>, v: Tensor<2>, alpha: f64) -> Tensor<2> {
    let [b, n] = w.dims();
    ((q - v).reshape([b, n]) * w / alpha).clamp(-10.0, 10.0)
}

/// OMIGA's value loss `E[exp(z − z_max) + exp(−z_max) w v / α]`, `z_max = max(max z, −1)`
/// detached; `w`, `v` `[B, N]`.
pub fn omiga_value_loss(z: Tensor<2>, w: Tensor<2>, v: Tensor<2>, alpha: f64) -> Tensor<1> {
    let z_max = (z.clone().max().into_scalar::<f32>()).max(-1.0);
    ((z - z_max).exp() + w * v * ((-z_max).exp() / alpha as f32)).mean()
}

/// Every network of OMIGA: the checkpoint.
#[derive(Module, Debug)]
pub struct OmigaNets {
    /// `[mean | log std]` of each agent's tanh-Gaussian.
    pub actor: AgentMlp,
    pub critic: MixedCritic,
    /// `V_i(o_i)`.
    pub value: AgentMlp,
    pub target_critic: MixedCritic,
    pub target_value: AgentMlp,
}

fn build_nets(
    cfg: &OmigaConfig,
    n: usize,
    o: usize,
    a: usize,
    seed: u64,
    device: &Device,
) -> Result<OmigaNets> {
    let actor = MlpConfig::new(o, &cfg.hidden, 2 * a, cfg.actor_layer_norm).with_matmul(cfg.matmul);
    let q = MlpConfig::new(o + a, &cfg.hidden, 1, cfg.critic_layer_norm).with_matmul(cfg.critic_matmul());
    let v = MlpConfig::new(o, &cfg.hidden, 1, cfg.critic_layer_norm).with_matmul(cfg.critic_matmul());
    let critic = |s: u64| -> Result<MixedCritic> {
        Ok(MixedCritic {
            critic: TwinCritic::new(cfg.sharing, n, &q, s, device)?,
            mixer: MixNet::new(n, o, &cfg.mixer_hidden, s + 10, device)?,
        })
    };
    Ok(OmigaNets {
        actor: AgentMlp::new(cfg.sharing, n, &actor, seed, device)?,
        critic: critic(net_init(seed, Net::Critic))?,
        value: AgentMlp::new(cfg.sharing, n, &v, net_init(seed, Net::Value), device)?,
        target_critic: critic(net_init(seed, Net::Critic))?,
        target_value: AgentMlp::new(cfg.sharing, n, &v, net_init(seed, Net::Value), device)?,
    })
}

pub struct Omiga {
    cfg: OmigaConfig,
    spec: EnvSpec,
    n: usize,
    o: usize,
    a: usize,
    device_kind: DeviceKind,
    train_device: Device,
    infer_device: Device,
    nets: Option<OmigaNets>,
    actor_opt: Adam,
    critic_opt: Adam,
    value_opt: Adam,
    policy: TanhPolicy,
}

impl Omiga {
    pub fn new(spec: &EnvSpec, cfg: OmigaConfig, device_kind: DeviceKind, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let policy = TanhPolicy::new(spec, "OMIGA", cfg.exploration_noise, device_kind.device())?;
        let (n, o, a) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        let train_device = device_kind.autodiff_device();
        let nets = build_nets(&cfg, n, o, a, seed, &train_device)?;
        Ok(Omiga {
            actor_opt: Adam::new(&cfg.adam),
            critic_opt: Adam::new(&cfg.adam),
            value_opt: Adam::new(&cfg.adam),
            cfg,
            spec: spec.clone(),
            n,
            o,
            a,
            device_kind,
            train_device,
            infer_device: device_kind.device(),
            nets: Some(nets),
            policy,
        })
    }

    pub fn config(&self) -> &OmigaConfig {
        &self.cfg
    }

    fn nets(&self) -> &OmigaNets {
        self.nets.as_ref().expect("networks present outside update")
    }
}

impl Algorithm for Omiga {
    fn name(&self) -> &str {
        "omiga"
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn update(&mut self, batch: &Batch, _rng: &mut ChaCha8Rng) -> Result<Metrics> {
        let (n, o, a, b) = (self.n, self.o, self.a, batch.size);
        check_batch(batch, n, o, a, false, &self.spec.id)?;
        let cfg = self.cfg.clone();
        let (dev, d) = (self.train_device.clone(), self.infer_device.clone());
        let bn = b * n;
        let mut nets = self.nets.take().expect("networks present");
        let mut m = Metrics::new();
        let obs = || tensor2(batch.obs.clone(), bn, o, &dev);
        let data_actions = self.policy.action_box().normalize(&batch.actions);
        let obs_actions = |device: &Device| {
            Tensor::cat(
                vec![tensor2(batch.obs.clone(), bn, o, device), tensor2(data_actions.clone(), bn, a, device)],
                1,
            )
        };

        // z from the target critics and mixer at the data's actions; V keeps its gradient.
        let state_inf = joint_obs(tensor2(batch.obs.clone(), bn, o, &d), n);
        let target = nets.target_critic.valid();
        let (q_heads, (w_target, _)) = target.forward(obs_actions(&d), state_inf);
        let q_target = Tensor::<2>::from_data(ensemble_min(q_heads).into_data(), &dev);
        let w_target = Tensor::<2>::from_data(w_target.into_data(), &dev);
        let v = nets.value.forward(obs());
        let z = omiga_z(w_target.clone(), q_target, v.clone(), cfg.alpha);

        // Actor: BC weighted by exp z (detached, clipped).
        let weight = z.clone().detach().exp().clamp_max(cfg.max_weight as f32);
        m.insert("weight_mean".into(), weight.clone().mean().into_scalar::<f32>() as f64);
        let logp = TanhGaussian::new(nets.actor.forward(obs()), a).log_prob(&data_actions).reshape([b, n]);
        let actor_loss = (weight * logp).mean().neg();
        m.insert("actor_loss".into(), actor_loss.clone().into_scalar::<f32>() as f64);
        nets.actor = self.actor_opt.step_clipped(nets.actor, actor_loss, cfg.grad_clip);
        self.policy.invalidate();

        // Q and mixer toward the in-sample target r + γ V̄_tot(s').
        let next_obs = tensor2(batch.next_obs.clone(), bn, o, &d);
        let next_mix = target.mixer.weights(joint_obs(next_obs.clone(), n));
        let v_next = to_vec(mix(nets.target_value.valid().forward(next_obs), &next_mix));
        let y: Vec<f32> = (0..b)
            .map(|r| {
                let reward = batch.rewards[r * n..(r + 1) * n].iter().sum::<f32>() / n as f32;
                reward + cfg.discount as f32 * (1.0 - batch.terminal[r]) * v_next[r]
            })
            .collect();
        let y = tensor2(y, b, 1, &dev);
        let (q_heads, mixing) = nets.critic.forward(obs_actions(&dev), joint_obs(obs(), n));
        let q_tot: Vec<Tensor<2>> = q_heads.into_iter().map(|q| mix(q, &mixing)).collect();
        m.insert("q_mean".into(), q_tot[0].clone().mean().into_scalar::<f32>() as f64);
        let critic_loss =
            q_tot.into_iter().map(|q| (q - y.clone()).square().mean()).reduce(|x, z| x + z).expect("twin");
        m.insert("critic_loss".into(), critic_loss.clone().into_scalar::<f32>() as f64);
        nets.critic = self.critic_opt.step_clipped(nets.critic, critic_loss, cfg.grad_clip);

        // V by the implicit regularization.
        let value_loss = omiga_value_loss(z, w_target, v.clone().reshape([b, n]), cfg.alpha);
        m.insert("value_loss".into(), value_loss.clone().into_scalar::<f32>() as f64);
        m.insert("v_mean".into(), v.mean().into_scalar::<f32>() as f64);
        nets.value = self.value_opt.step_clipped(nets.value, value_loss, cfg.grad_clip);

        nets.target_critic = polyak_update(nets.target_critic, &nets.critic, cfg.tau)?;
        nets.target_value = polyak_update(nets.target_value, &nets.value, cfg.tau)?;
        self.nets = Some(nets);
        Ok(m)
    }

    fn act(&self, agent: usize, obs: &[f32], noise: &[f32], _legal: Option<&[bool]>) -> Result<Action> {
        self.policy.act(&self.nets().actor, agent, obs, noise)
    }

    fn act_all(
        &self,
        obs: &[Vec<f64>],
        _legal: &[Option<Vec<bool>>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Action>> {
        self.policy.act_all(&self.nets().actor, obs, rng)
    }

    fn noise_dim(&self, _agent: usize) -> usize {
        self.a
    }

    fn deployed_weights(&self) -> Result<super::deploy::DeployedWeights> {
        self.policy.deployed_weights(&self.nets().actor, 2 * self.a)
    }

    fn set_exploration(&mut self, on: bool) {
        self.policy.set_exploration(on);
    }

    fn optimizers(&self) -> Vec<&Adam> {
        vec![&self.actor_opt, &self.critic_opt, &self.value_opt]
    }

    fn optimizers_mut(&mut self) -> Vec<&mut Adam> {
        vec![&mut self.actor_opt, &mut self.critic_opt, &mut self.value_opt]
    }

    fn save(&self, path: &Path) -> Result<()> {
        checkpoint::save(self.nets(), "omiga", &self.spec, &self.cfg, self.device_kind, path)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let fresh = build_nets(&self.cfg, self.n, self.o, self.a, 0, &self.train_device)?;
        self.nets = Some(checkpoint::load(fresh, "omiga", &self.spec, path)?);
        self.policy.invalidate();
        Ok(())
    }
}
