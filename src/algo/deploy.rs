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
    /// One input row with the id one-hot set (the template of every row).
    input: Vec<f32>,
    /// The rows of the last pass.
    inputs: Vec<f32>,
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
            inputs: Vec::new(),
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
        let mut one = [Decision { obs, legal, rng }];
        Ok(self.act_batch(all_nets, &mut one)?.pop().expect("one decision, one action"))
    }

    /// This agent's actions for several decisions at once (an actor serving several env
    /// instances), in one batched forward pass ([`InferenceMlp::forward_batch_with`]).
    /// Each decision draws from its own `rng` in the order [`act`](Self::act) does, and
    /// the batched pass gives each row what a pass of it alone does, so every action is
    /// bit for bit the one `act` returns for that decision alone.
    pub fn act_batch(&mut self, all_nets: &[f32], decisions: &mut [Decision<'_>]) -> Result<Vec<Action>> {
        let net = self.net_range(all_nets)?;
        let s = &self.spec;
        let (o, z, rows) = (s.obs_width, s.noise_width, decisions.len());
        ensure!(rows > 0, "act_batch needs at least one decision");
        let width = self.input.len();
        self.inputs.resize(rows * width, 0.0);
        for (d, row) in decisions.iter_mut().zip(self.inputs.chunks_exact_mut(width)) {
            ensure!(d.obs.len() <= o, "observation of {} values, expected ≤ {o}", d.obs.len());
            row.copy_from_slice(&self.input); // the id one-hot, if any
            row[..d.obs.len()].copy_from_slice(d.obs);
            row[d.obs.len()..o].fill(0.0);
            for v in &mut row[o..o + z] {
                *v = d.rng.sample(StandardNormal);
            }
        }
        let outs = match self.precision {
            Precision::F32 => self.net.forward_batch_with(&all_nets[net], &self.inputs, rows),
            _ => {
                ensure!(self.loaded, "a {:?} policy needs load_weights before act", self.precision);
                self.net.forward_batch(&self.inputs, rows)
            }
        };
        let per_row = outs.len() / rows;
        let (action_dim, action_box) = (self.action_dim, self.action_box);
        decisions
            .iter_mut()
            .zip(outs.chunks_exact(per_row))
            .map(|(d, out)| action_of(s, action_dim, action_box, out, d.legal, d.rng))
            .collect()
    }
}

/// One decision of [`AgentPolicy::act_batch`]: the agent's observation, its legal
/// actions (discrete) and the random stream of this decision.
pub struct Decision<'a> {
    pub obs: &'a [f32],
    pub legal: Option<&'a [bool]>,
    pub rng: &'a mut ChaCha8Rng,
}

/// The action from a network output `out`: the legal argmax (or a sample at the
/// temperature) of discrete logits, or the continuous output squashed or clipped to
/// [-1, 1], with exploration noise, mapped onto the action box.
fn action_of(
    s: &DeploySpec,
    action_dim: usize,
    (lo, hi): (f32, f32),
    out: &[f32],
    legal: Option<&[bool]>,
    rng: &mut ChaCha8Rng,
) -> Result<Action> {
    Ok(if s.discrete {
        let legal_ok = |k: usize| legal.is_none_or(|m| m.get(k).copied().unwrap_or(false));
        let best = if s.temperature > 0.0 {
            let t = s.temperature;
            let max = (0..out.len()).filter(|&k| legal_ok(k)).map(|k| out[k]).fold(f32::MIN, f32::max);
            let w: Vec<f32> =
                (0..out.len()).map(|k| if legal_ok(k) { ((out[k] - max) / t).exp() } else { 0.0 }).collect();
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
        let act = out[..action_dim]
            .iter()
            .map(|&x| {
                let e = if std > 0.0 { std * rng.sample::<f32, _>(StandardNormal) } else { 0.0 };
                // Every policy acts in [-1, 1] (a tanh policy through its tanh, any other
                // clipped there), mapped onto the box: the identity on [-1, 1] (see
                // `unit_box`).
                let u =
                    if s.output_tanh { (x.tanh() + e).clamp(-1.0, 1.0) } else { (x + e).clamp(-1.0, 1.0) };
                ((hi + lo) / 2.0 + (hi - lo) / 2.0 * u) as f64
            })
            .collect();
        Action::Continuous(act)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{EnvOptions, make_env};
    use crate::nn::{DeviceKind, MlpConfig};
    use rand::SeedableRng;

    /// Agent 1's policy of `env` with shared weights (so the id one-hot is in the rows),
    /// noise inputs, and the output head `head` configures.
    fn policy(env: &str, head: impl Fn(&mut DeploySpec)) -> (AgentPolicy, DeployedWeights, EnvSpec) {
        let spec = make_env(env, &EnvOptions::default()).unwrap().spec().clone();
        let (n, o, a) = (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        let cfg = MlpConfig::new(o + 3 + n, &[37, 19], a, true);
        let net = cfg.init(5, &DeviceKind::Flex.device()).unwrap();
        let mut ds = DeploySpec::for_inputs(o, 3, n, a);
        head(&mut ds);
        let w = DeployedWeights::from_mlps(&[net], ds).unwrap();
        (AgentPolicy::new(&w.spec, &spec, 1).unwrap(), w, spec)
    }

    #[test]
    fn a_batch_of_decisions_gets_the_actions_each_decision_gets_alone() {
        let continuous = |d: &mut DeploySpec| {
            d.output_tanh = true;
            d.additive_noise_std = 0.2;
        };
        let discrete = |d: &mut DeploySpec| {
            d.discrete = true;
            d.temperature = 0.7;
        };
        for (env, head) in
            [("mpe-spread", &continuous as &dyn Fn(&mut DeploySpec)), ("mpe-spread-discrete", &discrete)]
        {
            let (mut p, w, spec) = policy(env, head);
            let o = spec.agents[1].obs_dim;
            let k = spec.max_action_width();
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            // Rows of different observation lengths would leave stale values in the
            // padding; the third row's legal mask allows only its last two actions.
            let obs: Vec<Vec<f32>> =
                (0..3).map(|r| (0..o - r % 2).map(|_| rng.random_range(-2.0..2.0)).collect()).collect();
            let masks: Vec<Vec<bool>> =
                (0..3).map(|r| (0..k).map(|c| r != 2 || c + 2 >= k).collect()).collect();
            let legal = |r: usize| spec.is_discrete().then_some(&masks[r][..]);
            let alone: Vec<Action> = (0..3)
                .map(|r| {
                    p.act(&w.flat, &obs[r], legal(r), &mut ChaCha8Rng::seed_from_u64(10 + r as u64)).unwrap()
                })
                .collect();
            let mut rngs: Vec<ChaCha8Rng> =
                (0..3).map(|r| ChaCha8Rng::seed_from_u64(10 + r as u64)).collect();
            let mut decisions: Vec<Decision> = rngs
                .iter_mut()
                .enumerate()
                .map(|(r, rng)| Decision { obs: &obs[r], legal: legal(r), rng })
                .collect();
            let batched = p.act_batch(&w.flat, &mut decisions).unwrap();
            assert_eq!(batched, alone, "{env}");
            // The rows differ (a broken batch that repeated one row would pass the above
            // only if all rows were equal).
            assert!(alone[0] != alone[1] || alone[1] != alone[2], "{env}: degenerate test {alone:?}");
            if let Action::Discrete(c) = batched[2] {
                assert!(c + 2 >= k, "the mask is respected");
            }
        }
    }
}
