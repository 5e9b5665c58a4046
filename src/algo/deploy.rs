//! Decentralized deployment as plain weights: what an algorithm hands the runtime's actor
//! processes, and how an actor turns its own observation into its action with one
//! forward pass over those weights, read where they lie (a shared-memory sample).
//!
//! The policy of agent i is an MLP on `obs_i (padded) | noise z_i | one-hot id` (the id
//! only with shared weights). Continuous outputs (optionally tanh-squashed) are clipped to
//! [-1, 1] after optional additive Gaussian exploration noise (MATD3); discrete outputs are logits, masked by
//! the legal actions and taken by argmax or sampled at a temperature.
use crate::env::{Action, EnvSpec};
use crate::nn::{GeluKind, InferenceMlp, Mlp, MlpLayout, Precision};
use anyhow::{Context, Result, ensure};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Shape of the deployed policies, everything but their weights.
#[derive(Clone, Debug, PartialEq)]
pub struct DeploySpec {
    pub layout: MlpLayout,
    pub gelu: GeluKind,
    pub layer_norm_eps: f32,
    /// 1 with shared weights, else one network per agent.
    pub n_nets: usize,
    pub obs_width: usize,
    /// Width of z_i fed to the network (0 for deterministic policies).
    pub noise_width: usize,
    /// Width of the one-hot agent id (n agents with shared weights, else 0).
    pub id_width: usize,
    pub output_width: usize,
    pub discrete: bool,
    /// Squash continuous outputs with tanh before noise and clipping (MATD3's actors).
    pub output_tanh: bool,
    pub additive_noise_std: f32,
    pub temperature: f32,
}

/// Every agent's deployed policy: the spec and the `n_nets` networks' parameters back to
/// back, each in [`MlpLayout`] order.
#[derive(Clone, Debug)]
pub struct DeployedWeights {
    pub spec: DeploySpec,
    pub flat: Vec<f32>,
}

impl DeploySpec {
    /// A spec whose layout [`DeployedWeights::from_mlps`] fills in from the networks.
    pub fn for_inputs(obs_width: usize, noise_width: usize, id_width: usize, output_width: usize) -> Self {
        DeploySpec {
            layout: MlpLayout { layers: vec![] },
            gelu: GeluKind::default(),
            layer_norm_eps: 0.0,
            n_nets: 0,
            obs_width,
            noise_width,
            id_width,
            output_width,
            discrete: false,
            output_tanh: false,
            additive_noise_std: 0.0,
            temperature: 0.0,
        }
    }
}

impl DeployedWeights {
    /// From per-agent networks `nets` (one if shared) of identical layout.
    pub fn from_mlps(nets: &[Mlp], mut spec: DeploySpec) -> Result<Self> {
        ensure!(!nets.is_empty(), "no networks to deploy");
        let mut flat = Vec::new();
        for (i, m) in nets.iter().enumerate() {
            let lean = InferenceMlp::from_mlp(m);
            if i == 0 {
                spec.layout = lean.layout().clone();
                spec.gelu = lean.gelu();
                spec.layer_norm_eps = lean.layer_norm_eps();
            }
            ensure!(lean.layout() == &spec.layout, "network {i} differs in shape from network 0");
            flat.extend_from_slice(lean.flat_weights());
        }
        spec.n_nets = nets.len();
        Ok(DeployedWeights { spec, flat })
    }
}

/// Agent `agent`'s policy evaluator with its input buffer preallocated. In f32 it owns no
/// weights: every call takes the flat parameters of all nets (a [`DeployedWeights::flat`]
/// or a weights sample) and reads agent `agent`'s net in place. In f16 or int8
/// ([`with_precision`](Self::with_precision)) it evaluates its own reduced copy of its
/// net, which [`load_weights`](Self::load_weights) builds once per weights version.
pub struct AgentPolicy {
    spec: DeploySpec,
    net: InferenceMlp,
    precision: Precision,
    /// Whether `net` holds weights ([`load_weights`](Self::load_weights) was called).
    loaded: bool,
    agent: usize,
    input: Vec<f32>,
    action_dim: usize,
    /// This agent's continuous action box `(low, high)`.
    action_box: (f32, f32),
}

impl AgentPolicy {
    pub fn new(spec: &DeploySpec, env: &EnvSpec, agent: usize) -> Result<Self> {
        ensure!(agent < env.n_agents(), "agent {agent} out of range ({} agents)", env.n_agents());
        ensure!(
            spec.n_nets == 1 || spec.n_nets == env.n_agents(),
            "{} policy networks for {} agents",
            spec.n_nets,
            env.n_agents()
        );
        let input_len = spec.obs_width + spec.noise_width + spec.id_width;
        let net = InferenceMlp::from_layout(spec.layout.clone(), spec.gelu, spec.layer_norm_eps as f64)?;
        ensure!(
            net.input_len() == input_len && net.output_len() == spec.output_width,
            "policy network is {}→{}, expected {input_len}→{}",
            net.input_len(),
            net.output_len(),
            spec.output_width
        );
        let mut input = vec![0.0; input_len];
        if spec.id_width > 0 {
            input[spec.obs_width + spec.noise_width + agent] = 1.0;
        }
        Ok(AgentPolicy {
            spec: spec.clone(),
            net,
            precision: Precision::F32,
            loaded: false,
            agent,
            input,
            action_dim: env.agents[agent].action.width(),
            action_box: match env.agents[agent].action {
                crate::env::ActionSpace::Continuous { low, high, .. } => (low as f32, high as f32),
                crate::env::ActionSpace::Discrete { .. } => (-1.0, 1.0),
            },
        })
    }

    /// Agent `agent`'s policy holding its own copy of its net from `weights`, for
    /// [`forward`](Self::forward) (benchmarks, tests, anything outside the runtime).
    pub fn owning(weights: &DeployedWeights, env: &EnvSpec, agent: usize) -> Result<Self> {
        let mut policy = Self::new(&weights.spec, env, agent)?;
        let net = policy.net_range(&weights.flat)?;
        policy.net.set_weights(&weights.flat[net]);
        policy.loaded = true;
        Ok(policy)
    }

    /// Evaluates a reduced copy of the weights (see the type's doc); `F32` reads in place.
    /// A copy already held ([`owning`](Self::owning), [`load_weights`](Self::load_weights))
    /// is converted.
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.precision = precision;
        self.net = self.net.with_precision(precision);
        self
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Takes a new weights version (every net's parameters back to back). Needed before
    /// [`act`](Self::act) in f16 or int8, where it builds this agent's reduced copy; in f32,
    /// where the weights are read in place at every call, it only checks their length.
    pub fn load_weights(&mut self, all_nets: &[f32]) -> Result<()> {
        let net = self.net_range(all_nets)?;
        if self.precision != Precision::F32 {
            self.net.set_weights(&all_nets[net]);
            self.loaded = true;
        }
        Ok(())
    }

    /// Where this agent's net lies in `all_nets`.
    fn net_range(&self, all_nets: &[f32]) -> Result<std::ops::Range<usize>> {
        let s = &self.spec;
        let per_net = s.layout.len();
        ensure!(
            all_nets.len() == per_net * s.n_nets,
            "weights hold {} values, expected {}",
            all_nets.len(),
            per_net * s.n_nets
        );
        let net = if s.n_nets == 1 { 0 } else { self.agent };
        Ok(net * per_net..(net + 1) * per_net)
    }

    pub fn spec(&self) -> &DeploySpec {
        &self.spec
    }

    /// The raw output of the held copy of this agent's net for `obs` (padded with zeros to
    /// the common width) and the given noise `z_i`: the action before tanh, exploration
    /// noise and the clip to [-1, 1], or the logits of a discrete head.
    pub fn forward(&mut self, obs: &[f32], noise: &[f32]) -> Result<&[f32]> {
        ensure!(self.loaded, "forward needs a policy that holds its weights (owning or load_weights)");
        let (o, z) = (self.spec.obs_width, self.spec.noise_width);
        ensure!(obs.len() <= o && noise.len() == z, "observation ≤ {o} and noise of {z} values expected");
        self.input[..obs.len()].copy_from_slice(obs);
        self.input[obs.len()..o].fill(0.0);
        self.input[o..o + z].copy_from_slice(noise);
        Ok(self.net.forward(&self.input))
    }

    pub fn noise_width(&self) -> usize {
        self.spec.noise_width
    }

    /// This agent's action from its own observation; `rng` draws z_i and any exploration
    /// noise. `all_nets` holds every net's parameters back to back (in f16 or int8, the
    /// copy from the last [`load_weights`](Self::load_weights) is evaluated instead).
    pub fn act(
        &mut self,
        all_nets: &[f32],
        obs: &[f32],
        legal: Option<&[bool]>,
        rng: &mut ChaCha8Rng,
    ) -> Result<Action> {
        let net = self.net_range(all_nets)?;
        let s = &self.spec;
        ensure!(obs.len() <= s.obs_width, "observation of {} values, expected ≤ {}", obs.len(), s.obs_width);
        let (o, z) = (s.obs_width, s.noise_width);
        self.input[..obs.len()].copy_from_slice(obs);
        self.input[obs.len()..o].fill(0.0);
        for v in &mut self.input[o..o + z] {
            *v = rng.sample(StandardNormal);
        }
        let out = match self.precision {
            Precision::F32 => self.net.forward_with(&all_nets[net], &self.input),
            _ => {
                ensure!(self.loaded, "a {:?} policy needs load_weights before act", self.precision);
                self.net.forward(&self.input)
            }
        };
        Ok(if s.discrete {
            let legal_ok = |k: usize| legal.is_none_or(|m| m.get(k).copied().unwrap_or(false));
            let best = if s.temperature > 0.0 {
                let t = s.temperature;
                let max = (0..out.len()).filter(|&k| legal_ok(k)).map(|k| out[k]).fold(f32::MIN, f32::max);
                let w: Vec<f32> = (0..out.len())
                    .map(|k| if legal_ok(k) { ((out[k] - max) / t).exp() } else { 0.0 })
                    .collect();
                let mut u = rng.random::<f32>() * w.iter().sum::<f32>();
                (0..out.len()).find(|&k| {
                    u -= w[k];
                    u <= 0.0 && w[k] > 0.0
                })
            } else {
                None
            };
            let best = match best {
                Some(b) => b,
                None => (0..out.len())
                    .filter(|&k| legal_ok(k))
                    .max_by(|&i, &j| out[i].total_cmp(&out[j]))
                    .context("no legal action")?,
            };
            Action::Discrete(best)
        } else {
            let std = s.additive_noise_std;
            let (lo, hi) = self.action_box;
            let act = out[..self.action_dim]
                .iter()
                .map(|&x| {
                    let e = if std > 0.0 { std * rng.sample::<f32, _>(StandardNormal) } else { 0.0 };
                    // Every policy acts in [-1, 1] (a tanh policy through its tanh, any
                    // other clipped there), mapped onto the box: the identity on [-1, 1]
                    // (see `unit_box`).
                    let u = if s.output_tanh {
                        (x.tanh() + e).clamp(-1.0, 1.0)
                    } else {
                        (x + e).clamp(-1.0, 1.0)
                    };
                    ((hi + lo) / 2.0 + (hi - lo) / 2.0 * u) as f64
                })
                .collect();
            Action::Continuous(act)
        })
    }
}
