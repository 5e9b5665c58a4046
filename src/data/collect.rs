//! Rolls a behaviour policy out in an environment and records a [`Dataset`]; the
//! [`Recorder`] is also how the runtime's env process records its online rollouts, with
//! a journal on disk so that a killed env process loses none of them.
use super::{Dataset, DatasetMeta, FORMAT_VERSION, mean_std};
use crate::env::{Action, ActionSpace, BehaviourPolicy, EnvSpec, MultiAgentEnv, Step};
use anyhow::{Context, Result, bail, ensure};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::{Read, Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::Path;

/// Collects `episodes` episodes. Episode `e` resets the env with a seed drawn from
/// `seed`, and the policy draws from its own stream, so a (policy, seed) pair gives
/// the same file on one machine.
pub fn collect(
    env: &mut dyn MultiAgentEnv,
    policy: &mut dyn BehaviourPolicy,
    episodes: usize,
    seed: u64,
    agent_obsk: usize,
    mut on_episode: impl FnMut(usize, f64),
) -> Result<Dataset> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let mut rec = Recorder::new(env.spec());
    let mut seeds = ChaCha8Rng::seed_from_u64(seed);
    let mut policy_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9E37_79B9_7F4A_7C15);
    for e in 0..episodes {
        let mut obs = env.reset(seeds.random());
        loop {
            let joint = policy.act(env, &mut policy_rng);
            let before = (env.state(), (0..obs.len()).map(|i| env.legal_actions(i)).collect::<Vec<_>>());
            let step =
                env.step(&joint).with_context(|| format!("episode {e}: the behaviour policy's action"))?;
            rec.push(&obs, &before.0, &before.1, &joint, &step)?;
            if step.terminated || step.truncated {
                break;
            }
            obs = step.obs;
        }
        on_episode(e, *rec.returns().last().expect("an episode ended"));
    }
    rec.finish(policy.describe(), seed, agent_obsk)
}

/// Accumulates steps `(o_t, s_t, legal_t, a_t, r_t, done_t)` in the dataset's row layout.
pub struct Recorder {
    spec: EnvSpec,
    k: usize,
    observations: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminals: Vec<u8>,
    truncations: Vec<u8>,
    states: Vec<f32>,
    legal: Vec<u8>,
    returns: Vec<f64>,
    episode_return: f64,
    /// Every row, appended as it is recorded ([`Recorder::journaled`]).
    journal: Option<std::fs::File>,
}

impl Recorder {
    pub fn new(spec: &EnvSpec) -> Self {
        Recorder {
            journal: None,
            k: if spec.is_discrete() { spec.max_action_width() } else { 0 },
            spec: spec.clone(),
            observations: vec![],
            actions: vec![],
            rewards: vec![],
            terminals: vec![],
            truncations: vec![],
            states: vec![],
            legal: vec![],
            returns: vec![],
            episode_return: 0.0,
        }
    }

    /// Rows recorded so far.
    pub fn len(&self) -> usize {
        self.terminals.len()
    }

    pub fn is_empty(&self) -> bool {
        self.terminals.is_empty()
    }

    /// Returns of the finished episodes (sum over steps of the mean reward over agents).
    pub fn returns(&self) -> &[f64] {
        &self.returns
    }

    /// One step: the observations, state and legal masks before it, the joint action
    /// taken, and what the env returned.
    pub fn push(
        &mut self,
        obs: &[Vec<f64>],
        state: &[f64],
        legal: &[Option<Vec<bool>>],
        joint: &[Action],
        step: &Step,
    ) -> Result<()> {
        let (o, a, k) = (self.spec.max_obs_dim(), self.spec.max_action_width(), self.k);
        self.states.extend(state.iter().map(|&x| x as f32));
        for (i, oi) in obs.iter().enumerate() {
            self.observations.extend(oi.iter().map(|&x| x as f32));
            self.observations.extend(std::iter::repeat_n(0.0f32, o - oi.len()));
            if k > 0 {
                let mask = legal.get(i).cloned().flatten().unwrap_or_else(|| vec![true; k]);
                self.legal.extend(mask.iter().map(|&m| m as u8));
                self.legal.extend(std::iter::repeat_n(0u8, k - mask.len()));
            }
        }
        for (act, agent) in joint.iter().zip(&self.spec.agents) {
            match (act, &agent.action) {
                (Action::Continuous(v), _) => {
                    self.actions.extend(v.iter().map(|&x| x as f32));
                    self.actions.extend(std::iter::repeat_n(0.0f32, a - v.len()));
                }
                (Action::Discrete(i), ActionSpace::Discrete { .. }) => {
                    self.actions.extend((0..a).map(|j| if j == *i { 1.0f32 } else { 0.0 }));
                }
                (Action::Discrete(_), ActionSpace::Continuous { .. }) => {
                    bail!("a discrete action for continuous {}", self.spec.id)
                }
            }
        }
        self.rewards.extend(step.rewards.iter().map(|&r| r as f32));
        self.episode_return += step.rewards.iter().sum::<f64>() / self.spec.n_agents() as f64;
        self.terminals.push(step.terminated as u8);
        self.truncations.push(step.truncated as u8);
        if step.terminated || step.truncated {
            self.returns.push(std::mem::take(&mut self.episode_return));
        }
        self.journal_last_row()
    }

    /// Bytes of one journal row: observations, actions, rewards and state as f32, then
    /// the terminal and truncation flags and the legal masks as u8.
    fn row_bytes(&self) -> usize {
        let (n, o, a, k) =
            (self.spec.n_agents(), self.spec.max_obs_dim(), self.spec.max_action_width(), self.k);
        4 * (n * o + n * a + n + self.spec.state_dim) + 2 + n * k
    }

    fn journal_last_row(&mut self) -> Result<()> {
        let capacity = self.row_bytes();
        let Some(file) = &mut self.journal else { return Ok(()) };
        let (n, o, a, k, s) = (
            self.spec.n_agents(),
            self.spec.max_obs_dim(),
            self.spec.max_action_width(),
            self.k,
            self.spec.state_dim,
        );
        let t = self.terminals.len() - 1;
        let mut row = Vec::with_capacity(capacity);
        for v in [
            &self.observations[t * n * o..],
            &self.actions[t * n * a..],
            &self.rewards[t * n..],
            &self.states[t * s..],
        ] {
            row.extend(v.iter().flat_map(|x| x.to_le_bytes()));
        }
        row.extend([self.terminals[t], self.truncations[t]]);
        row.extend(&self.legal[t * n * k..]);
        // One write per row: a kill leaves every earlier row whole in the file (the page
        // cache keeps it), and at worst a torn last row, which `journaled` drops.
        file.write_all(&row).context("append to the rollout journal")
    }

    /// A recorder that also appends every row to the journal at `path`, picking up the
    /// rows a previous process left there (a restarted env): those come back as if
    /// recorded here, a torn last row is dropped, and if their last episode was cut off
    /// by the crash it is marked truncated, since the next row starts a fresh episode.
    pub fn journaled(spec: &EnvSpec, path: &Path) -> Result<Self> {
        let mut r = Recorder::new(spec);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .with_context(|| format!("open the rollout journal {}", path.display()))?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes).with_context(|| format!("read {}", path.display()))?;
        let row = r.row_bytes();
        let rows = bytes.len() / row;
        let (n, o, a, k, s) =
            (spec.n_agents(), spec.max_obs_dim(), spec.max_action_width(), r.k, spec.state_dim);
        let f32s = |b: &[u8]| {
            b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect::<Vec<_>>()
        };
        for chunk in bytes.chunks_exact(row) {
            let mut at = 0;
            let mut next = |len: usize| {
                let b = &chunk[at..at + len];
                at += len;
                b
            };
            r.observations.extend(f32s(next(4 * n * o)));
            r.actions.extend(f32s(next(4 * n * a)));
            let rewards = f32s(next(4 * n));
            r.states.extend(f32s(next(4 * s)));
            let flags = next(2);
            ensure!(
                flags[0] <= 1 && flags[1] <= 1,
                "{}: a row with flags {flags:?} is not a journal row",
                path.display()
            );
            r.legal.extend(next(n * k));
            r.episode_return += rewards.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
            r.rewards.extend(rewards);
            r.terminals.push(flags[0]);
            r.truncations.push(flags[1]);
            if flags[0] == 1 || flags[1] == 1 {
                r.returns.push(std::mem::take(&mut r.episode_return));
            }
        }
        file.set_len((rows * row) as u64).with_context(|| format!("trim {}", path.display()))?;
        file.seek(SeekFrom::End(0))?;
        r.journal = Some(file);
        r.cut()?;
        Ok(r)
    }

    /// Marks the last row truncated: its next row (if any) is not its successor (an
    /// interrupted episode, or a gap in the record).
    pub fn cut(&mut self) -> Result<()> {
        if let Some(t) = self.truncations.last_mut()
            && *t == 0
            && self.terminals.last() == Some(&0)
        {
            *t = 1;
            self.returns.push(std::mem::take(&mut self.episode_return));
            if let Some(file) = &self.journal {
                // The truncation flag is the row's second-last fixed byte.
                let rows = self.terminals.len() as u64;
                let row = self.row_bytes() as u64;
                let at = rows * row - 1 - (self.spec.n_agents() * self.k) as u64;
                file.write_all_at(&[1], at).context("mark the journal's last row truncated")?;
            }
        }
        Ok(())
    }

    /// The dataset, with its provenance.
    pub fn finish(mut self, behaviour_policy: String, seed: u64, agent_obsk: usize) -> Result<Dataset> {
        self.journal = None;
        self.cut()?;
        let (mean_return, std_return) = mean_std(&self.returns);
        let spec = &self.spec;
        let ds = Dataset {
            meta: DatasetMeta {
                format_version: FORMAT_VERSION,
                env_id: spec.id.clone(),
                agent_obsk,
                partition: spec.partition.clone(),
                obs_dims: spec.agents.iter().map(|x| x.obs_dim).collect(),
                action_spaces: spec.agents.iter().map(|x| x.action.clone()).collect(),
                state_dim: spec.state_dim,
                behaviour_policy,
                seed,
                episodes: self.returns.len(),
                transitions: self.terminals.len(),
                mean_return,
                std_return,
                created_by: format!("macflow {}", env!("CARGO_PKG_VERSION")),
            },
            observations: self.observations,
            actions: self.actions,
            rewards: self.rewards,
            terminals: self.terminals,
            truncations: self.truncations,
            states: self.states,
            legal_actions: (self.k > 0).then_some(self.legal),
        };
        ds.validate().context("recorded dataset")?;
        Ok(ds)
    }
}
