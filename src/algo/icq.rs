//! ICQ (Yang et al., 2021, "Believe What You See: Implicit Constraint Approach for Offline
//! Multi-Agent RL") for continuous actions: twin per-agent critics under a state-dependent
//! mixer ([`MixedCritic`]) and per-agent tanh-Gaussian actors, both trained only on the
//! dataset's actions. The softmax over the batch stands for the implicit constraint's
//! normalizer `Z(s) = E_μ exp(Q / α)`, estimated by the sampled transitions themselves.
//!
//! One [`Icq::update`] (actor, then critic, as the continuous reference code does):
//! * **actor**: `−E_b mean_i B softmax_b(w_i(s) A_i / β) log π_i(a_i | o_i)`, with
//!   `A_i = Q_i(o_i, a_i) − Q_i(o_i, tanh μ_i(o_i))` (the minimum of the twin heads; the
//!   policy's mean action as the baseline), weights detached;
//! * **critic**: `y = mean_i r_i + γ (1 − d) ω Q̄_tot(s', a')` with `a'` the data's *next*
//!   actions (in-sample: no other action is evaluated) and `ω = B' softmax(Q̄_tot(s', a') / α)`
//!   over the `B'` non-terminal rows, then `Σ_k E (Q_tot,k(s, a) − y)²`;
//! * gradient norms clipped at 1.0, Polyak (τ = 0.005) of the target critics and mixer.
//!
//! Where this differs from the reference code (ICQ's own is discrete, for SMAC; the
//! continuous one OMIGA compared with is unreleased, the closest public one being in
//! ComaDICE's repository): the importance weights are multiplied by the batch size (that
//! code omits the factor, which shrinks the bootstrap by about 1/B); the actor's weights
//! use an advantage with a baseline, as ICQ-MA's do; ICQ-MA's TD(λ) over sampled
//! trajectories is replaced by the one-step target (batches here are i.i.d. transitions).
//! Online, the replay buffer gives each transition its successor's action once that has
//! arrived, and ICQ's batches draw only such transitions.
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
use anyhow::{Context, Result, ensure};
use burn::module::Module;
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// ICQ's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcqConfig {
    /// Actor and critic MLPs ([512, 512, 512, 512], as every method of appendix F).
    pub hidden: Vec<usize>,
    /// The mixer's hidden layer (128, as OMIGA's in appendix F).
    pub mixer_hidden: Vec<usize>,
    /// LayerNorm in the actor's hidden layers (off: FQL's default, as in MAC-Flow).
    pub actor_layer_norm: bool,
    /// LayerNorm in every critic's hidden layers (on: appendix G.4, for every method here).
    pub critic_layer_norm: bool,
    /// Every network's Adam (appendix G.4: lr 3e-4, ε 1e-5).
    pub adam: AdamSettings,
    /// Discount γ of the TD target (appendix G.4: 0.995).
    pub discount: f64,
    /// Polyak rate of the target critics and their mixer (0.005).
    pub tau: f64,
    /// α of the critic's importance weights `B softmax(Q̄_tot / α)` (1000, ICQ-MA's). It
    /// must be large against the spread of `Q̄_tot` over a batch: the weights reach `B` on
    /// the batch's largest value as α shrinks, and the bootstrap then diverges (the
    /// continuous reference code's 10 does on MA-Hopper, where Q is in the hundreds).
    pub critic_temperature: f64,
    /// β of the actor's weights `softmax(w A / β)` (10: neither paper gives a continuous
    /// value; OMIGA's α for the same kind of exponential weight).
    pub actor_temperature: f64,
    /// Gradient-norm clip of every network (1.0, the reference code's); `null` for none.
    pub grad_clip: Option<f64>,
    /// Std of the noise added to `tanh(mean)` when acting online (0 offline).
    pub exploration_noise: f64,
    /// Matrix products of the Dense layers in training (`f32`, or `bf16` on the CPU's bf16 engine).
    pub matmul: Matmul,
    /// The critics' products, if they differ from `matmul`.
    pub critic_matmul: Option<Matmul>,
    /// One network shared by all agents with a one-hot agent id (the default, as the reference
    /// implementations), or one network per agent.
    pub sharing: Sharing,
}

impl Default for IcqConfig {
    fn default() -> Self {
        IcqConfig {
            hidden: vec![512, 512, 512, 512],
            mixer_hidden: vec![128],
            actor_layer_norm: false,
            critic_layer_norm: true,
            adam: AdamSettings::default(),
            discount: 0.995,
            tau: 0.005,
            critic_temperature: 1000.0,
            actor_temperature: 10.0,
            grad_clip: Some(1.0),
            exploration_noise: 0.0,
            matmul: Matmul::F32,
            critic_matmul: None,
            sharing: Sharing::Shared,
        }
    }
}

impl IcqConfig {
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
        ensure!(self.critic_temperature > 0.0, "critic_temperature must be positive");
        ensure!(self.actor_temperature > 0.0, "actor_temperature must be positive");
        ensure!(self.grad_clip.is_none_or(|c| c > 0.0), "grad_clip must be positive");
        ensure!(self.exploration_noise >= 0.0, "exploration_noise must be >= 0");
        Ok(())
    }
}

/// ICQ's in-sample targets `y_b = mean_i r_bi + γ (1 − d_b) ω_b q_b` from the target
/// `Q̄_tot(s', a')` values `q_next` `[B]` at the data's next actions, with
/// `ω = B' softmax(q / α)` over the `B'` non-terminal rows (1 where α → ∞: SARSA).
pub fn icq_targets(
    rewards: &[f32],
    terminal: &[f32],
    q_next: &[f32],
    n: usize,
    discount: f32,
    alpha: f32,
) -> Vec<f32> {
    let live: Vec<usize> = (0..terminal.len()).filter(|&b| terminal[b] == 0.0).collect();
    let max = live.iter().map(|&b| q_next[b]).fold(f32::NEG_INFINITY, f32::max);
    let z: f32 = live.iter().map(|&b| ((q_next[b] - max) / alpha).exp()).sum();
    (0..terminal.len())
        .map(|b| {
            let reward = rewards[b * n..(b + 1) * n].iter().sum::<f32>() / n as f32;
            if terminal[b] != 0.0 {
                return reward;
            }
            let omega = live.len() as f32 * ((q_next[b] - max) / alpha).exp() / z;
            reward + discount * omega * q_next[b]
        })
        .collect()
}

/// Every network of ICQ: the checkpoint.
#[derive(Module, Debug)]
pub struct IcqNets {
    /// `[mean | log std]` of each agent's tanh-Gaussian.
    pub actor: AgentMlp,
    pub critic: MixedCritic,
    pub target_critic: MixedCritic,
}

fn build_nets(cfg: &IcqConfig, n: usize, o: usize, a: usize, seed: u64, device: &Device) -> Result<IcqNets> {
    let actor = MlpConfig::new(o, &cfg.hidden, 2 * a, cfg.actor_layer_norm).with_matmul(cfg.matmul);
    let q = MlpConfig::new(o + a, &cfg.hidden, 1, cfg.critic_layer_norm).with_matmul(cfg.critic_matmul());
    let critic = |s: u64| -> Result<MixedCritic> {
        Ok(MixedCritic {
            critic: TwinCritic::new(cfg.sharing, n, &q, s, device)?,
            mixer: MixNet::new(n, o, &cfg.mixer_hidden, s + 10, device)?,
        })
    };
    Ok(IcqNets {
        actor: AgentMlp::new(cfg.sharing, n, &actor, seed, device)?,
        critic: critic(net_init(seed, Net::Critic))?,
        target_critic: critic(net_init(seed, Net::Critic))?,
    })
}

pub struct Icq {
    cfg: IcqConfig,
    spec: EnvSpec,
    n: usize,
    o: usize,
    a: usize,
    device_kind: DeviceKind,
    train_device: Device,
    infer_device: Device,
    nets: Option<IcqNets>,
    actor_opt: Adam,
    critic_opt: Adam,
    policy: TanhPolicy,
}

impl Icq {
    pub fn new(spec: &EnvSpec, cfg: IcqConfig, device_kind: DeviceKind, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let policy = TanhPolicy::new(spec, "ICQ", cfg.exploration_noise, device_kind.device())?;
        let (n, o, a) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        let train_device = device_kind.autodiff_device();
        let nets = build_nets(&cfg, n, o, a, seed, &train_device)?;
        Ok(Icq {
            actor_opt: Adam::new(&cfg.adam),
            critic_opt: Adam::new(&cfg.adam),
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

    pub fn config(&self) -> &IcqConfig {
        &self.cfg
    }

    fn nets(&self) -> &IcqNets {
        self.nets.as_ref().expect("networks present outside update")
    }
}

impl Algorithm for Icq {
    fn name(&self) -> &str {
        "icq"
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn update(&mut self, batch: &Batch, _rng: &mut ChaCha8Rng) -> Result<Metrics> {
        let (n, o, a, b) = (self.n, self.o, self.a, batch.size);
        check_batch(batch, n, o, a, false, &self.spec.id)?;
        let next_actions = batch.next_actions.as_ref().context(
            "ICQ's in-sample target needs the batch's next actions (offline batches carry them; the \
             online replay gives them when asked: Algorithm::needs_next_actions)",
        )?;
        let cfg = self.cfg.clone();
        let (dev, d) = (self.train_device.clone(), self.infer_device.clone());
        let bn = b * n;
        let mut nets = self.nets.take().expect("networks present");
        let mut m = Metrics::new();
        let box_ = self.policy.action_box();
        let data_actions = box_.normalize(&batch.actions);
        let obs = |device: &Device| tensor2(batch.obs.clone(), bn, o, device);
        let with_actions = |obs: Tensor<2>, act: Vec<f32>, device: &Device| {
            Tensor::cat(vec![obs, tensor2(act, bn, a, device)], 1)
        };

        // Actor: BC weighted by the softmax over the batch of each agent's mixed advantage.
        let critic = nets.critic.valid();
        let mean_action = self.policy.actions(&nets.actor, batch.obs.clone(), bn, None);
        let (q_data, (w, _)) =
            critic.forward(with_actions(obs(&d), data_actions.clone(), &d), joint_obs(obs(&d), n));
        let q_base = ensemble_min(critic.critic.forward_each(with_actions(obs(&d), mean_action, &d)));
        let advantage = (ensemble_min(q_data) - q_base).reshape([b, n]) * w;
        let weight = softmax(advantage / cfg.actor_temperature, 0) * b as f32;
        let weight = Tensor::<2>::from_data(weight.into_data(), &dev);
        m.insert("weight_max".into(), weight.clone().max().into_scalar::<f32>() as f64);
        let logp =
            TanhGaussian::new(nets.actor.forward(obs(&dev)), a).log_prob(&data_actions).reshape([b, n]);
        let actor_loss = (weight * logp).mean().neg();
        m.insert("actor_loss".into(), actor_loss.clone().into_scalar::<f32>() as f64);
        nets.actor = self.actor_opt.step_clipped(nets.actor, actor_loss, cfg.grad_clip);
        self.policy.invalidate();

        // Critic toward the in-sample, importance-weighted target at the next data actions.
        let next_obs = tensor2(batch.next_obs.clone(), bn, o, &d);
        let next_data = box_.normalize(next_actions);
        let target = nets.target_critic.valid();
        let (q_next, next_mix) =
            target.forward(with_actions(next_obs.clone(), next_data, &d), joint_obs(next_obs, n));
        let q_next = to_vec(mix(ensemble_min(q_next), &next_mix));
        let y = icq_targets(
            &batch.rewards,
            &batch.terminal,
            &q_next,
            n,
            cfg.discount as f32,
            cfg.critic_temperature as f32,
        );
        let y = tensor2(y, b, 1, &dev);
        let (q_heads, mixing) =
            nets.critic.forward(with_actions(obs(&dev), data_actions, &dev), joint_obs(obs(&dev), n));
        let q_tot: Vec<Tensor<2>> = q_heads.into_iter().map(|q| mix(q, &mixing)).collect();
        m.insert("q_mean".into(), q_tot[0].clone().mean().into_scalar::<f32>() as f64);
        let critic_loss =
            q_tot.into_iter().map(|q| (q - y.clone()).square().mean()).reduce(|x, z| x + z).expect("twin");
        m.insert("critic_loss".into(), critic_loss.clone().into_scalar::<f32>() as f64);
        nets.critic = self.critic_opt.step_clipped(nets.critic, critic_loss, cfg.grad_clip);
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

    fn needs_next_actions(&self) -> bool {
        true
    }

    fn set_exploration(&mut self, on: bool) {
        self.policy.set_exploration(on);
    }

    fn optimizers(&self) -> Vec<&Adam> {
        vec![&self.actor_opt, &self.critic_opt]
    }

    fn optimizers_mut(&mut self) -> Vec<&mut Adam> {
        vec![&mut self.actor_opt, &mut self.critic_opt]
    }

    fn save(&self, path: &Path) -> Result<()> {
        checkpoint::save(self.nets(), "icq", &self.spec, &self.cfg, self.device_kind, path)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let fresh = build_nets(&self.cfg, self.n, self.o, self.a, 0, &self.train_device)?;
        self.nets = Some(checkpoint::load(fresh, "icq", &self.spec, path)?);
        self.policy.invalidate();
        Ok(())
    }
}
