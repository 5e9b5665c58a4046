//! MATD3+BC (appendix F, "MATD3BC"): TD3+BC (Fujimoto & Gu, 2021; the official
//! `TD3_BC` code) with per-agent deterministic actors `μ_i(o_i) = tanh(f_i(o_i))` and the
//! individual twin critics of MAC-Flow mixed by the mean, `Q_tot = mean_i Q_i(o_i, a_i)`
//! (appendix F: "we employ the mixer for Q-value networks"). With `bc_weight = 0` and
//! `exploration_noise > 0` it is plain MATD3 (`matd3`), the learner that trains behaviour
//! policies online from scratch.
//!
//! One [`Matd3Bc::update`] runs TD3's `train` step:
//! 1. **critic**: `y = mean_i r_i + γ (1 − d) min_k mean_i Q̄_k(o'_i, ã'_i)` with the
//!    target actor's smoothed next action `ã' = clip(μ̄(o') + clip(σ ε, −c, c), −1, 1)`
//!    (σ 0.2, c 0.5), and `Σ_k mean (Q_tot,k(o, a) − y)²`;
//! 2. every `policy_delay` (2) updates, **actor**:
//!    `−λ mean Q_tot,1(o, μ(o)) + bc_weight · mean ‖μ(o) − a‖²`, `λ = α / mean|Q_tot,1|`
//!    (stop-gradient, α = 2.5), then Polyak (τ = 0.005) of the target actor and critics.
//!
//! Choices where the paper is silent:
//! * Clipped double Q is taken on the *mixed* value: the minimum over the two heads of
//!   each head's `Q_tot`, since the TD (as in MAC-Flow) is on the mixed value; TD3's actor
//!   uses head 1. (MAC-Flow itself averages the heads; "clipped double Q-learning" is
//!   appendix F's wording for this baseline.)
//! * The BC term is TD3+BC's `F.mse_loss`: a mean over rows, agents and action dimensions.
//! * Discount 0.995 (appendix G.4's table, shared by every method) rather than TD3's 0.99;
//!   critics carry LayerNorm as MAC-Flow's do, actors none; no state normalization.
//! * λ also scales the `bc_weight = 0` actor loss: a positive stop-gradient factor that
//!   Adam mostly cancels.
use super::nets::{
    ActionBox, AgentMlp, Sharing, TwinCritic, check_batch, normal, pad_observations, padded_agent_obs,
    tensor2, to_vec,
};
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
use std::cell::RefCell;
use std::path::Path;

/// MATD3+BC's hyperparameters; defaults are appendix F's and TD3's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Matd3BcConfig {
    /// Hidden sizes of every MLP (appendix F: [512, 512, 512, 512]).
    pub hidden: Vec<usize>,
    /// LayerNorm in the actor's hidden layers (off: FQL's default, as in MAC-Flow).
    pub actor_layer_norm: bool,
    /// LayerNorm in every critic's hidden layers (on: appendix G.4, for every method here).
    pub critic_layer_norm: bool,
    /// Every network's Adam (appendix G.4: lr 3e-4, ε 1e-5).
    pub adam: AdamSettings,
    /// Discount γ of the TD target (appendix G.4: 0.995).
    pub discount: f64,
    /// Polyak rate of the target actor and critics (appendix F: 0.005).
    pub tau: f64,
    /// TD3+BC's α: the Q term is scaled by `α / mean|Q|`.
    pub alpha: f64,
    /// Weight of `mean ‖μ(o) − a‖²`; 0 gives MATD3.
    pub bc_weight: f64,
    /// Target policy smoothing: std σ and clip c of the noise on the target action.
    pub policy_noise: f64,
    /// The clip c of that noise (0.5).
    pub noise_clip: f64,
    /// The actor and the targets update every `policy_delay` critic updates.
    pub policy_delay: u64,
    /// Std of the Gaussian noise `act` adds to the deterministic action (online
    /// exploration as a behaviour policy; 0 offline).
    pub exploration_noise: f64,
    /// Matrix products of the Dense layers in training: `f32`, or `bf16` on the CPU's bf16
    /// engine, AMX or AVX-512 BF16 (f32 accumulation and f32 weights; f32 where it has
    /// neither).
    pub matmul: Matmul,
    /// The critics' products, if they differ from `matmul` (e.g. `f32` critics with `bf16`
    /// policies).
    pub critic_matmul: Option<Matmul>,
    /// One network shared by all agents with a one-hot agent id (the default, as the reference
    /// implementations), or one network per agent.
    pub sharing: Sharing,
}

impl Default for Matd3BcConfig {
    fn default() -> Self {
        Matd3BcConfig {
            hidden: vec![512, 512, 512, 512],
            actor_layer_norm: false,
            critic_layer_norm: true,
            adam: AdamSettings::default(),
            discount: 0.995,
            tau: 0.005,
            alpha: 2.5,
            bc_weight: 1.0,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            exploration_noise: 0.0,
            matmul: Matmul::F32,
            critic_matmul: None,
            sharing: Sharing::Shared,
        }
    }
}

impl Matd3BcConfig {
    /// MATD3: no BC term, Gaussian exploration noise 0.1 (TD3's `expl_noise`).
    pub fn matd3() -> Self {
        Matd3BcConfig { bc_weight: 0.0, exploration_noise: 0.1, ..Self::default() }
    }

    /// The critics' matrix products.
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
        for (name, v) in [
            ("alpha", self.alpha),
            ("bc_weight", self.bc_weight),
            ("policy_noise", self.policy_noise),
            ("noise_clip", self.noise_clip),
            ("exploration_noise", self.exploration_noise),
        ] {
            ensure!(v >= 0.0 && v.is_finite(), "{name} must be finite and >= 0, got {v}");
        }
        ensure!(self.policy_delay >= 1, "policy_delay must be at least 1");
        Ok(())
    }
}

/// TD3's target policy smoothing: `clip(a + clip(σ ε, −c, c), −1, 1)` per entry.
pub fn smooth_target_actions(actions: &[f32], eps: &[f32], sigma: f32, clip: f32) -> Vec<f32> {
    actions.iter().zip(eps).map(|(&a, &e)| (a + (sigma * e).clamp(-clip, clip)).clamp(-1.0, 1.0)).collect()
}

/// Clipped double-Q targets on the mean mixer: `y_b = mean_i r_bi + γ (1 − d_b) min_k
/// mean_i q_k[b n + i]`, where `q_next[k]` holds head k's per-agent target values `[B * N]`.
pub fn td3_targets(
    rewards: &[f32],
    terminal: &[f32],
    q_next: &[Vec<f32>],
    n: usize,
    discount: f32,
) -> Vec<f32> {
    let mean = |x: &[f32]| x.iter().sum::<f32>() / n as f32;
    (0..terminal.len())
        .map(|b| {
            let q = q_next.iter().map(|q| mean(&q[b * n..(b + 1) * n])).fold(f32::INFINITY, f32::min);
            mean(&rewards[b * n..(b + 1) * n]) + discount * (1.0 - terminal[b]) * q
        })
        .collect()
}

/// Every network of MATD3+BC: the checkpoint.
#[derive(Module, Debug)]
pub struct Matd3BcNets {
    /// `f_i(o_i)`; the action is `tanh` of it.
    pub actor: AgentMlp,
    pub critic: TwinCritic,
    pub target_actor: AgentMlp,
    pub target_critic: TwinCritic,
}

fn build_nets(
    cfg: &Matd3BcConfig,
    n: usize,
    o: usize,
    a: usize,
    seed: u64,
    device: &Device,
) -> Result<Matd3BcNets> {
    let actor = |s| {
        AgentMlp::new(
            cfg.sharing,
            n,
            &MlpConfig::new(o, &cfg.hidden, a, cfg.actor_layer_norm).with_matmul(cfg.matmul),
            s,
            device,
        )
    };
    let critic = |s: u64| -> Result<TwinCritic> {
        let net =
            MlpConfig::new(o + a, &cfg.hidden, 1, cfg.critic_layer_norm).with_matmul(cfg.critic_matmul());
        Ok(TwinCritic {
            heads: (0..2)
                .map(|k| AgentMlp::new(cfg.sharing, n, &net, s + k, device))
                .collect::<Result<_>>()?,
        })
    };
    // Targets are separate modules (own ParamIds) initialized from the same seeds, hence
    // equal to the online networks at the start, as TD3's `copy.deepcopy`.
    Ok(Matd3BcNets {
        actor: actor(seed)?,
        critic: critic(net_init(seed, Net::Critic))?,
        target_actor: actor(seed)?,
        target_critic: critic(net_init(seed, Net::Critic))?,
    })
}

pub struct Matd3Bc {
    cfg: Matd3BcConfig,
    spec: EnvSpec,
    n: usize,
    o: usize,
    a: usize,
    device_kind: DeviceKind,
    train_device: Device,
    infer_device: Device,
    nets: Option<Matd3BcNets>,
    critic_opt: Adam,
    actor_opt: Adam,
    /// Inference copy of the actor, rebuilt when first needed after an update.
    deploy: RefCell<Option<AgentMlp>>,
    updates: u64,
    /// Whether `act` adds the exploration noise ([`Algorithm::set_exploration`]).
    exploring: bool,
    /// The actors and critics work in `[-1, 1]`; this maps to and from the env's boxes.
    action_box: ActionBox,
}

impl Matd3Bc {
    pub fn new(spec: &EnvSpec, cfg: Matd3BcConfig, device_kind: DeviceKind, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let action_box = ActionBox::of(spec, "MATD3+BC")?;
        let (n, o, a) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        let train_device = device_kind.autodiff_device();
        let nets = build_nets(&cfg, n, o, a, seed, &train_device)?;
        Ok(Matd3Bc {
            critic_opt: Adam::new(&cfg.adam),
            actor_opt: Adam::new(&cfg.adam),
            cfg,
            spec: spec.clone(),
            n,
            o,
            a,
            device_kind,
            train_device,
            infer_device: device_kind.device(),
            nets: Some(nets),
            deploy: RefCell::new(None),
            updates: 0,
            exploring: true,
            action_box,
        })
    }

    pub fn config(&self) -> &Matd3BcConfig {
        &self.cfg
    }

    /// Updates so far (the actor steps on every `policy_delay`-th).
    pub fn updates(&self) -> u64 {
        self.updates
    }

    fn nets(&self) -> &Matd3BcNets {
        self.nets.as_ref().expect("networks present outside update")
    }

    /// Deterministic actions `μ_i(o_i)` for rows `[rows, O]` ordered batch-major,
    /// agent-minor (`agent = None`), or all of agent `agent`.
    fn actions(&self, obs: Vec<f32>, rows: usize, agent: Option<usize>) -> Vec<f32> {
        let mut cache = self.deploy.borrow_mut();
        let actor = cache.get_or_insert_with(|| self.nets().actor.valid());
        let x = tensor2(obs, rows, self.o, &self.infer_device);
        to_vec(
            match agent {
                Some(i) => actor.forward_agent(i, x),
                None => actor.forward(x),
            }
            .tanh(),
        )
    }

    /// The deterministic action plus `exploration_noise · noise`, clipped, cut to the
    /// agent's own width.
    fn explore(&self, agent: usize, mu: &[f32], noise: &[f32]) -> Action {
        let dim = self.spec.agents[agent].action.width();
        let s = if self.exploring { self.cfg.exploration_noise as f32 } else { 0.0 };
        Action::Continuous(
            mu[..dim]
                .iter()
                .zip(noise)
                .enumerate()
                .map(|(j, (&m, &z))| {
                    self.action_box.to_env(agent, self.a, j, (m + s * z).clamp(-1.0, 1.0)) as f64
                })
                .collect(),
        )
    }
}

impl Algorithm for Matd3Bc {
    fn name(&self) -> &str {
        "matd3bc"
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn update(&mut self, batch: &Batch, rng: &mut ChaCha8Rng) -> Result<Metrics> {
        let (n, o, a, b) = (self.n, self.o, self.a, batch.size);
        check_batch(batch, n, o, a, false, &self.spec.id)?;
        let cfg = self.cfg.clone();
        let (dev, d) = (self.train_device.clone(), self.infer_device.clone());
        let obs = || tensor2(batch.obs.clone(), b * n, o, &dev);
        let mut nets = self.nets.take().expect("networks present");
        let mut m = Metrics::new();

        // 1. Critic: clipped double-Q TD target from the smoothed target-actor action.
        let next_obs = tensor2(batch.next_obs.clone(), b * n, o, &d);
        let next_mu = to_vec(nets.target_actor.valid().forward(next_obs.clone()).tanh());
        let eps = normal(rng, b * n * a);
        let next_a = smooth_target_actions(&next_mu, &eps, cfg.policy_noise as f32, cfg.noise_clip as f32);
        let q_next: Vec<Vec<f32>> = nets
            .target_critic
            .valid()
            .forward_each(Tensor::cat(vec![next_obs, tensor2(next_a, b * n, a, &d)], 1))
            .into_iter()
            .map(to_vec)
            .collect();
        let y = tensor2(
            td3_targets(&batch.rewards, &batch.terminal, &q_next, n, cfg.discount as f32),
            b,
            1,
            &dev,
        );
        // The data's actions in the actors' [-1, 1] units (the identity on [-1, 1] boxes).
        let data_actions = self.action_box.normalize(&batch.actions);
        let data_in = Tensor::cat(vec![obs(), tensor2(data_actions.clone(), b * n, a, &dev)], 1);
        let q_tot: Vec<Tensor<2>> =
            nets.critic.forward_each(data_in).into_iter().map(|q| q.reshape([b, n]).mean_dim(1)).collect();
        let q_data = to_vec(q_tot[0].clone().detach());
        let critic_loss =
            q_tot.into_iter().map(|q| (q - y.clone()).square().mean()).reduce(|x, z| x + z).expect("twin");
        m.insert("critic_loss".into(), critic_loss.clone().into_scalar::<f32>() as f64);
        m.insert("q_mean".into(), q_data.iter().map(|&q| q as f64).sum::<f64>() / b as f64);
        nets.critic = self.critic_opt.step(nets.critic, critic_loss);
        self.updates += 1;

        // 2. Delayed actor step (TD3 counts from 1: the first actor step is update 2).
        if self.updates.is_multiple_of(cfg.policy_delay) {
            let pi = nets.actor.forward(obs()).tanh();
            // A frozen copy of Q_1: the loss needs ∂Q/∂a, not the critic's weight gradients.
            let q = nets.critic.heads[0]
                .clone()
                .no_grad()
                .forward(Tensor::cat(vec![obs(), pi.clone()], 1))
                .reshape([b, n])
                .mean_dim(1);
            let lambda = cfg.alpha / (q.clone().abs().mean().detach().into_scalar::<f32>() as f64).max(1e-6);
            let q_pi = q.mean();
            let bc = (pi - tensor2(data_actions, b * n, a, &dev)).square().mean();
            m.insert("q_policy".into(), q_pi.clone().into_scalar::<f32>() as f64);
            m.insert("bc_loss".into(), bc.clone().into_scalar::<f32>() as f64);
            m.insert("lambda".into(), lambda);
            let actor_loss = q_pi.neg() * lambda + bc * cfg.bc_weight;
            m.insert("actor_loss".into(), actor_loss.clone().into_scalar::<f32>() as f64);
            nets.actor = self.actor_opt.step(nets.actor, actor_loss);
            nets.target_actor = polyak_update(nets.target_actor, &nets.actor, cfg.tau)?;
            nets.target_critic = polyak_update(nets.target_critic, &nets.critic, cfg.tau)?;
            *self.deploy.borrow_mut() = None;
        }
        self.nets = Some(nets);
        Ok(m)
    }

    /// `clip(μ_i(o_i) + exploration_noise · noise, −1, 1)`: `noise` is a standard-normal
    /// draw of the action's width ([`Algorithm::noise_dim`]), ignored when
    /// `exploration_noise` is 0 (offline evaluation).
    fn act(&self, agent: usize, obs: &[f32], noise: &[f32], _legal: Option<&[bool]>) -> Result<Action> {
        let padded = padded_agent_obs(&self.spec, agent, obs, self.o)?;
        ensure!(noise.len() == self.a, "agent {agent} noise has {} values, expected {}", noise.len(), self.a);
        Ok(self.explore(agent, &self.actions(padded, 1, Some(agent)), noise))
    }

    fn act_all(
        &self,
        obs: &[Vec<f64>],
        _legal: &[Option<Vec<bool>>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Action>> {
        let (n, a) = (self.n, self.a);
        ensure!(obs.len() == n, "expected {n} observations, got {}", obs.len());
        let mu = self.actions(pad_observations(obs, self.o), n, None);
        let noise = normal(rng, n * a);
        Ok((0..n).map(|i| self.explore(i, &mu[i * a..(i + 1) * a], &noise[i * a..(i + 1) * a])).collect())
    }

    /// The action width: `act` adds `exploration_noise` times this noise.
    fn noise_dim(&self, _agent: usize) -> usize {
        self.a
    }

    /// Deterministic actors `tanh(f_i(o_i))`; the actor process adds the exploration noise.
    fn deployed_weights(&self) -> Result<super::deploy::DeployedWeights> {
        let actor = &self.nets().actor;
        let mut spec =
            super::deploy::DeploySpec::for_inputs(self.o, 0, if actor.shared() { self.n } else { 0 }, self.a);
        spec.output_tanh = true;
        spec.additive_noise_std = self.cfg.exploration_noise as f32;
        super::deploy::DeployedWeights::from_mlps(&actor.nets, spec)
    }

    fn resume_at(&mut self, updates: u64) {
        self.updates = updates;
    }

    fn set_exploration(&mut self, on: bool) {
        self.exploring = on;
    }

    fn optimizers(&self) -> Vec<&crate::nn::Adam> {
        vec![&self.critic_opt, &self.actor_opt]
    }

    fn optimizers_mut(&mut self) -> Vec<&mut crate::nn::Adam> {
        vec![&mut self.critic_opt, &mut self.actor_opt]
    }

    fn save(&self, path: &Path) -> Result<()> {
        checkpoint::save(self.nets(), "matd3bc", &self.spec, &self.cfg, self.device_kind, path)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        // A fresh set of networks is filled, so a failed load keeps the current ones.
        let fresh = build_nets(&self.cfg, self.n, self.o, self.a, 0, &self.train_device)?;
        self.nets = Some(checkpoint::load(fresh, "matd3bc", &self.spec, path)?);
        *self.deploy.borrow_mut() = None;
        Ok(())
    }
}
