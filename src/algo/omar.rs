//! OMAR (appendix F; Pan et al., 2022, "Plan Better Amid Conservatism: Offline
//! Multi-Agent RL with Actor Rectification", the authors' `maddpg.py`): independent
//! TD3-style learners, each with twin critics `Q_k,i(o_i, a_i)` on its own reward and the
//! CQL penalty, and a deterministic actor `μ_i = tanh f_i(o_i)` rectified toward the best
//! action a zeroth-order search finds on its critic.
//!
//! One [`Omar::update`]:
//! 1. **critics** (per agent, no mixer): `y_i = r_i + γ (1 − d) min_k Q̄_k,i(o'_i, μ̄_i(o'_i))`
//!    and `Σ_k E (Q_k,i(o_i, a_i) − y_i)² + α_cql Σ_k (E[log Σ_j exp(Q_k,i(o_i, a^j) − log ρ(a^j))] − E Q_k,i(o_i, a_i))`
//!    over `S` actions each from U(−1, 1), `μ_i(o_i) + ε` and `μ_i(o'_i) + ε'`,
//!    `ε ~ N(0, σ²)` (σ 0.2), scored at `o_i` ([`cql_penalty`]);
//! 2. **action search** ([`cem_search`]): from `N(μ_i(o_i), σ_0²)`, `iterations` rounds of
//!    `samples` candidates scored by `Q_1,i`, the `elites` best of the candidates and the
//!    previous elites refitting the mean and std; `â_i` = the best action found, or
//!    `μ_i(o_i)` where that scores higher;
//! 3. **actor**: `c · E (μ_i(o_i) − â_i)² − (1 − c) E Q_1,i(o_i, μ_i(o_i)) + 10⁻³ E f_i(o_i)²`,
//!    c the mixing coefficient, the squares averaged over rows and action dimensions (as
//!    OMAR's code's `mse_loss` and `mean()`), `f_i` the actor's pre-tanh output;
//! 4. Polyak (τ = 0.005) of the target actor and critics.
//!
//! Appendix F's settings: α_cql 3.0 with 10 samples, 3 search rounds of 10 candidates with
//! 10 elites, c = 0.7. Where this differs from the authors' code: the search starts at
//! the actor's own action (their MA-MuJoCo code starts every search at 0), and the
//! penalty subtracts the Gaussian samples' log density (their code subtracts the density
//! itself); the critics carry LayerNorm instead of an input BatchNorm, and the discount is
//! 0.995, as for every method here.
use super::macql::cql_penalty;
use super::nets::{
    AgentMlp, Sharing, TwinCritic, check_batch, ensemble_min, normal, tensor2, to_vec, uniform,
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
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// OMAR's hyperparameters; defaults are appendix F's and the authors'.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OmarConfig {
    /// Actor and critic MLPs (appendix F: [512, 512, 512, 512]).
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
    /// α_cql, the weight of the conservative penalty (appendix F: 3.0).
    pub cql_alpha: f64,
    /// Sampled actions per observation and per source (appendix F: 10).
    pub cql_samples: usize,
    /// Std σ of the noise on the policy's actions among the penalty's samples (0.2).
    pub cql_noise: f64,
    /// c: weight of the imitation of the searched action against the Q term (appendix F: 0.7).
    pub mixing: f64,
    /// Rounds of the action search (appendix F: 3).
    pub search_iterations: usize,
    /// Candidates drawn per round (appendix F: 10).
    pub search_samples: usize,
    /// Elites kept per round from the candidates and the previous elites (appendix F: 10).
    pub search_elites: usize,
    /// Initial std of the search around the actor's action (the authors' `omar_sigma`, 2.0).
    pub search_std: f64,
    /// Std of the noise added to the deterministic action when acting online (0 offline).
    pub exploration_noise: f64,
    /// Matrix products of the Dense layers in training (`f32`, or `bf16` on the CPU's bf16 engine).
    pub matmul: Matmul,
    /// The critics' products, if they differ from `matmul`.
    pub critic_matmul: Option<Matmul>,
    /// Independent learners have networks of their own (the authors' code); `shared`
    /// gives one network with an agent id.
    pub sharing: Sharing,
}

impl Default for OmarConfig {
    fn default() -> Self {
        OmarConfig {
            hidden: vec![512, 512, 512, 512],
            actor_layer_norm: false,
            critic_layer_norm: true,
            adam: AdamSettings::default(),
            discount: 0.995,
            tau: 0.005,
            cql_alpha: 3.0,
            cql_samples: 10,
            cql_noise: 0.2,
            mixing: 0.7,
            search_iterations: 3,
            search_samples: 10,
            search_elites: 10,
            search_std: 2.0,
            exploration_noise: 0.0,
            matmul: Matmul::F32,
            critic_matmul: None,
            sharing: Sharing::PerAgent,
        }
    }
}

impl OmarConfig {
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
        ensure!((0.0..=1.0).contains(&self.mixing), "mixing must be in [0, 1], got {}", self.mixing);
        ensure!(self.cql_alpha >= 0.0 && self.cql_alpha.is_finite(), "cql_alpha must be finite and >= 0");
        ensure!(self.cql_samples >= 1, "cql_samples must be at least 1");
        ensure!(self.cql_noise > 0.0, "cql_noise must be positive");
        ensure!(
            self.search_iterations >= 1 && self.search_samples >= 1,
            "the search needs rounds and samples"
        );
        ensure!(self.search_elites >= 1, "search_elites must be at least 1");
        ensure!(self.search_std > 0.0, "search_std must be positive");
        ensure!(self.exploration_noise >= 0.0, "exploration_noise must be >= 0");
        Ok(())
    }
}

/// OMAR's zeroth-order action search for `start.len() / a` independent rows at once: from
/// `N(start, std0²)` per row, `iterations` rounds of `samples` candidates clipped to
/// `[-1, 1]` and scored by `score` (`[rows · samples, A]` candidates, row-major by row then
/// sample, to their values); the `elites` best of the round's candidates and the previous
/// elites refit each row's mean and (unbiased) std. Returns every row's best action found
/// and its score.
#[allow(clippy::too_many_arguments)]
pub fn cem_search(
    start: &[f32],
    a: usize,
    std0: f32,
    iterations: usize,
    samples: usize,
    elites: usize,
    rng: &mut ChaCha8Rng,
    mut score: impl FnMut(&[f32]) -> Vec<f32>,
) -> (Vec<f32>, Vec<f32>) {
    let rows = start.len() / a;
    let mut mean = start.to_vec();
    let mut std = vec![std0; start.len()];
    // Per row: (score, action) of the current elites, best first.
    let mut pool: Vec<Vec<(f32, Vec<f32>)>> = vec![Vec::new(); rows];
    for _ in 0..iterations {
        let mut candidates = Vec::with_capacity(rows * samples * a);
        for r in 0..rows {
            for _ in 0..samples {
                for j in 0..a {
                    let z: f32 = rng.sample(StandardNormal);
                    candidates.push((mean[r * a + j] + std[r * a + j] * z).clamp(-1.0, 1.0));
                }
            }
        }
        let values = score(&candidates);
        for (r, elite) in pool.iter_mut().enumerate() {
            for s in 0..samples {
                let k = r * samples + s;
                elite.push((values[k], candidates[k * a..(k + 1) * a].to_vec()));
            }
            elite.sort_by(|x, y| y.0.total_cmp(&x.0));
            elite.truncate(elites);
            let e = elite.len() as f32;
            for j in 0..a {
                let m = elite.iter().map(|(_, x)| x[j]).sum::<f32>() / e;
                let var = if elite.len() > 1 {
                    elite.iter().map(|(_, x)| (x[j] - m).powi(2)).sum::<f32>() / (e - 1.0)
                } else {
                    0.0
                };
                mean[r * a + j] = m;
                std[r * a + j] = var.sqrt();
            }
        }
    }
    let best: Vec<f32> = pool.iter().flat_map(|e| e[0].1.clone()).collect();
    (best, pool.iter().map(|e| e[0].0).collect())
}

/// Every network of OMAR: the checkpoint.
#[derive(Module, Debug)]
pub struct OmarNets {
    /// `f_i(o_i)`; the action is `tanh` of it.
    pub actor: AgentMlp,
    pub critic: TwinCritic,
    pub target_actor: AgentMlp,
    pub target_critic: TwinCritic,
}

fn build_nets(
    cfg: &OmarConfig,
    n: usize,
    o: usize,
    a: usize,
    seed: u64,
    device: &Device,
) -> Result<OmarNets> {
    let actor = MlpConfig::new(o, &cfg.hidden, a, cfg.actor_layer_norm).with_matmul(cfg.matmul);
    let q = MlpConfig::new(o + a, &cfg.hidden, 1, cfg.critic_layer_norm).with_matmul(cfg.critic_matmul());
    Ok(OmarNets {
        actor: AgentMlp::new(cfg.sharing, n, &actor, seed, device)?,
        critic: TwinCritic::new(cfg.sharing, n, &q, net_init(seed, Net::Critic), device)?,
        target_actor: AgentMlp::new(cfg.sharing, n, &actor, seed, device)?,
        target_critic: TwinCritic::new(cfg.sharing, n, &q, net_init(seed, Net::Critic), device)?,
    })
}

pub struct Omar {
    cfg: OmarConfig,
    spec: EnvSpec,
    n: usize,
    o: usize,
    a: usize,
    device_kind: DeviceKind,
    train_device: Device,
    infer_device: Device,
    nets: Option<OmarNets>,
    critic_opt: Adam,
    actor_opt: Adam,
    policy: TanhPolicy,
}

impl Omar {
    pub fn new(spec: &EnvSpec, cfg: OmarConfig, device_kind: DeviceKind, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let policy = TanhPolicy::new(spec, "OMAR", cfg.exploration_noise, device_kind.device())?;
        let (n, o, a) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        let train_device = device_kind.autodiff_device();
        let nets = build_nets(&cfg, n, o, a, seed, &train_device)?;
        Ok(Omar {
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
            policy,
        })
    }

    pub fn config(&self) -> &OmarConfig {
        &self.cfg
    }

    fn nets(&self) -> &OmarNets {
        self.nets.as_ref().expect("networks present outside update")
    }
}

/// `Σ_j log N(ε_j; 0, σ²)` of each row of `eps` (`[rows · A]`), `[rows]`.
fn gaussian_log_density(eps: &[f32], a: usize, sigma: f32) -> Vec<f32> {
    let c = -(sigma.ln() + 0.918_938_5);
    eps.chunks(a).map(|e| e.iter().map(|&x| c - 0.5 * (x / sigma).powi(2)).sum()).collect()
}

impl Algorithm for Omar {
    fn name(&self) -> &str {
        "omar"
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
        let obs = |device: &Device| tensor2(batch.obs.clone(), bn, o, device);

        // 1. Critics: per-agent TD targets from the target actor, and the CQL penalty.
        let next_obs = tensor2(batch.next_obs.clone(), bn, o, &d);
        let next_mu = nets.target_actor.valid().forward(next_obs.clone()).tanh();
        let q_next = to_vec(ensemble_min(
            nets.target_critic.valid().forward_each(Tensor::cat(vec![next_obs.clone(), next_mu], 1)),
        ));
        let y: Vec<f32> = (0..bn)
            .map(|r| batch.rewards[r] + cfg.discount as f32 * (1.0 - batch.terminal[r / n]) * q_next[r])
            .collect();
        let y = tensor2(y, bn, 1, &dev);
        let actor = nets.actor.valid();
        let mu = to_vec(actor.forward(obs(&d)).tanh());
        let mu_next = to_vec(actor.forward(next_obs).tanh());
        // Rows ordered (sample j, row): 3S groups of B·N actions, scored at o.
        let (mut sampled, mut log_density) =
            (Vec::with_capacity(3 * s * bn * a), Vec::with_capacity(3 * s * bn));
        let uniform_log_density = -(a as f32) * std::f32::consts::LN_2;
        for _ in 0..s {
            sampled.extend(uniform(rng, bn * a).into_iter().map(|x| 2.0 * x - 1.0));
            log_density.extend(std::iter::repeat_n(uniform_log_density, bn));
        }
        let sigma = cfg.cql_noise as f32;
        for base in [&mu, &mu_next] {
            for _ in 0..s {
                let eps: Vec<f32> = normal(rng, bn * a).into_iter().map(|x| x * sigma).collect();
                sampled.extend(base.iter().zip(&eps).map(|(&m, &e)| (m + e).clamp(-1.0, 1.0)));
                log_density.extend(gaussian_log_density(&eps, a, sigma));
            }
        }
        let all_obs = tensor2(batch.obs.repeat(3 * s), 3 * s * bn, o, &dev);
        let q_sampled =
            nets.critic.forward_each(Tensor::cat(vec![all_obs, tensor2(sampled, 3 * s * bn, a, &dev)], 1));
        let log_density = tensor2(log_density, 3 * s, bn, &dev).transpose();
        let data_actions = self.policy.action_box().normalize(&batch.actions);
        let q_data =
            nets.critic.forward_each(Tensor::cat(vec![obs(&dev), tensor2(data_actions, bn, a, &dev)], 1));
        m.insert("q_mean".into(), q_data[0].clone().mean().into_scalar::<f32>() as f64);
        let (mut td, mut penalty) = (Vec::new(), Vec::new());
        for (q_s, q_d) in q_sampled.into_iter().zip(q_data) {
            let q_s = q_s.reshape([3 * s, bn]).transpose() - log_density.clone();
            penalty.push(cql_penalty(q_s, q_d.clone(), 1.0));
            td.push((q_d - y.clone()).square().mean());
        }
        let sum = |v: Vec<Tensor<1>>| v.into_iter().reduce(|x, z| x + z).expect("twin");
        let (td, penalty) = (sum(td), sum(penalty));
        m.insert("td_loss".into(), td.clone().into_scalar::<f32>() as f64);
        m.insert("cql_penalty".into(), penalty.clone().into_scalar::<f32>() as f64);
        let critic_loss = td + penalty * cfg.cql_alpha;
        m.insert("critic_loss".into(), critic_loss.clone().into_scalar::<f32>() as f64);
        nets.critic = self.critic_opt.step(nets.critic, critic_loss);

        // 2. The action search on the updated Q_1 of each agent.
        let q1 = nets.critic.heads[0].valid();
        let score_rows = |obs_rows: Vec<f32>, actions: &[f32], rows: usize| -> Vec<f32> {
            to_vec(q1.forward(Tensor::cat(
                vec![tensor2(obs_rows, rows, o, &d), tensor2(actions.to_vec(), rows, a, &d)],
                1,
            )))
        };
        let samples = cfg.search_samples;
        // The search orders candidates (row, sample); the per-agent critic needs rows whose
        // index mod N is their agent, so they are scored in (sample, row) order.
        let search_obs = batch.obs.repeat(samples);
        let (mut target, found) = cem_search(
            &mu,
            a,
            cfg.search_std as f32,
            cfg.search_iterations,
            samples,
            cfg.search_elites,
            rng,
            |candidates| {
                let mut by_sample = vec![0.0; candidates.len()];
                for r in 0..bn {
                    for k in 0..samples {
                        by_sample[(k * bn + r) * a..(k * bn + r + 1) * a]
                            .copy_from_slice(&candidates[(r * samples + k) * a..(r * samples + k + 1) * a]);
                    }
                }
                let q = score_rows(search_obs.clone(), &by_sample, bn * samples);
                (0..bn * samples).map(|j| q[(j % samples) * bn + j / samples]).collect()
            },
        );
        let q_mu = score_rows(batch.obs.clone(), &mu, bn);
        let mut kept = 0usize;
        for r in 0..bn {
            if q_mu[r] >= found[r] {
                target[r * a..(r + 1) * a].copy_from_slice(&mu[r * a..(r + 1) * a]);
                kept += 1;
            }
        }
        m.insert(
            "search_gain".into(),
            (0..bn).map(|r| (found[r] - q_mu[r]).max(0.0) as f64).sum::<f64>() / bn as f64,
        );
        m.insert("search_kept_actor".into(), kept as f64 / bn as f64);

        // 3. Actor: imitate the searched action, maximize Q_1, keep the pre-tanh output small.
        let pre = nets.actor.forward(obs(&dev));
        let pi = pre.clone().tanh();
        let q_pi = nets.critic.heads[0]
            .clone()
            .no_grad()
            .forward(Tensor::cat(vec![obs(&dev), pi.clone()], 1))
            .mean();
        let imitation = (pi - tensor2(target, bn, a, &dev)).square().mean();
        m.insert("imitation_loss".into(), imitation.clone().into_scalar::<f32>() as f64);
        m.insert("q_policy".into(), q_pi.clone().into_scalar::<f32>() as f64);
        let actor_loss = imitation * cfg.mixing - q_pi * (1.0 - cfg.mixing) + pre.square().mean() * 1e-3;
        m.insert("actor_loss".into(), actor_loss.clone().into_scalar::<f32>() as f64);
        nets.actor = self.actor_opt.step(nets.actor, actor_loss);
        self.policy.invalidate();

        // 4. Targets.
        nets.target_actor = polyak_update(nets.target_actor, &nets.actor, cfg.tau)?;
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
        self.policy.deployed_weights(&self.nets().actor, self.a)
    }

    fn set_exploration(&mut self, on: bool) {
        self.policy.set_exploration(on);
    }

    fn optimizers(&self) -> Vec<&Adam> {
        vec![&self.critic_opt, &self.actor_opt]
    }

    fn optimizers_mut(&mut self) -> Vec<&mut Adam> {
        vec![&mut self.critic_opt, &mut self.actor_opt]
    }

    fn save(&self, path: &Path) -> Result<()> {
        checkpoint::save(self.nets(), "omar", &self.spec, &self.cfg, self.device_kind, path)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let fresh = build_nets(&self.cfg, self.n, self.o, self.a, 0, &self.train_device)?;
        self.nets = Some(checkpoint::load(fresh, "omar", &self.spec, path)?);
        self.policy.invalidate();
        Ok(())
    }
}
