//! MA-FQL (appendix H.1, "MAC-Flow vs. MA-FQL"): flow Q-learning (FQL, Park et al. 2025,
//! `agents/fql.py`) run by every agent on its own, "a fully decentralized version of
//! MAC-Flow ... decentralized Q without IGM and flow decentralized policy". Per agent i:
//! * an individual BC flow `v_i(t, o_i, x)` trained by flow matching (eq. 5, `flowBC`, on o_i, a_i);
//! * its own twin critic `Q_i(o_i, a_i)`, trained by TD on its own reward r_i with its own
//!   next action from its one-step policy, `y_i = r_i + γ (1 − d) mean_k Q̄_ik(o'_i,
//!   clip(μ_i(o'_i, z')))` (FQL's `critic_loss`; twins averaged, FQL's `q_agg = mean`);
//! * a one-step policy `μ_i(o_i, z_i)`: `−Q_i(o_i, μ_i) / mean|Q_i| + α ‖μ_i(o_i, z_i) −
//!   flow_i(o_i, z_i)‖²` with the same noise z_i in both terms (FQL's `actor_loss`), the
//!   flow's action by Euler integration (Algorithm 2) of the flow before this update.
//!
//! Each agent's loss is FQL's (means over rows and action dimensions); the agents' losses
//! are summed, so per-agent networks get exactly FQL's gradients and a shared network
//! (one-hot agent id) their sum.
//!
//! Choices where the paper is silent:
//! * α = 3.0, MAC-Flow's BC coefficient (appendix G.4's table); the paper gives none for
//!   MA-FQL. Every other hyperparameter is MAC-Flow's (discount 0.995, τ 0.005, 10 flow
//!   steps, LayerNorm critics).
//! * As in MAC-Flow, the critic steps first and the actor maximizes the updated critic
//!   (FQL takes one joint step at the old parameters).
//! * Continuous actions only.
use super::nets::{
    AgentMlp, OneAgent, Sharing, TwinCritic, check_batch, euler, flow_matching_loss, normal,
    pad_observations, padded_agent_obs, require_unit_box, tensor2, to_vec, uniform,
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

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MaFqlConfig {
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
    /// Polyak rate of the target critics (appendix F: 0.005).
    pub tau: f64,
    /// Distillation coefficient α.
    pub alpha: f64,
    /// Euler steps of the flow's sampler.
    pub flow_steps: usize,
    /// Scale each agent's Q term by `1 / mean|Q_i|` (stop-gradient), FQL's `normalize_q_loss`.
    pub normalize_q: bool,
    /// One network shared by all agents with a one-hot agent id (the default, as the reference
    /// implementations), or one network per agent.
    pub sharing: Sharing,
    /// Matrix products of the Dense layers in training: `f32`, or `bf16` on the CPU's bf16
    /// engine, AMX or AVX-512 BF16 (f32 accumulation and f32 weights; f32 where it has
    /// neither).
    pub matmul: Matmul,
    /// The critics' products, if they differ from `matmul` (e.g. `f32` critics with `bf16`
    /// policies).
    pub critic_matmul: Option<Matmul>,
    /// The noise inputs at evaluation: `fresh` at every step, `fixed` (one draw reused),
    /// or `zero`.
    pub eval_noise: super::EvalNoise,
}

impl Default for MaFqlConfig {
    fn default() -> Self {
        MaFqlConfig {
            hidden: vec![512, 512, 512, 512],
            actor_layer_norm: false,
            critic_layer_norm: true,
            adam: AdamSettings::default(),
            discount: 0.995,
            tau: 0.005,
            alpha: 3.0,
            flow_steps: 10,
            normalize_q: true,
            sharing: Sharing::Shared,
            matmul: Matmul::F32,
            critic_matmul: None,
            eval_noise: super::EvalNoise::Fresh,
        }
    }
}

impl MaFqlConfig {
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
        ensure!(self.alpha >= 0.0 && self.alpha.is_finite(), "alpha must be >= 0, got {}", self.alpha);
        ensure!(self.flow_steps >= 1, "flow_steps must be at least 1");
        Ok(())
    }
}

/// Per-agent TD targets without a mixer: `y[b n + i] = r_bi + γ (1 − d_b) mean_k
/// q_k[b n + i]`, `q_next[k]` being head k's target values `[B * N]`.
pub fn per_agent_targets(
    rewards: &[f32],
    terminal: &[f32],
    q_next: &[Vec<f32>],
    n: usize,
    discount: f32,
) -> Vec<f32> {
    let k = q_next.len() as f32;
    (0..rewards.len())
        .map(|r| {
            rewards[r] + discount * (1.0 - terminal[r / n]) * q_next.iter().map(|q| q[r]).sum::<f32>() / k
        })
        .collect()
}

/// Every network of MA-FQL: the checkpoint.
#[derive(Module, Debug)]
pub struct MaFqlNets {
    /// `v_i(t, o_i, x)`, input `[o_i, x, t]`.
    pub flow: AgentMlp,
    /// `μ_i(o_i, z_i)`, input `[o_i, z_i]`.
    pub one_step_policy: AgentMlp,
    pub critic: TwinCritic,
    pub target_critic: TwinCritic,
}

fn build_nets(
    cfg: &MaFqlConfig,
    n: usize,
    o: usize,
    a: usize,
    seed: u64,
    device: &Device,
) -> Result<MaFqlNets> {
    let (h, s) = (&cfg.hidden, cfg.sharing);
    let critic = |seed: u64| -> Result<TwinCritic> {
        let net = MlpConfig::new(o + a, h, 1, cfg.critic_layer_norm).with_matmul(cfg.critic_matmul());
        Ok(TwinCritic {
            heads: (0..2).map(|k| AgentMlp::new(s, n, &net, seed + k, device)).collect::<Result<_>>()?,
        })
    };
    Ok(MaFqlNets {
        flow: AgentMlp::new(
            s,
            n,
            &MlpConfig::new(o + a + 1, h, a, cfg.actor_layer_norm).with_matmul(cfg.matmul),
            seed,
            device,
        )?,
        one_step_policy: AgentMlp::new(
            s,
            n,
            &MlpConfig::new(o + a, h, a, cfg.actor_layer_norm).with_matmul(cfg.matmul),
            net_init(seed, Net::OneStepPolicy),
            device,
        )?,
        // The target is its own module, equal to the critic at the start (same seed).
        critic: critic(net_init(seed, Net::Critic))?,
        target_critic: critic(net_init(seed, Net::Critic))?,
    })
}

pub struct MaFql {
    cfg: MaFqlConfig,
    spec: EnvSpec,
    n: usize,
    o: usize,
    a: usize,
    device_kind: DeviceKind,
    train_device: Device,
    infer_device: Device,
    nets: Option<MaFqlNets>,
    flow_opt: Adam,
    critic_opt: Adam,
    actor_opt: Adam,
    /// Inference copies (no autodiff), rebuilt when first needed after an update.
    deploy: RefCell<Option<MaFqlNets>>,
}

impl MaFql {
    pub fn new(spec: &EnvSpec, cfg: MaFqlConfig, device_kind: DeviceKind, seed: u64) -> Result<Self> {
        cfg.validate()?;
        require_unit_box(spec, "MA-FQL")?;
        let (n, o, a) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        let train_device = device_kind.autodiff_device();
        let nets = build_nets(&cfg, n, o, a, seed, &train_device)?;
        Ok(MaFql {
            flow_opt: Adam::new(&cfg.adam),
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
        })
    }

    pub fn config(&self) -> &MaFqlConfig {
        &self.cfg
    }

    fn nets(&self) -> &MaFqlNets {
        self.nets.as_ref().expect("networks present outside update")
    }

    fn with_deploy<R>(&self, f: impl FnOnce(&MaFqlNets) -> R) -> R {
        let mut cache = self.deploy.borrow_mut();
        f(cache.get_or_insert_with(|| self.nets().valid()))
    }

    /// `clip(flow_i(o_i, z))` by Euler integration, rows `[B * N]` agent-minor.
    fn flow_actions(&self, nets: &MaFqlNets, obs: &[f32], z: Vec<f32>, rows: usize) -> Vec<f32> {
        let d = &self.infer_device;
        let x = euler(
            &nets.flow,
            tensor2(obs.to_vec(), rows, self.o, d),
            tensor2(z, rows, self.a, d),
            self.cfg.flow_steps,
        );
        to_vec(x.clamp(-1.0, 1.0))
    }

    /// `clip(μ_i(o_i, z))`, rows `[B * N]` agent-minor.
    fn one_step_actions(&self, nets: &MaFqlNets, obs: &[f32], z: &[f32], rows: usize) -> Vec<f32> {
        let d = &self.infer_device;
        let x = Tensor::cat(
            vec![tensor2(obs.to_vec(), rows, self.o, d), tensor2(z.to_vec(), rows, self.a, d)],
            1,
        );
        to_vec(nets.one_step_policy.forward(x).clamp(-1.0, 1.0))
    }

    /// Agent `agent`'s actions at observation `obs` for each noise row of `z` (`[S, A]`
    /// flat), from its flow (`flow = true`) or its one-step policy: `[S, A]`, clipped.
    pub fn sample_agent(&self, agent: usize, obs: &[f64], z: &[f32], flow: bool) -> Result<Vec<f32>> {
        let (n, o, a) = (self.n, self.o, self.a);
        ensure!(
            agent < n && obs.len() <= o && z.len().is_multiple_of(a),
            "agent {agent}, {} obs, {} noise values",
            obs.len(),
            z.len()
        );
        let rows = z.len() / a;
        let d = &self.infer_device;
        let mut x = vec![0.0f32; rows * o];
        for r in 0..rows {
            for (j, &v) in obs.iter().enumerate() {
                x[r * o + j] = v as f32;
            }
        }
        let (x, zt) = (tensor2(x, rows, o, d), tensor2(z.to_vec(), rows, a, d));
        Ok(self.with_deploy(|nets| {
            let out = if flow {
                euler(&OneAgent(&nets.flow, agent), x, zt, self.cfg.flow_steps)
            } else {
                nets.one_step_policy.forward_agent(agent, Tensor::cat(vec![x, zt], 1))
            };
            to_vec(out.clamp(-1.0, 1.0))
        }))
    }
}

impl Algorithm for MaFql {
    fn name(&self) -> &str {
        "ma-fql"
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn eval_noise(&self) -> super::EvalNoise {
        self.cfg.eval_noise
    }

    fn update(&mut self, batch: &Batch, rng: &mut ChaCha8Rng) -> Result<Metrics> {
        let (n, o, a, b) = (self.n, self.o, self.a, batch.size);
        check_batch(batch, n, o, a, false, &self.spec.id)?;
        let cfg = self.cfg.clone();
        let dev = self.train_device.clone();
        let rows = b * n;
        let obs = || tensor2(batch.obs.clone(), rows, o, &dev);
        let actions = || tensor2(batch.actions.clone(), rows, a, &dev);
        // The networks before this update give the TD target and the distillation target.
        let before = self.nets().valid();
        let mut nets = self.nets.take().expect("networks present");
        let mut m = Metrics::new();

        // Critic: each agent's own TD, next action from its own one-step policy.
        let next_a = self.one_step_actions(&before, &batch.next_obs, &normal(rng, rows * a), rows);
        let d = &self.infer_device;
        let next_in =
            Tensor::cat(vec![tensor2(batch.next_obs.clone(), rows, o, d), tensor2(next_a, rows, a, d)], 1);
        let q_next: Vec<Vec<f32>> =
            before.target_critic.forward_each(next_in).into_iter().map(to_vec).collect();
        let y = per_agent_targets(&batch.rewards, &batch.terminal, &q_next, n, cfg.discount as f32);
        let y = tensor2(y, rows, 1, &dev);
        let q = nets.critic.forward_each(Tensor::cat(vec![obs(), actions()], 1));
        let q_data = to_vec(q[0].clone().detach());
        // FQL's mean over heads and rows, per agent; summed over agents.
        let critic_loss =
            q.into_iter().map(|q| (q - y.clone()).square().mean()).reduce(|x, z| x + z).expect("twin")
                * (n as f64 / 2.0);
        m.insert("critic_loss".into(), critic_loss.clone().into_scalar::<f32>() as f64);
        m.insert("q_mean".into(), q_data.iter().map(|&q| q as f64).sum::<f64>() / rows as f64);
        nets.critic = self.critic_opt.step(nets.critic, critic_loss);

        // Flow BC, per agent: FQL's mean over rows and dimensions, summed over agents.
        let t = uniform(rng, rows);
        let flow_loss = flow_matching_loss(
            &nets.flow,
            obs(),
            actions(),
            tensor2(normal(rng, rows * a), rows, a, &dev),
            tensor2(t, rows, 1, &dev),
        ) * n as f64;
        m.insert("flow_loss".into(), flow_loss.clone().into_scalar::<f32>() as f64);
        nets.flow = self.flow_opt.step(nets.flow, flow_loss);

        // One-step policy: own Q (normalized per agent) + α · distillation, same noise z.
        let z = normal(rng, rows * a);
        let target = tensor2(self.flow_actions(&before, &batch.obs, z.clone(), rows), rows, a, &dev);
        let out = nets.one_step_policy.forward(Tensor::cat(vec![obs(), tensor2(z, rows, a, &dev)], 1));
        let distill = (out.clone() - target).square().mean() * n as f64;
        // A frozen copy of the critic: the loss needs ∂Q/∂a, not the critic's weight gradients.
        let q_pi = nets
            .critic
            .clone()
            .no_grad()
            .forward_mean(Tensor::cat(vec![obs(), out.clamp(-1.0, 1.0)], 1))
            .reshape([b, n]);
        let q_agent = q_pi.clone().mean_dim(0); // [1, N]: mean_b Q_i
        let q_loss = if cfg.normalize_q {
            // λ_i = 1 / mean_b |Q_i|, each agent's own scale (FQL's `normalize_q_loss`).
            let scale = q_pi.clone().abs().mean_dim(0).detach().clamp_min(1e-6);
            (q_agent.clone() / scale).sum().neg()
        } else {
            q_agent.clone().sum().neg()
        };
        let q_value = q_agent.mean().into_scalar::<f32>() as f64;
        let actor_loss = q_loss + distill.clone() * cfg.alpha;
        m.insert("distill_loss".into(), distill.into_scalar::<f32>() as f64);
        m.insert("q_policy".into(), q_value);
        m.insert("actor_loss".into(), actor_loss.clone().into_scalar::<f32>() as f64);
        nets.one_step_policy = self.actor_opt.step(nets.one_step_policy, actor_loss);

        nets.target_critic = polyak_update(nets.target_critic, &nets.critic, cfg.tau)?;
        self.nets = Some(nets);
        *self.deploy.borrow_mut() = None;
        Ok(m)
    }

    fn act(&self, agent: usize, obs: &[f32], noise: &[f32], _legal: Option<&[bool]>) -> Result<Action> {
        let (o, a) = (self.o, self.a);
        let padded = padded_agent_obs(&self.spec, agent, obs, o)?;
        ensure!(noise.len() == a, "agent {agent} noise has {} values, expected {a}", noise.len());
        let d = &self.infer_device;
        let out = self.with_deploy(|nets| {
            let x = Tensor::cat(vec![tensor2(padded, 1, o, d), tensor2(noise.to_vec(), 1, a, d)], 1);
            to_vec(nets.one_step_policy.forward_agent(agent, x))
        });
        let dim = self.spec.agents[agent].action.width();
        Ok(Action::Continuous(out[..dim].iter().map(|&x| x.clamp(-1.0, 1.0) as f64).collect()))
    }

    fn act_all(
        &self,
        obs: &[Vec<f64>],
        _legal: &[Option<Vec<bool>>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Action>> {
        let (n, a) = (self.n, self.a);
        ensure!(obs.len() == n, "expected {n} observations, got {}", obs.len());
        let z = normal(rng, n * a);
        let out = self.with_deploy(|nets| self.one_step_actions(nets, &pad_observations(obs, self.o), &z, n));
        Ok((0..n)
            .map(|i| {
                let dim = self.spec.agents[i].action.width();
                Action::Continuous(out[i * a..i * a + dim].iter().map(|&x| x as f64).collect())
            })
            .collect())
    }

    /// The one-step policy's noise z_i: the action width.
    fn noise_dim(&self, _agent: usize) -> usize {
        self.a
    }

    /// The one-step policies μ_i(o_i, z_i).
    fn deployed_weights(&self) -> Result<super::deploy::DeployedWeights> {
        let policy = &self.nets().one_step_policy;
        let spec = super::deploy::DeploySpec::for_inputs(
            self.o,
            self.a,
            if policy.shared() { self.n } else { 0 },
            self.a,
        );
        super::deploy::DeployedWeights::from_mlps(&policy.nets, spec)
    }

    fn optimizers(&self) -> Vec<&crate::nn::Adam> {
        vec![&self.flow_opt, &self.critic_opt, &self.actor_opt]
    }

    fn optimizers_mut(&mut self) -> Vec<&mut crate::nn::Adam> {
        vec![&mut self.flow_opt, &mut self.critic_opt, &mut self.actor_opt]
    }

    fn save(&self, path: &Path) -> Result<()> {
        checkpoint::save(self.nets(), "ma-fql", &self.spec, &self.cfg, self.device_kind, path)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let fresh = build_nets(&self.cfg, self.n, self.o, self.a, 0, &self.train_device)?;
        self.nets = Some(checkpoint::load(fresh, "ma-fql", &self.spec, path)?);
        *self.deploy.borrow_mut() = None;
        Ok(())
    }
}
