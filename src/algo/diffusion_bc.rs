//! Diffusion BC (appendix F, "Diffusion BC"): per-agent DDPM policies (Ho et al., 2020)
//! `ε_φ(o_i, x_k, emb(k))` that predict the Gaussian noise added to the dataset's action,
//! and act by ancestral sampling from `x_K ~ N(0, I)` through all K = 200 denoising steps
//! (the paper's "Gaussian diffusion scheduler with 200 timesteps").
//!
//! * **Schedule**: cosine (Nichol & Dhariwal, 2021), `ᾱ(k) = f(k) / f(0)`,
//!   `f(k) = cos²((k/K + s) / (1 + s) · π/2)`, `s = 0.008`, `β_k = min(1 − ᾱ(k+1)/ᾱ(k), 0.999)`,
//!   as MADiff (a baseline of the paper) configures diffusers' DDPM scheduler
//!   (`squaredcos_cap_v2`, `clip_sample`, the default posterior variance).
//!   A linear schedule at K = 200 (β from 1e-4 to 0.02, Ho et al.'s values for K = 1000)
//!   would end at `ᾱ_K ≈ e^{-2} ≈ 0.14`, far from pure noise; the cosine one ends at
//!   `ᾱ_{K−1} ≈ 6e-8`.
//! * **Step embedding**: the step index k (0-based: k = 0 is the least noisy) enters the
//!   MLP as a 16-dimensional sinusoidal embedding `[sin(k ω_j), cos(k ω_j)]`,
//!   `ω_j = 10000^{−j/(8−1)}`, j = 0, …, 7, concatenated to `[o_i, x_k]`: the `t_dim = 16`
//!   embedding of Diffusion-QL's MLP denoiser, without its extra time MLP (the 512x4 MLP
//!   takes the features directly).
//! * **Loss**: ε-prediction, `‖ε_φ(o_i, √ᾱ_k a_i + √(1−ᾱ_k) ε, emb(k)) − ε‖²` averaged
//!   over rows and dimensions, k uniform on {0, …, K−1} per row.
//! * **Sampling**: ancestral, through the posterior `q(x_{k−1} | x_k, x̂_0)` with the
//!   predicted `x̂_0 = (x_k − √(1−ᾱ_k) ε̂) / √ᾱ_k` clipped to the action box [-1, 1]
//!   (`clip_sample` / `clip_denoised` of MADiff, Diffuser, Diffusion-QL; without it the
//!   first steps, where `1/√α_k` reaches 31, blow up) and the posterior variance `β̃_k`.
//!   `β̃_0 = 0`, so the last step returns the clipped `x̂_0` itself.
//!
//! **Noise**: [`Algorithm::act`] is a deterministic function of its inputs: agent i's noise
//! (`noise_dim` = K·A values) is `x_K` followed by the fresh noise of steps K−1, …, 1
//! (step 0 draws none).
//!
//! Discrete actions follow the appendix ("one-hot vectors, diffusion in the relaxed
//! continuous space"): the chain denoises the one-hot action and the agent takes the
//! argmax of the result over its legal actions.
use super::nets::{
    AgentMlp, Sharing, check_action_spaces, check_batch, normal, output_to_action, pad_observations,
    padded_agent_obs, tensor2, to_vec,
};
use super::{Algorithm, Metrics, checkpoint};
use crate::data::batch::Batch;
use crate::env::{Action, EnvSpec};
use crate::nn::{Adam, AdamSettings, DeviceKind, InferenceMlp, Matmul, MlpConfig};
use anyhow::{Result, ensure};
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::path::Path;

/// Every hyperparameter of Diffusion BC with its default (appendix F: 512x4 MLPs, 200
/// DDPM steps; the schedule and embedding as in the module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DiffusionBcConfig {
    /// Hidden sizes of every MLP (appendix F: [512, 512, 512, 512]).
    pub hidden: Vec<usize>,
    /// LayerNorm in the policy's hidden layers (off).
    pub layer_norm: bool,
    /// Every network's Adam (appendix G.4: lr 3e-4, ε 1e-5).
    pub adam: AdamSettings,
    /// One network shared by all agents with a one-hot agent id (the default, as the reference
    /// implementations), or one network per agent.
    pub sharing: Sharing,
    /// Denoising steps K.
    pub diffusion_steps: usize,
    /// Width of the sinusoidal step embedding (even, at least 4).
    pub time_embedding_dim: usize,
    /// Offset s of the cosine schedule (keeps β_0 from vanishing).
    pub cosine_offset: f64,
    /// Cap on every β_k (the last one would be 1).
    pub max_beta: f64,
    /// Matrix products of the Dense layers in training: `f32`, or `bf16` on the CPU's bf16
    /// engine, AMX or AVX-512 BF16 (f32 accumulation and f32 weights; f32 where it has
    /// neither).
    pub matmul: Matmul,
    /// The noise inputs at evaluation: `fresh` at every step, `fixed` (one draw reused),
    /// or `zero`.
    pub eval_noise: super::EvalNoise,
}

impl Default for DiffusionBcConfig {
    fn default() -> Self {
        DiffusionBcConfig {
            hidden: vec![512, 512, 512, 512],
            layer_norm: false,
            adam: AdamSettings::default(),
            sharing: Sharing::Shared,
            diffusion_steps: 200,
            time_embedding_dim: 16,
            cosine_offset: 0.008,
            max_beta: 0.999,
            matmul: Matmul::F32,
            eval_noise: super::EvalNoise::Fresh,
        }
    }
}

impl DiffusionBcConfig {
    pub fn validate(&self) -> Result<()> {
        ensure!(
            !self.hidden.is_empty() && self.hidden.iter().all(|&h| h > 0),
            "hidden sizes must be positive"
        );
        ensure!(self.diffusion_steps >= 1, "diffusion_steps must be at least 1");
        ensure!(
            self.time_embedding_dim >= 4 && self.time_embedding_dim.is_multiple_of(2),
            "time_embedding_dim must be even and at least 4, got {}",
            self.time_embedding_dim
        );
        ensure!(self.cosine_offset > 0.0, "cosine_offset must be > 0");
        ensure!(self.max_beta > 0.0 && self.max_beta < 1.0, "max_beta must be in (0, 1)");
        Ok(())
    }

    fn net(&self, o: usize, a: usize) -> MlpConfig {
        // Input [o_i, x_k, emb(k)], output ε̂.
        MlpConfig::new(o + a + self.time_embedding_dim, &self.hidden, a, self.layer_norm)
            .with_matmul(self.matmul)
    }
}

/// `[sin(k ω_0), …, sin(k ω_{h−1}), cos(k ω_0), …, cos(k ω_{h−1})]`, `h = dim / 2`,
/// `ω_j = 10000^{−j/(h−1)}` (the transformer position encoding, as DDPM denoisers use it).
pub fn sinusoidal_embedding(k: usize, dim: usize) -> Vec<f32> {
    let h = dim / 2;
    let freqs = (0..h).map(|j| (-(10000f64.ln()) * j as f64 / (h - 1) as f64).exp());
    let angles: Vec<f64> = freqs.map(|w| k as f64 * w).collect();
    angles.iter().map(|x| x.sin() as f32).chain(angles.iter().map(|x| x.cos() as f32)).collect()
}

/// The coefficients of reverse step k (f32, as the networks compute).
#[derive(Clone, Copy, Debug)]
struct ReverseStep {
    /// `√ᾱ_k` and `√(1 − ᾱ_k)`: `x̂_0 = (x_k − √(1−ᾱ_k) ε̂) / √ᾱ_k`.
    sqrt_alpha_bar: f32,
    sqrt_one_minus_alpha_bar: f32,
    /// Posterior mean `c_0 x̂_0 + c_k x_k` (Ho et al. eq. 7).
    x0_coef: f32,
    xk_coef: f32,
    /// Posterior standard deviation `√β̃_k` (0 at k = 0).
    sigma: f32,
}

/// A DDPM noise schedule: `β_k` and `ᾱ_k = Π_{j≤k} (1 − β_j)` for k = 0..K.
#[derive(Clone, Debug, PartialEq)]
pub struct DdpmSchedule {
    pub betas: Vec<f64>,
    pub alpha_bars: Vec<f64>,
}

impl DdpmSchedule {
    /// The cosine schedule of Nichol & Dhariwal (2021); see the module docs.
    pub fn cosine(steps: usize, offset: f64, max_beta: f64) -> Self {
        let f = |k: usize| {
            ((k as f64 / steps as f64 + offset) / (1.0 + offset) * std::f64::consts::FRAC_PI_2).cos().powi(2)
        };
        let betas: Vec<f64> = (0..steps).map(|k| (1.0 - f(k + 1) / f(k)).min(max_beta)).collect();
        let alpha_bars = betas
            .iter()
            .scan(1.0, |ab, b| {
                *ab *= 1.0 - b;
                Some(*ab)
            })
            .collect();
        DdpmSchedule { betas, alpha_bars }
    }

    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    fn reverse_steps(&self) -> Vec<ReverseStep> {
        (0..self.steps())
            .map(|k| {
                let (beta, ab) = (self.betas[k], self.alpha_bars[k]);
                let ab_prev = if k == 0 { 1.0 } else { self.alpha_bars[k - 1] };
                ReverseStep {
                    sqrt_alpha_bar: ab.sqrt() as f32,
                    sqrt_one_minus_alpha_bar: (1.0 - ab).sqrt() as f32,
                    x0_coef: (ab_prev.sqrt() * beta / (1.0 - ab)) as f32,
                    xk_coef: ((1.0 - beta).sqrt() * (1.0 - ab_prev) / (1.0 - ab)) as f32,
                    sigma: (beta * (1.0 - ab_prev) / (1.0 - ab)).sqrt() as f32,
                }
            })
            .collect()
    }
}

pub struct DiffusionBc {
    cfg: DiffusionBcConfig,
    spec: EnvSpec,
    device_kind: DeviceKind,
    train_device: Device,
    infer_device: Device,
    /// ε_φ(o_i, x_k, emb(k)).
    denoiser: Option<AgentMlp>,
    opt: Adam,
    deploy: RefCell<Option<AgentMlp>>,
    schedule: DdpmSchedule,
    reverse: Vec<ReverseStep>,
    /// `[K, time_embedding_dim]`: emb(k) for every step.
    embeddings: Vec<f32>,
    n: usize,
    o: usize,
    a: usize,
    discrete: bool,
}

impl DiffusionBc {
    pub fn new(spec: &EnvSpec, cfg: DiffusionBcConfig, device_kind: DeviceKind, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let discrete = check_action_spaces(spec)?;
        let (n, o, a) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        let train_device = device_kind.autodiff_device();
        let denoiser = AgentMlp::new(cfg.sharing, n, &cfg.net(o, a), seed, &train_device)?;
        let schedule = DdpmSchedule::cosine(cfg.diffusion_steps, cfg.cosine_offset, cfg.max_beta);
        let embeddings =
            (0..cfg.diffusion_steps).flat_map(|k| sinusoidal_embedding(k, cfg.time_embedding_dim)).collect();
        Ok(DiffusionBc {
            opt: Adam::new(&cfg.adam),
            reverse: schedule.reverse_steps(),
            schedule,
            embeddings,
            cfg,
            spec: spec.clone(),
            device_kind,
            train_device,
            infer_device: device_kind.device(),
            denoiser: Some(denoiser),
            deploy: RefCell::new(None),
            n,
            o,
            a,
            discrete,
        })
    }

    pub fn schedule(&self) -> &DdpmSchedule {
        &self.schedule
    }

    fn denoiser(&self) -> &AgentMlp {
        self.denoiser.as_ref().expect("denoiser present outside update")
    }

    fn with_deploy<R>(&self, f: impl FnOnce(&AgentMlp) -> R) -> R {
        f(self.deploy.borrow_mut().get_or_insert_with(|| self.denoiser().valid()))
    }

    fn embedding(&self, k: usize) -> &[f32] {
        let e = self.cfg.time_embedding_dim;
        &self.embeddings[k * e..(k + 1) * e]
    }

    /// Ancestral sampling of `rows` independent chains on the inference device. `eps` maps
    /// `[rows, O + A + E]` inputs to ε̂; `obs` is `[rows, O]`, `noise` `[rows, K·A]` (per
    /// row: x_K, then the noise of steps K−1, …, 1). Returns the denoised `[rows, A]`.
    fn denoise(
        &self,
        eps: impl Fn(Tensor<2>) -> Tensor<2>,
        obs: Vec<f32>,
        noise: Vec<f32>,
        rows: usize,
    ) -> Vec<f32> {
        let (o, a, steps, e) = (self.o, self.a, self.cfg.diffusion_steps, self.cfg.time_embedding_dim);
        let d = &self.infer_device;
        let cond = tensor2(obs, rows, o, d);
        let noise = tensor2(noise, rows, steps * a, d);
        let mut x = noise.clone().narrow(1, 0, a);
        for k in (0..steps).rev() {
            let r = self.reverse[k];
            let emb = tensor2(self.embedding(k).repeat(rows), rows, e, d);
            let eps_hat = eps(Tensor::cat(vec![cond.clone(), x.clone(), emb], 1));
            let x0 = ((x.clone() - eps_hat * r.sqrt_one_minus_alpha_bar) / r.sqrt_alpha_bar).clamp(-1.0, 1.0);
            x = x0 * r.x0_coef + x * r.xk_coef;
            if k > 0 {
                x = x + noise.clone().narrow(1, (steps - k) * a, a) * r.sigma;
            }
        }
        to_vec(x)
    }

    /// `samples` draws of agent `agent`'s policy at observation `obs`: `[samples, A]` flat
    /// (the clipped denoised action, or its one-hot relaxation for discrete spaces).
    pub fn sample(&self, agent: usize, obs: &[f64], samples: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
        let cond = pad_observations(&[obs.to_vec()], self.o).repeat(samples);
        let noise = normal(rng, samples * self.noise_dim(agent));
        self.with_deploy(|net| self.denoise(|x| net.forward_agent(agent, x), cond, noise, samples))
    }

    /// Agent `agent`'s DDPM policy on the lean batch-1 path ([`InferenceMlp`]),
    /// numerically the same chain as [`Algorithm::act`].
    pub fn deployed_policy(&self, agent: usize) -> Result<DeployedDiffusion> {
        ensure!(agent < self.n, "agent {agent} out of range ({} agents)", self.n);
        let net = self.denoiser();
        let shared = net.shared();
        let (o, a, e) = (self.o, self.a, self.cfg.time_embedding_dim);
        let mut input = vec![0.0f32; o + a + e + if shared { self.n } else { 0 }];
        if shared {
            input[o + a + e + agent] = 1.0;
        }
        Ok(DeployedDiffusion {
            net: InferenceMlp::from_mlp(&net.nets[if shared { 0 } else { agent }]),
            input,
            x: vec![0.0; a],
            reverse: self.reverse.clone(),
            embeddings: self.embeddings.clone(),
            o,
            a,
            e,
        })
    }
}

impl Algorithm for DiffusionBc {
    fn name(&self) -> &str {
        "diffusion-bc"
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn eval_noise(&self) -> super::EvalNoise {
        self.cfg.eval_noise
    }

    fn update(&mut self, batch: &Batch, rng: &mut ChaCha8Rng) -> Result<Metrics> {
        check_batch(batch, self.n, self.o, self.a, self.discrete, &self.spec.id)?;
        let (n, o, a, b, e) = (self.n, self.o, self.a, batch.size, self.cfg.time_embedding_dim);
        let rows = b * n;
        let dev = &self.train_device;
        // Forward process q(x_k | a) at a uniform step per row (each agent's chain is its own).
        let ks: Vec<usize> = (0..rows).map(|_| rng.random_range(0..self.cfg.diffusion_steps)).collect();
        let eps = normal(rng, rows * a);
        let coef = |f: fn(&ReverseStep) -> f32| -> Tensor<2> {
            tensor2(ks.iter().map(|&k| f(&self.reverse[k])).collect(), rows, 1, dev)
        };
        let eps_t = tensor2(eps, rows, a, dev);
        let xk = tensor2(batch.actions.clone(), rows, a, dev) * coef(|r| r.sqrt_alpha_bar)
            + eps_t.clone() * coef(|r| r.sqrt_one_minus_alpha_bar);
        let emb = tensor2(ks.iter().flat_map(|&k| self.embedding(k).to_vec()).collect(), rows, e, dev);
        let net = self.denoiser.take().expect("denoiser present");
        let input = Tensor::cat(vec![tensor2(batch.obs.clone(), rows, o, dev), xk, emb], 1);
        let loss = (net.forward(input) - eps_t).square().mean();
        let value = loss.clone().into_scalar::<f32>() as f64;
        self.denoiser = Some(self.opt.step(net, loss));
        *self.deploy.borrow_mut() = None;
        Ok(Metrics::from([("diffusion_loss".to_string(), value)]))
    }

    fn act(&self, agent: usize, obs: &[f32], noise: &[f32], legal: Option<&[bool]>) -> Result<Action> {
        let (o, want) = (self.o, self.noise_dim(agent));
        let padded = padded_agent_obs(&self.spec, agent, obs, o)?;
        ensure!(
            noise.len() == want,
            "agent {agent} noise has {} values, expected {want} (x_K and {} steps of {} each)",
            noise.len(),
            self.cfg.diffusion_steps - 1,
            self.a
        );
        let row =
            self.with_deploy(|net| self.denoise(|x| net.forward_agent(agent, x), padded, noise.to_vec(), 1));
        output_to_action(&self.spec, agent, &row, legal)
    }

    fn act_all(
        &self,
        obs: &[Vec<f64>],
        legal: &[Option<Vec<bool>>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Action>> {
        let (n, a) = (self.n, self.a);
        ensure!(obs.len() == n, "expected {n} observations, got {}", obs.len());
        let noise = normal(rng, n * self.noise_dim(0));
        // One batch of N chains; chain i depends only on o_i and its own noise row.
        let out =
            self.with_deploy(|net| self.denoise(|x| net.forward(x), pad_observations(obs, self.o), noise, n));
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
        self.cfg.diffusion_steps * self.a
    }

    fn optimizers(&self) -> Vec<&crate::nn::Adam> {
        vec![&self.opt]
    }

    fn optimizers_mut(&mut self) -> Vec<&mut crate::nn::Adam> {
        vec![&mut self.opt]
    }

    fn save(&self, path: &Path) -> Result<()> {
        checkpoint::save(self.denoiser(), "diffusion-bc", &self.spec, &self.cfg, self.device_kind, path)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let fresh =
            AgentMlp::new(self.cfg.sharing, self.n, &self.cfg.net(self.o, self.a), 0, &self.train_device)?;
        self.denoiser = Some(checkpoint::load(fresh, "diffusion-bc", &self.spec, path)?);
        *self.deploy.borrow_mut() = None;
        Ok(())
    }
}

/// One agent's DDPM policy on the lean inference path: K reverse steps of
/// [`InferenceMlp`] with the input buffer `[o_i, x_k, emb(k), id]` preallocated.
pub struct DeployedDiffusion {
    net: InferenceMlp,
    input: Vec<f32>,
    x: Vec<f32>,
    reverse: Vec<ReverseStep>,
    embeddings: Vec<f32>,
    o: usize,
    a: usize,
    e: usize,
}

impl DeployedDiffusion {
    /// The denoised action for `obs` (zero-padded) and `noise` (K·A values, laid out as
    /// for [`Algorithm::act`]): clipped to [-1, 1], a one-hot relaxation if discrete.
    pub fn sample(&mut self, obs: &[f32], noise: &[f32]) -> &[f32] {
        let (o, a, e, steps) = (self.o, self.a, self.e, self.reverse.len());
        assert_eq!(noise.len(), steps * a, "DeployedDiffusion noise length");
        self.input[..obs.len()].copy_from_slice(obs);
        self.input[obs.len()..o].fill(0.0);
        self.x.copy_from_slice(&noise[..a]);
        for k in (0..steps).rev() {
            let r = self.reverse[k];
            self.input[o..o + a].copy_from_slice(&self.x);
            self.input[o + a..o + a + e].copy_from_slice(&self.embeddings[k * e..(k + 1) * e]);
            let eps_hat = self.net.forward(&self.input);
            for j in 0..a {
                let x = self.x[j];
                let x0 = ((x - eps_hat[j] * r.sqrt_one_minus_alpha_bar) / r.sqrt_alpha_bar).clamp(-1.0, 1.0);
                self.x[j] = x0 * r.x0_coef + x * r.xk_coef;
                if k > 0 {
                    self.x[j] += noise[(steps - k) * a + j] * r.sigma;
                }
            }
        }
        &self.x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sinusoidal_embedding_by_hand() {
        let zero = sinusoidal_embedding(0, 16);
        assert_eq!(zero, [vec![0.0; 8], vec![1.0; 8]].concat());
        // ω_0 = 1, ω_1 = 10000^{-1/7} = 0.268270, ω_7 = 1e-4.
        let one = sinusoidal_embedding(1, 16);
        let close = |x: f32, y: f64| (x as f64 - y).abs() < 1e-6;
        assert!(close(one[0], 0.841_470_98) && close(one[8], 0.540_302_31), "{one:?}");
        assert!(close(one[7], 1e-4) && close(one[15], 1.0));
        assert!(close(sinusoidal_embedding(3, 16)[1], 0.720_698_06));
    }

    #[test]
    fn cosine_schedule_by_hand() {
        let s = DdpmSchedule::cosine(200, 0.008, 0.999);
        assert_eq!(s.steps(), 200);
        // ᾱ_0 = f(1)/f(0) = cos²((1/200 + s)/(1 + s) π/2) / cos²(s/(1 + s) π/2).
        assert!((s.alpha_bars[0] - 0.999_745_027_36).abs() < 1e-10, "{}", s.alpha_bars[0]);
        assert!((s.betas[0] - 2.549_726_364e-4).abs() < 1e-12);
        // Half-way the signal is about half gone; f(200) = 0, so the last β is the cap
        // and ᾱ_199 = 0.001 · f(199)/f(0).
        assert!((s.alpha_bars[99] - 0.493_843_590).abs() < 1e-8, "{}", s.alpha_bars[99]);
        assert_eq!(s.betas[199], 0.999);
        assert!((s.alpha_bars[199] / 6.071_799_31e-8 - 1.0).abs() < 1e-7, "{}", s.alpha_bars[199]);
        assert!(s.betas[..199].iter().all(|&b| b < 0.999) && s.betas.windows(2).all(|w| w[0] < w[1]));
        // The last reverse step (k = 0) is deterministic and returns x̂_0 itself.
        let r = s.reverse_steps();
        assert!((r[0].x0_coef - 1.0).abs() < 1e-6 && r[0].xk_coef == 0.0 && r[0].sigma == 0.0, "{:?}", r[0]);
        // Posterior variance β̃_k ≤ β_k.
        assert!(r.iter().zip(&s.betas).all(|(r, &b)| (r.sigma as f64).powi(2) <= b * (1.0 + 1e-6)));
    }
}
