//! MACQL (appendix F): conservative Q-learning for continuous multi-agent control. CQL(H)
//! (Kumar et al., 2020; the official `CQL` code, built on SAC) with per-agent
//! tanh-Gaussian actors and the twin individual critics of MATD3+BC mixed by the mean,
//! `Q_tot,k(o, a) = mean_i Q_k,i(o_i, a_i)`; the conservative penalty is taken on the
//! mixed value (appendix F: "we employ the mixer for Q-value networks").
//!
//! One [`MaCql::update`]:
//! 1. **critic**: `y = mean_i r_i + γ (1 − d) min_k Q̄_tot,k(o', ã')` with `ã' ~ π(·|o')`
//!    (CQL's default backup has no entropy term), and
//!    `Σ_k mean (Q_tot,k(o, a) − y)² + α_cql Σ_k (E_o[T log Σ_j exp((Q_tot,k(o, a^j) − log ρ(a^j)) / T)] − E Q_tot,k(o, a))`
//!    over `S` joint actions `a^j` per state from each of U(−1, 1), π(·|o) and π(·|o'),
//!    all scored at `o`, `ρ` the density each was drawn from ([`cql_penalty`]; CQL's
//!    importance-sampled `min_q_version = 3`; `cql_importance_sampling = false` is its
//!    `min_q_version = 2`: no `log ρ`, and `Q_tot,k(o, a)` itself among the terms);
//! 2. **actor** (SAC): `E[α Σ_i log π_i(ã_i|o_i) − min_k Q_tot,k(o, ã)]`, `ã ~ π(·|o)`,
//!    and the **temperature** `log α` by SAC's `−log α · E[Σ_i log π_i + H̄]` with the
//!    target entropy `H̄ = −Σ_i dim A_i` (every agent has one action width: [`MaCql::new`]
//!    refuses others);
//! 3. Polyak (τ = 0.005) of the target critics, every update (appendix F).
//!
//! Beside the losses it logs where the critics settle: `td_bias`, the mean residual
//! `Q_tot(o, a) − y` at the data's actions, and `cql_policy_share`, the share of the
//! penalty's logsumexp on the policy's samples ([`cql_policy_share`]).
//!
//! Choices where the paper is silent: the joint samples' density is the product of the
//! agents' (their log densities add up), as the joint action is what `Q_tot` scores; the
//! critics carry LayerNorm and the discount is 0.995, as for every method here; the policy
//! samples of the penalty are detached (only the critics' optimizer steps on it, as in
//! CQL's code); CQL's 40K-step BC warm start of the actor is left out.
use super::nets::{
    AgentMlp, Sharing, TanhGaussian, TwinCritic, check_batch, logsumexp, normal, tensor2, to_vec, uniform,
};
use super::tanh_policy::TanhPolicy;
use super::{Algorithm, Metrics, checkpoint, matd3bc::td3_targets};
use crate::data::batch::Batch;
use crate::env::{Action, EnvSpec};
use crate::nn::{Adam, AdamSettings, DeviceKind, Matmul, MlpConfig, polyak_update};
use crate::seeds::{Net, net_init};
use anyhow::{Result, ensure};
use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// MACQL's hyperparameters; defaults are appendix F's, CQL's and SAC's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MaCqlConfig {
    /// Actor and critic MLPs (appendix F: [512, 512, 512, 512]).
    pub hidden: Vec<usize>,
    /// LayerNorm in the actor's hidden layers (off: FQL's default, as in MAC-Flow).
    pub actor_layer_norm: bool,
    /// LayerNorm in every critic's hidden layers (on: appendix G.4, for every method here).
    pub critic_layer_norm: bool,
    /// Every network's Adam, and the temperature's.
    pub adam: AdamSettings,
    /// Discount γ of the TD target (appendix G.4: 0.995).
    pub discount: f64,
    /// Polyak rate of the target critics (appendix F: 0.005, every update).
    pub tau: f64,
    /// α_cql, the weight of the conservative penalty (appendix F: 3.0).
    pub cql_alpha: f64,
    /// Sampled joint actions per state and per source (appendix F: 10).
    pub cql_samples: usize,
    /// The logsumexp's temperature T (CQL's `temp`, 1).
    pub cql_temperature: f64,
    /// Subtract each sampled action's log density `log ρ` inside the logsumexp (CQL's
    /// importance-sampled `min_q_version = 3`, the default); false takes the samples' raw
    /// values with the data action's among them (`min_q_version = 2`).
    pub cql_importance_sampling: bool,
    /// SAC's initial temperature α of the entropy term.
    pub init_temperature: f64,
    /// Tune α toward the target entropy `−Σ_i dim A_i` (SAC's and CQL's default); false
    /// keeps `init_temperature`.
    pub auto_temperature: bool,
    /// Std of the Gaussian noise added to the deterministic action `tanh(mean)` when it
    /// acts online (0: offline evaluation acts with the mean).
    pub exploration_noise: f64,
    /// Matrix products of the Dense layers in training (`f32`, or `bf16` on the CPU's bf16 engine).
    pub matmul: Matmul,
    /// The critics' products, if they differ from `matmul`.
    pub critic_matmul: Option<Matmul>,
    /// One network shared by all agents with a one-hot agent id (the default, as the reference
    /// implementations), or one network per agent.
    pub sharing: Sharing,
}

impl Default for MaCqlConfig {
    fn default() -> Self {
        MaCqlConfig {
            hidden: vec![512, 512, 512, 512],
            actor_layer_norm: false,
            critic_layer_norm: true,
            adam: AdamSettings::default(),
            discount: 0.995,
            tau: 0.005,
            cql_alpha: 3.0,
            cql_samples: 10,
            cql_temperature: 1.0,
            cql_importance_sampling: true,
            init_temperature: 1.0,
            auto_temperature: true,
            exploration_noise: 0.0,
            matmul: Matmul::F32,
            critic_matmul: None,
            sharing: Sharing::Shared,
        }
    }
}

impl MaCqlConfig {
    pub fn critic_matmul(&self) -> Matmul {
        self.critic_matmul.unwrap_or(self.matmul)
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            !self.hidden.is_empty() && self.hidden.iter().all(|&h| h > 0),
            "hidden sizes must be positive"
        );
        ensure!((0.0..=1.0).contains(&self.discount), "discount must be in [0, 1], got {}", self.discount);
        ensure!((0.0..=1.0).contains(&self.tau), "tau must be in [0, 1], got {}", self.tau);
        ensure!(self.cql_alpha >= 0.0 && self.cql_alpha.is_finite(), "cql_alpha must be finite and >= 0");
        ensure!(self.cql_samples >= 1, "cql_samples must be at least 1");
        ensure!(self.cql_temperature > 0.0, "cql_temperature must be positive");
        ensure!(self.init_temperature > 0.0, "init_temperature must be positive");
        ensure!(self.exploration_noise >= 0.0, "exploration_noise must be >= 0");
        Ok(())
    }
}

/// CQL's penalty on one critic: `mean_b [T log Σ_j exp(q_bj / T)] − mean_b q_data,b`, for
/// `q` `[B, J]` the sampled actions' values already less their log densities and `q_data`
/// `[B, 1]` the data's. It is zero-gradient-free in both: lowering the sampled actions'
/// values (where they are large) and raising the data's.
pub fn cql_penalty(q: Tensor<2>, q_data: Tensor<2>, temperature: f64) -> Tensor<1> {
    (logsumexp(q / temperature) * temperature).mean() - q_data.mean()
}

/// The share of [`cql_penalty`]'s logsumexp that falls on the policy's samples: the mean
/// over states of the softmax weight of `q`'s (`[B, J]`) columns `policy`. The penalty
/// lowers each sampled action's value in proportion to its weight, so near 0 it pushes
/// only on the uniform actions, mostly far from the data.
pub fn cql_policy_share(q: Tensor<2>, policy: std::ops::Range<usize>, temperature: f64) -> f64 {
    let b = q.dims()[0];
    let w = burn::tensor::activation::softmax(q / temperature, 1);
    w.slice([0..b, policy]).sum_dim(1).mean().into_scalar::<f32>() as f64
}

/// `log α` of SAC's entropy term, a module so that it is checkpointed and stepped by Adam.
#[derive(Module, Debug)]
pub struct Temperature {
    pub log_alpha: Param<Tensor<1>>,
}

impl Temperature {
    fn new(alpha: f64, device: &Device) -> Self {
        Temperature { log_alpha: Param::from_data(TensorData::new(vec![alpha.ln() as f32], [1]), device) }
    }

    pub fn alpha(&self) -> f64 {
        (self.log_alpha.val().into_scalar::<f32>() as f64).exp()
    }
}

/// Every network of MACQL: the checkpoint.
#[derive(Module, Debug)]
pub struct MaCqlNets {
    /// `[mean | log std]` of each agent's tanh-Gaussian.
    pub actor: AgentMlp,
    pub critic: TwinCritic,
    pub target_critic: TwinCritic,
    pub temperature: Temperature,
}

fn build_nets(
    cfg: &MaCqlConfig,
    n: usize,
    o: usize,
    a: usize,
    seed: u64,
    device: &Device,
) -> Result<MaCqlNets> {
    let actor_net = MlpConfig::new(o, &cfg.hidden, 2 * a, cfg.actor_layer_norm).with_matmul(cfg.matmul);
    let critic_net =
        MlpConfig::new(o + a, &cfg.hidden, 1, cfg.critic_layer_norm).with_matmul(cfg.critic_matmul());
    let critic = |s: u64| TwinCritic::new(cfg.sharing, n, &critic_net, s, device);
    Ok(MaCqlNets {
        actor: AgentMlp::new(cfg.sharing, n, &actor_net, seed, device)?,
        critic: critic(net_init(seed, Net::Critic))?,
        target_critic: critic(net_init(seed, Net::Critic))?,
        temperature: Temperature::new(cfg.init_temperature, device),
    })
}

pub struct MaCql {
    cfg: MaCqlConfig,
    spec: EnvSpec,
    n: usize,
    o: usize,
    a: usize,
    device_kind: DeviceKind,
    train_device: Device,
    infer_device: Device,
    nets: Option<MaCqlNets>,
    critic_opt: Adam,
    actor_opt: Adam,
    temperature_opt: Adam,
    policy: TanhPolicy,
}

impl MaCql {
    pub fn new(spec: &EnvSpec, cfg: MaCqlConfig, device_kind: DeviceKind, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let policy = TanhPolicy::new(spec, "MACQL", cfg.exploration_noise, device_kind.device())?;
        let (n, o, a) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        // The joint log densities (entropy term, target entropy −N·A, the penalty's
        // importance weights) run over the padded width: exact only where no agent is padded.
        ensure!(
            spec.agents.iter().all(|ag| ag.action.width() == a),
            "MACQL needs every agent's action of one width; {} has widths {:?}",
            spec.id,
            spec.agents.iter().map(|ag| ag.action.width()).collect::<Vec<_>>()
        );
        let train_device = device_kind.autodiff_device();
        let nets = build_nets(&cfg, n, o, a, seed, &train_device)?;
        Ok(MaCql {
            critic_opt: Adam::new(&cfg.adam),
            actor_opt: Adam::new(&cfg.adam),
            temperature_opt: Adam::new(&cfg.adam),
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

    pub fn config(&self) -> &MaCqlConfig {
        &self.cfg
    }

    fn nets(&self) -> &MaCqlNets {
        self.nets.as_ref().expect("networks present outside update")
    }

    /// `Q_tot(o, a)`, the mean of the two heads' mixed values, for joint observations
    /// `obs` (`[rows, N, O]`, padded) and joint actions `actions` (`[rows, N, A]` in the
    /// actors' `[-1, 1]` units): `[rows]`.
    pub fn q_tot(&self, obs: &[f32], actions: &[f32]) -> Vec<f32> {
        let rows = obs.len() / self.o;
        let d = &self.infer_device;
        let critic = self.nets().critic.valid();
        let heads = Self::mixed(
            &critic,
            tensor2(obs.to_vec(), rows, self.o, d),
            tensor2(actions.to_vec(), rows, self.a, d),
            self.n,
        );
        to_vec(heads.into_iter().reduce(|x, z| x + z).expect("twin") / 2.0)
    }

    /// The mixed values `mean_i Q_k,i` of each head for `rows` joint actions `[rows · N, A]`
    /// at observations `obs` `[rows · N, O]`: `[rows, 1]` per head.
    fn mixed(critic: &TwinCritic, obs: Tensor<2>, actions: Tensor<2>, n: usize) -> Vec<Tensor<2>> {
        let rows = obs.dims()[0] / n;
        critic
            .forward_each(Tensor::cat(vec![obs, actions], 1))
            .into_iter()
            .map(|q| q.reshape([rows, n]).mean_dim(1))
            .collect()
    }
}

impl Algorithm for MaCql {
    fn name(&self) -> &str {
        "macql"
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn update(&mut self, batch: &Batch, rng: &mut ChaCha8Rng) -> Result<Metrics> {
        let (n, o, a, b) = (self.n, self.o, self.a, batch.size);
        check_batch(batch, n, o, a, false, &self.spec.id)?;
        let cfg = self.cfg.clone();
        let (dev, d) = (self.train_device.clone(), self.infer_device.clone());
        let (s, bn) = (cfg.cql_samples, b * n);
        let mut nets = self.nets.take().expect("networks present");
        let mut m = Metrics::new();
        let alpha = nets.temperature.alpha();

        // 1. Critic. The next action and the penalty's policy samples come from an
        // inference copy of the actor: no gradient reaches it from the critic's loss.
        let actor = nets.actor.valid();
        let next_obs = tensor2(batch.next_obs.clone(), bn, o, &d);
        let next_pi = TanhGaussian::new(actor.forward(next_obs.clone()), a);
        let (next_a, _) = next_pi.rsample(tensor2(normal(rng, bn * a), bn, a, &d));
        let q_next: Vec<Vec<f32>> = nets
            .target_critic
            .valid()
            .forward_each(Tensor::cat(vec![next_obs, next_a], 1))
            .into_iter()
            .map(to_vec)
            .collect();
        let y = tensor2(
            td3_targets(&batch.rewards, &batch.terminal, &q_next, n, cfg.discount as f32),
            b,
            1,
            &dev,
        );

        // S joint samples per state from each source: rows ordered (source, sample, b, i).
        let obs_inf = tensor2(batch.obs.clone(), bn, o, &d);
        let pi = TanhGaussian::new(actor.forward(obs_inf), a);
        let mut sampled = Vec::with_capacity(3 * s);
        let mut log_density = Vec::with_capacity(3 * s);
        // U(−1, 1)^A per agent: density 2^−A each, 2^−NA jointly.
        let uniform_log_density = -((n * a) as f32) * std::f32::consts::LN_2;
        for _ in 0..s {
            let u: Vec<f32> = uniform(rng, bn * a).into_iter().map(|x| 2.0 * x - 1.0).collect();
            sampled.push(tensor2(u, bn, a, &d));
            log_density.push(Tensor::<2>::full([b, 1], uniform_log_density, &d));
        }
        for dist in [&pi, &next_pi] {
            for _ in 0..s {
                let (act, logp) = dist.rsample(tensor2(normal(rng, bn * a), bn, a, &d));
                sampled.push(act);
                log_density.push(logp.reshape([b, n]).sum_dim(1));
            }
        }
        let sampled = Tensor::cat(sampled, 0);
        let log_density = Tensor::cat(log_density, 1); // [B, 3S]
        let all_obs = tensor2(batch.obs.repeat(3 * s), 3 * s * bn, o, &dev);
        let q_sampled = Self::mixed(&nets.critic, all_obs, Tensor::from_data(sampled.into_data(), &dev), n);

        let data_actions = self.policy.action_box().normalize(&batch.actions);
        let obs = || tensor2(batch.obs.clone(), bn, o, &dev);
        let q_data = Self::mixed(&nets.critic, obs(), tensor2(data_actions.clone(), bn, a, &dev), n);
        m.insert(
            "q_mean".into(),
            to_vec(q_data[0].clone()).iter().map(|&q| q as f64).sum::<f64>() / b as f64,
        );
        let log_density = Tensor::<2>::from_data(log_density.into_data(), &dev);
        let mut td = Vec::new();
        let mut penalty = Vec::new();
        let (mut td_bias, mut policy_share) = (0.0, 0.0);
        for (q_s, q_d) in q_sampled.into_iter().zip(q_data) {
            // [3S · B, 1] → [B, 3S]: column j holds sample j of every state.
            let q_s = q_s.reshape([3 * s, b]).transpose();
            let q_s = if cfg.cql_importance_sampling {
                q_s - log_density.clone()
            } else {
                Tensor::cat(vec![q_s, q_d.clone()], 1)
            };
            policy_share += cql_policy_share(q_s.clone(), s..3 * s, cfg.cql_temperature) / 2.0;
            penalty.push(cql_penalty(q_s, q_d.clone(), cfg.cql_temperature));
            let residual = q_d - y.clone();
            td_bias += residual.clone().mean().into_scalar::<f32>() as f64 / 2.0;
            td.push(residual.square().mean());
        }
        let sum = |v: Vec<Tensor<1>>| v.into_iter().reduce(|x, z| x + z).expect("twin");
        let (td, penalty) = (sum(td), sum(penalty));
        // Where the critic settles: the penalty's gradient raises each data value by
        // α_cql/2 over its TD target unless the policy samples, which sit near the data,
        // carry the logsumexp's weight and lower it there too.
        m.insert("td_bias".into(), td_bias);
        m.insert("cql_policy_share".into(), policy_share);
        m.insert("td_loss".into(), td.clone().into_scalar::<f32>() as f64);
        m.insert("cql_penalty".into(), penalty.clone().into_scalar::<f32>() as f64);
        let critic_loss = td + penalty * cfg.cql_alpha;
        m.insert("critic_loss".into(), critic_loss.clone().into_scalar::<f32>() as f64);
        nets.critic = self.critic_opt.step(nets.critic, critic_loss);

        // 2. Actor (SAC) against frozen critics, then the temperature.
        let pi = TanhGaussian::new(nets.actor.forward(obs()), a);
        let (act, logp) = pi.rsample(tensor2(normal(rng, bn * a), bn, a, &dev));
        let joint_logp = logp.reshape([b, n]).sum_dim(1);
        let q_pi = Self::mixed(&nets.critic.clone().no_grad(), obs(), act, n)
            .into_iter()
            .reduce(|x, z| x.min_pair(z))
            .expect("twin");
        let actor_loss = (joint_logp.clone() * alpha - q_pi.clone()).mean();
        m.insert("actor_loss".into(), actor_loss.clone().into_scalar::<f32>() as f64);
        m.insert("q_policy".into(), q_pi.mean().into_scalar::<f32>() as f64);
        let entropy = -(joint_logp.clone().mean().into_scalar::<f32>() as f64);
        m.insert("entropy".into(), entropy);
        nets.actor = self.actor_opt.step(nets.actor, actor_loss);
        self.policy.invalidate();
        if cfg.auto_temperature {
            let target_entropy = -((n * a) as f64);
            let gap = (-entropy + target_entropy) as f32;
            let loss = (nets.temperature.log_alpha.val() * -gap).mean();
            nets.temperature = self.temperature_opt.step(nets.temperature, loss);
        }
        m.insert("alpha".into(), nets.temperature.alpha());

        // 3. Targets.
        nets.target_critic = polyak_update(nets.target_critic, &nets.critic, cfg.tau)?;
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
        vec![&self.critic_opt, &self.actor_opt, &self.temperature_opt]
    }

    fn optimizers_mut(&mut self) -> Vec<&mut Adam> {
        vec![&mut self.critic_opt, &mut self.actor_opt, &mut self.temperature_opt]
    }

    fn save(&self, path: &Path) -> Result<()> {
        checkpoint::save(self.nets(), "macql", &self.spec, &self.cfg, self.device_kind, path)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let fresh = build_nets(&self.cfg, self.n, self.o, self.a, 0, &self.train_device)?;
        self.nets = Some(checkpoint::load(fresh, "macql", &self.spec, path)?);
        self.policy.invalidate();
        Ok(())
    }
}
