//! MAC-Flow (paper Algorithm 1): a joint flow-matching policy over all agents' actions
//! (Stage I), individual critics trained under IGM with a mean mixer, and one-step
//! per-agent policies distilled from the joint flow while maximizing Q_tot (Stage II).
//! At deployment agent i acts with `μ_wi(o_i, z_i)` alone: one forward pass of its own
//! observation.
//!
//! One [`MacFlow`] update on a batch runs Algorithm 1's three steps:
//! 1. **flow BC** (eq. 6, `eq: flowMABC`) on the joint observation and joint action
//!    (`flow = individual`: per-agent flows, the ablation of appendix H.1);
//! 2. **critic**: TD on `Q_tot = mean_i Q_θi(o_i, a_i)` with next joint actions sampled
//!    from the joint flow by Euler integration (Algorithm 2; `td_actions = one_step` takes
//!    them from the one-step policies instead, as the authors' released code does);
//!    twin critics combined by their mean; Polyak-averaged targets;
//! 3. **distillation with Q maximization** (eq. 9, `eq: distill`), with the *same* noise z
//!    in both terms, which is what makes the W2 bound of Proposition 4.2 (eq. 8) hold: the
//!    square root of the distillation term bounds W2(π_w, π_φ) and is logged as
//!    `w2_upper_bound`.
//!
//! The parts: [`config`] (every hyperparameter and its default), [`networks`] (the
//! networks and their evaluation), [`losses`] (each step's loss, with its equation), and
//! `schedule` (the order of the steps, the cores they run on, the Adam steps).
//!
//! Discrete actions (appendix E): the flow runs on one-hot actions; the one-step head
//! outputs logits; distillation is the cross-entropy against the argmax of the
//! Euler-integrated flow; Q guidance is the expected Q under the head's softmax (the
//! critic gives Q for every action), with illegal actions masked before the softmax.
//!
//! Equation numbers count the numbered displays of the paper's LaTeX source
//! (`../shared/paper`): (2) the TD loss, (6) joint flow BC, (8) the W2 bound, (9) the full
//! Stage II objective.
//!
//! Choices where the paper is silent, made as its users would expect:
//! * TD is taken on the mixed value (`mean_i r_i + γ mean_i Q̄_i`), as value decomposition
//!   with a mixer does (VDN); with MA-MuJoCo's shared reward it equals per-agent TD on
//!   the mean.
//! * Flow BC averages over rows and action dimensions (as FQL); distillation averages over
//!   rows and sums over agents and action dimensions, as eq. (9) is written; the Q term is
//!   normalized by `1 / mean|Q_tot|` (stop-gradient), as in FQL.
//! * Actor networks have no LayerNorm by default (FQL's default); every critic has it.
pub mod config;
pub mod losses;
pub mod networks;
mod schedule;

pub use config::{ActorQ, CriticKind, DistillReduction, FlowKind, MacFlowConfig, TdActions};
pub use networks::{Critic, Flow, MacFlowNets};

use super::nets::{
    check_action_spaces, check_batch, normal, output_to_action, pad_observations, padded_agent_obs, tensor2,
    to_vec,
};
use super::phases::PhaseTimes;
use super::{Algorithm, Metrics, checkpoint};
use crate::data::batch::Batch;
use crate::env::{Action, EnvSpec};
use crate::nn::{Adam, DeviceKind};
use anyhow::{Context, Result, bail, ensure};
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use networks::{Ctx, Shape};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use schedule::Optimizers;
use std::cell::RefCell;
use std::path::Path;

pub struct MacFlow {
    cfg: MacFlowConfig,
    spec: EnvSpec,
    shape: Shape,
    device_kind: DeviceKind,
    train_device: Device,
    infer_device: Device,
    nets: Option<MacFlowNets>,
    flow_opt: Adam,
    critic_opt: Adam,
    actor_opt: Adam,
    /// Inference copies (no autodiff), rebuilt after each update when first needed.
    deploy: RefCell<Option<MacFlowNets>>,
    updates: u64,
    /// Wall time per phase of `update`, once [`MacFlow::record_phases`] is called.
    phases: Option<PhaseTimes>,
}

impl MacFlow {
    pub fn new(spec: &EnvSpec, cfg: MacFlowConfig, device_kind: DeviceKind, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let discrete = check_action_spaces(spec)?;
        if discrete && cfg.critic == CriticKind::Centralized {
            bail!("the centralized-critic ablation is implemented for continuous actions only");
        }
        let shape = Shape { n: spec.n_agents(), o: spec.max_obs_dim(), a: spec.max_action_width(), discrete };
        let train_device = device_kind.autodiff_device();
        let nets = MacFlowNets::build(&cfg, shape, seed, &train_device)?;
        Ok(MacFlow {
            flow_opt: Adam::new(&cfg.adam),
            critic_opt: Adam::new(&cfg.adam),
            actor_opt: Adam::new(&cfg.adam),
            cfg,
            spec: spec.clone(),
            shape,
            device_kind,
            train_device,
            infer_device: device_kind.device(),
            nets: Some(nets),
            deploy: RefCell::new(None),
            phases: None,
            updates: 0,
        })
    }

    pub fn config(&self) -> &MacFlowConfig {
        &self.cfg
    }

    fn ctx(&self) -> Ctx<'_> {
        Ctx { shape: self.shape, cfg: &self.cfg, train: &self.train_device, infer: &self.infer_device }
    }

    fn nets(&self) -> &MacFlowNets {
        self.nets.as_ref().expect("networks present outside update")
    }

    /// Runs `f` with the inference (no-autodiff) copy of the networks.
    fn with_deploy<R>(&self, f: impl FnOnce(&MacFlowNets) -> R) -> R {
        let mut cache = self.deploy.borrow_mut();
        let nets = cache.get_or_insert_with(|| self.nets().valid());
        f(nets)
    }

    /// `samples` draws of the joint flow μ_φ(o, z) at the joint observation `obs`
    /// (padded per agent): `[samples, N, A]` flat; discrete flows give the integrated
    /// one-hot relaxation, whose per-agent argmax is the action.
    pub fn sample_joint_flow(&self, obs: &[Vec<f64>], samples: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
        let Shape { n, o, a, .. } = self.shape;
        let flat = pad_observations(obs, o).repeat(samples);
        let z = normal(rng, samples * n * a);
        self.with_deploy(|nets| self.ctx().sample_flow(nets, &flat, z, samples))
    }

    /// `samples` draws of agent `agent`'s one-step policy μ_wi(o_i, z_i): `[samples, A]`
    /// flat (actions, or logits for discrete spaces).
    pub fn sample_one_step(
        &self,
        agent: usize,
        obs: &[f64],
        samples: usize,
        rng: &mut ChaCha8Rng,
    ) -> Vec<f32> {
        let Shape { o, a, .. } = self.shape;
        let d = &self.infer_device;
        let mut x = vec![0.0f32; samples * o];
        for s in 0..samples {
            for (j, &v) in obs.iter().enumerate() {
                x[s * o + j] = v as f32;
            }
        }
        let z = normal(rng, samples * a);
        self.with_deploy(|nets| {
            let input = Tensor::cat(vec![tensor2(x, samples, o, d), tensor2(z, samples, a, d)], 1);
            to_vec(nets.one_step_policy.forward_agent(agent, input))
        })
    }

    /// The two mappings of Proposition 4.2 driven by the *same* joint noise: for `b` joint
    /// observations `obs` (`[B, N, O]` flat, padded) and noise `z` (`[B, N, A]`), the joint
    /// flow μ_φ(o, z) (as [`Self::sample_joint_flow`] gives it) and the factorized one-step
    /// outputs μ_w(o, z) = [μ_wi(o_i, z_i)]_i, each `[B, N, A]` flat. The one-step outputs
    /// are raw (before the deployment clip, or logits), as eq. (9)'s distillation term
    /// sees them. Since the z_i are independent, the second is a sample of π_w itself.
    pub fn joint_and_factorized(&self, obs: &[f32], z: &[f32], b: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        let Shape { n, o, a, .. } = self.shape;
        ensure!(obs.len() == b * n * o, "expected {b} x {n} x {o} observation values, got {}", obs.len());
        ensure!(z.len() == b * n * a, "expected {b} x {n} x {a} noise values, got {}", z.len());
        ensure!(self.cfg.distill, "without distillation there are no one-step policies");
        Ok(self.with_deploy(|nets| {
            (
                self.ctx().sample_flow(nets, obs, z.to_vec(), b),
                self.ctx().one_step_outputs(nets, obs, z, b * n),
            )
        }))
    }

    /// Q_tot(o, a) from the online critics (twin mean; IGM: the mean mixer over agents),
    /// the value the one-step policies maximize in eq. (9), and its gradient ∇_a Q_tot
    /// with respect to the joint action, by autodiff. `obs` is `[B, N, O]` flat, `actions`
    /// `[B, N, A]` (continuous spaces only). Rows are independent (LayerNorm normalizes
    /// each row on its own), so the gradient of Σ_b Q_tot is every row's own gradient.
    /// Returns (`[B]`, `[B, N, A]`).
    pub fn q_tot_action_grad(&self, obs: &[f32], actions: &[f32], b: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        let Shape { n, o, a, discrete } = self.shape;
        ensure!(!discrete, "∇_a Q_tot needs continuous actions ({} is discrete)", self.spec.id);
        ensure!(obs.len() == b * n * o, "expected {b} x {n} x {o} observation values, got {}", obs.len());
        ensure!(actions.len() == b * n * a, "expected {b} x {n} x {a} action values, got {}", actions.len());
        let dev = &self.train_device;
        let nets = self.nets();
        let act = tensor2(actions.to_vec(), b * n, a, dev).require_grad();
        let q_tot = match &nets.critic {
            Critic::Igm(critic) => critic
                .forward_mean(Tensor::cat(vec![tensor2(obs.to_vec(), b * n, o, dev), act.clone()], 1))
                .reshape([b, n])
                .mean_dim(1),
            Critic::Central(critic) => critic.forward_mean(Tensor::cat(
                vec![tensor2(obs.to_vec(), b, n * o, dev), act.clone().reshape([b, n * a])],
                1,
            )),
        };
        let grads = q_tot.clone().sum().backward();
        let grad = act.grad(&grads).context("no gradient reached the actions")?;
        Ok((to_vec(q_tot.detach()), to_vec(grad)))
    }

    /// Agent `agent`'s deployed one-step policy on the lean batch-1 inference path
    /// ([`crate::nn::InferenceMlp`]), numerically the same network as [`Algorithm::act`].
    pub fn deployed_policy(&self, agent: usize) -> Result<super::deploy::AgentPolicy> {
        super::deploy::AgentPolicy::owning(&self.deployed_weights()?, &self.spec, agent)
    }

    /// One Euler rollout of the joint flow (Algorithm 2) for a batch of `b` joint
    /// observations: the unit of work the TD target and the distillation target cost.
    /// Starts summing the wall time of each phase of [`Algorithm::update`] (benchmarks).
    pub fn record_phases(&mut self) {
        self.phases = Some(PhaseTimes::default());
    }

    /// The phase times since [`record_phases`](Self::record_phases).
    pub fn phase_times(&self) -> Option<&PhaseTimes> {
        self.phases.as_ref()
    }

    pub fn time_flow_rollout(&self, b: usize, rng: &mut ChaCha8Rng) -> std::time::Duration {
        let Shape { n, o, a, .. } = self.shape;
        let obs = vec![0.1f32; b * n * o];
        let z = normal(rng, b * n * a);
        let nets = self.nets().valid();
        let t0 = std::time::Instant::now();
        let out = self.ctx().sample_flow(&nets, &obs, z, b);
        let elapsed = t0.elapsed();
        assert_eq!(out.len(), b * n * a);
        elapsed
    }
}

impl Algorithm for MacFlow {
    fn name(&self) -> &str {
        "macflow"
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn eval_noise(&self) -> super::EvalNoise {
        self.cfg.eval_noise
    }

    fn batch_window(&self) -> Option<usize> {
        self.cfg.batch_window
    }

    fn update(&mut self, batch: &Batch, rng: &mut ChaCha8Rng) -> Result<Metrics> {
        let Shape { n, o, a, discrete } = self.shape;
        check_batch(batch, n, o, a, discrete, &self.spec.id)?;
        let nets = self.nets.take().expect("networks present");
        let ctx =
            Ctx { shape: self.shape, cfg: &self.cfg, train: &self.train_device, infer: &self.infer_device };
        let opt =
            Optimizers { flow: &mut self.flow_opt, critic: &mut self.critic_opt, actor: &mut self.actor_opt };
        let (nets, m, laps) = schedule::update(ctx, nets, opt, batch, rng, self.phases.is_some())?;
        if let Some(p) = &mut self.phases {
            p.add(laps);
        }
        self.nets = Some(nets);
        *self.deploy.borrow_mut() = None;
        self.updates += 1;
        Ok(m)
    }

    fn act(&self, agent: usize, obs: &[f32], noise: &[f32], legal: Option<&[bool]>) -> Result<Action> {
        let Shape { o, a, .. } = self.shape;
        let padded = padded_agent_obs(&self.spec, agent, obs, o)?;
        ensure!(self.cfg.distill, "without distillation the joint flow acts (centralized): use act_all");
        ensure!(noise.len() == a, "agent {agent} noise has {} values, expected {a}", noise.len());
        let d = &self.infer_device;
        let out = self.with_deploy(|nets| {
            let x = Tensor::cat(vec![tensor2(padded, 1, o, d), tensor2(noise.to_vec(), 1, a, d)], 1);
            to_vec(nets.one_step_policy.forward_agent(agent, x))
        });
        output_to_action(&self.spec, agent, &out, legal)
    }

    fn act_all(
        &self,
        obs: &[Vec<f64>],
        legal: &[Option<Vec<bool>>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Action>> {
        let Shape { n, o, a, discrete } = self.shape;
        ensure!(obs.len() == n, "expected {n} observations, got {}", obs.len());
        let flat = pad_observations(obs, o);
        let z = normal(rng, n * a);
        // Rows are independent: agent i's row depends only on o_i and z_i.
        let out = self.with_deploy(|nets| {
            if self.cfg.distill {
                self.ctx().one_step_outputs(nets, &flat, &z, n)
            } else {
                self.ctx().sample_flow(nets, &flat, z.clone(), 1)
            }
        });
        (0..n)
            .map(|i| {
                let row = &out[i * a..(i + 1) * a];
                if discrete {
                    let ok = |k: usize| legal.get(i).and_then(|l| l.as_ref()).is_none_or(|m| m[k]);
                    let t = self.cfg.temperature;
                    let best = if t > 0.0 && self.cfg.distill {
                        // Sample softmax(logits / T) by the Gumbel-max trick.
                        (0..a)
                            .filter(|&k| ok(k))
                            .map(|k| (k, row[k] as f64 / t - (-(rng.random::<f64>().max(1e-300)).ln()).ln()))
                            .max_by(|x, y| x.1.total_cmp(&y.1))
                            .map(|x| x.0)
                    } else {
                        (0..a).filter(|&k| ok(k)).max_by(|&x, &y| row[x].total_cmp(&row[y]))
                    };
                    Ok(Action::Discrete(best.context("no legal action")?))
                } else {
                    let dim = self.spec.agents[i].action.width();
                    Ok(Action::Continuous(row[..dim].iter().map(|&x| x.clamp(-1.0, 1.0) as f64).collect()))
                }
            })
            .collect()
    }

    fn noise_dim(&self, _agent: usize) -> usize {
        self.shape.a
    }

    fn optimizers(&self) -> Vec<&crate::nn::Adam> {
        vec![&self.flow_opt, &self.critic_opt, &self.actor_opt]
    }

    fn optimizers_mut(&mut self) -> Vec<&mut crate::nn::Adam> {
        vec![&mut self.flow_opt, &mut self.critic_opt, &mut self.actor_opt]
    }

    fn save(&self, path: &Path) -> Result<()> {
        checkpoint::save(self.nets(), "macflow", &self.spec, &self.cfg, self.device_kind, path)
    }

    fn deployed_weights(&self) -> Result<super::deploy::DeployedWeights> {
        ensure!(
            self.cfg.distill,
            "without distillation the joint flow acts (centralized): nothing to deploy per agent"
        );
        let Shape { n, o, a, discrete } = self.shape;
        let nets = &self.nets().one_step_policy;
        let mut spec = super::deploy::DeploySpec::for_inputs(o, a, if nets.shared() { n } else { 0 }, a);
        spec.discrete = discrete;
        spec.temperature = self.cfg.temperature as f32;
        super::deploy::DeployedWeights::from_mlps(&nets.nets, spec)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        // Loading fills a freshly built set of networks, so a failed load leaves the
        // current ones in place.
        let fresh = MacFlowNets::build(&self.cfg, self.shape, 0, &self.train_device)?;
        self.nets = Some(checkpoint::load(fresh, "macflow", &self.spec, path)?);
        *self.deploy.borrow_mut() = None;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::losses::UpdateNoise;
    use super::*;
    use crate::algo::nets::AgentMlp;
    use crate::algo::phases::Laps;
    use crate::data::batch::DatasetSampler;
    use crate::env::{EnvOptions, RandomPolicy, make_env};
    use crate::nn::AdamSettings;
    use rand::SeedableRng;

    fn flat(policy: &AgentMlp) -> Vec<f32> {
        let layers = policy.nets.iter().flat_map(|net| net.export_weights());
        layers.flat_map(|l| l.weight.into_iter().chain(l.bias)).collect()
    }

    /// The actor step runs half of the batch per core, with the Q term as a surrogate;
    /// its step must be the one a single graph over the whole batch takes. Adam with
    /// lr = eps = 1 makes the first step g/(|g|+1), so the parameter change shows the
    /// gradient itself (a plain Adam step is about sign(g)).
    #[test]
    fn the_split_actor_step_takes_the_whole_batchs_gradient() {
        let mut env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
        let adam = AdamSettings { lr: 1.0, eps: 1.0, ..AdamSettings::default() };
        let cfg = MacFlowConfig { hidden: vec![16, 16], adam: adam.clone(), ..MacFlowConfig::default() };
        let algo = MacFlow::new(env.spec(), cfg.clone(), DeviceKind::Flex, 0).unwrap();
        let ds = crate::data::collect::collect(env.as_mut(), &mut RandomPolicy, 1, 0, 1, |_, _| {}).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let b = 7; // odd: the halves have 3 and 4 rows
        let batch = DatasetSampler::new(&ds).unwrap().sample(b, &mut rng);
        let Shape { n, o, a, .. } = algo.shape;
        let noise = UpdateNoise {
            flow_x0: vec![],
            flow_t: vec![],
            td_z: vec![],
            distill_z: normal(&mut rng, b * n * a),
        };
        let target: Vec<f32> = normal(&mut rng, b * n * a).iter().map(|x| x.clamp(-1.0, 1.0)).collect();
        let nets = algo.nets();
        let frozen = nets.critic.clone().no_grad();

        let mut split = nets.one_step_policy.clone();
        let m = schedule::actor_step(
            &algo.ctx(),
            &batch,
            target.clone(),
            &mut split,
            &frozen,
            &mut Adam::new(&adam),
            &noise,
            &mut Laps::new(false),
        );

        let dev = &algo.train_device;
        let obs = || tensor2(batch.obs.clone(), b * n, o, dev);
        let whole = nets.one_step_policy.clone();
        let out = whole.forward(Tensor::cat(vec![obs(), tensor2(noise.distill_z.clone(), b * n, a, dev)], 1));
        let distill = (out.clone() - tensor2(target, b * n, a, dev)).square().sum() / b as f64;
        let Critic::Igm(igm) = &frozen else { panic!("the default critic is IGM") };
        let q_tot =
            igm.forward_mean(Tensor::cat(vec![obs(), out.clamp(-1.0, 1.0)], 1)).reshape([b, n]).mean_dim(1);
        let scale = q_tot.clone().abs().mean().into_scalar::<f32>() as f64;
        let q_pi = q_tot.clone().mean();
        assert!((m["q_policy"] - q_pi.clone().into_scalar::<f32>() as f64).abs() < 1e-5);
        assert!((m["distill_loss"] - distill.clone().into_scalar::<f32>() as f64).abs() < 1e-4);
        let loss = q_pi.neg() / scale + distill * cfg.alpha;
        let whole = Adam::new(&adam).step(whole, loss);

        let before = flat(&nets.one_step_policy);
        let (split, whole) = (flat(&split), flat(&whole));
        let moved = before.iter().zip(&whole).filter(|(x, y)| (*x - *y).abs() > 1e-3).count();
        assert!(
            moved > before.len() / 2,
            "the reference step moved only {moved} of {} weights",
            before.len()
        );
        for (i, ((s, w), x)) in split.iter().zip(&whole).zip(&before).enumerate() {
            assert!(
                (s - w).abs() <= 1e-5 + 1e-4 * (w - x).abs(),
                "weight {i}: split {s}, whole {w} (from {x})"
            );
        }
    }
}
