//! Rolls a behaviour policy out in an environment and records a [`Dataset`]; the
//! [`Recorder`] is also how the runtime's env process records its online rollouts, with
//! a journal on disk so that a killed env process loses none of them.
use super::{Dataset, DatasetMeta, FORMAT_VERSION, mean_std};
use crate::env::{Action, ActionSpace, BehaviourPolicy, EnvSpec, MultiAgentEnv, Step};
use crate::seeds::{Fixed, fixed};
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
    collect_until(env, policy, Until::Episodes(episodes), seed, agent_obsk, |e, _, r| on_episode(e, r))
}

/// When a collection stops.
#[derive(Clone, Copy, Debug)]
pub enum Until {
    Episodes(usize),
    /// Whole episodes until at least this many transitions.
    Transitions(usize),
}

/// [`collect`] with a stopping rule; `on_episode(episode, transitions so far, return)`.
pub fn collect_until(
    env: &mut dyn MultiAgentEnv,
    policy: &mut dyn BehaviourPolicy,
    until: Until,
    seed: u64,
    agent_obsk: usize,
    mut on_episode: impl FnMut(usize, usize, f64),
) -> Result<Dataset> {
    let mut rec = Recorder::new(env.spec());
    let mut seeds = ChaCha8Rng::seed_from_u64(seed);
    let mut policy_rng = ChaCha8Rng::seed_from_u64(fixed(seed, Fixed::CollectionPolicyNoise));
    for e in 0.. {
        match until {
            Until::Episodes(n) if e >= n => break,
            Until::Transitions(n) if rec.len() >= n => break,
            _ => {}
        }
        let mut obs = env.reset(seeds.random());
        loop {
            let joint = policy.act(env, &mut policy_rng);
            let before = (env.state(), legal_masks(env));
            let step =
                env.step(&joint).with_context(|| format!("episode {e}: the behaviour policy's action"))?;
            rec.push(&obs, &before.0, &before.1, &joint, &step, &legal_masks(env))?;
            if step.terminated || step.truncated {
                break;
            }
            obs = step.obs;
        }
        on_episode(e, rec.len(), *rec.returns().last().expect("an episode ended"));
    }
    rec.finish(policy.describe(), seed, agent_obsk)
}

/// Every agent's legal-action mask in `env`'s current state (`None` for continuous agents).
pub fn legal_masks(env: &dyn MultiAgentEnv) -> Vec<Option<Vec<bool>>> {
    (0..env.spec().n_agents()).map(|i| env.legal_actions(i)).collect()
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
    /// taken, what the env returned, and the legal masks after it. The dataset keeps the
    /// row; the journal also keeps the step's next observation and masks, which a
    /// truncated row's successor does not hold, so that the journal gives back every
    /// transition exactly as the env published it ([`read_journal`]).
    pub fn push(
        &mut self,
        obs: &[Vec<f64>],
        state: &[f64],
        legal: &[Option<Vec<bool>>],
        joint: &[Action],
        step: &Step,
        next_legal: &[Option<Vec<bool>>],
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
        self.journal_last_row(step, next_legal)
    }

    fn journal_last_row(&mut self, step: &Step, next_legal: &[Option<Vec<bool>>]) -> Result<()> {
        let layout = JournalLayout::of(&self.spec);
        let Some(file) = &mut self.journal else { return Ok(()) };
        let JournalLayout { n, o, a, k, s, .. } = layout;
        let t = self.terminals.len() - 1;
        let mut row = Vec::with_capacity(layout.row_bytes());
        for v in [
            &self.observations[t * n * o..][..n * o],
            &self.actions[t * n * a..][..n * a],
            &self.rewards[t * n..][..n],
            &self.states[t * s..][..s],
        ] {
            row.extend(v.iter().flat_map(|x| x.to_le_bytes()));
        }
        row.extend([self.terminals[t], self.truncations[t]]);
        row.extend(&self.legal[t * n * k..][..n * k]);
        // A terminal step has no next observation to bootstrap from: zeros.
        for i in 0..n {
            let next = if step.terminated { &[][..] } else { &step.obs[i][..] };
            row.extend(next.iter().flat_map(|&x| (x as f32).to_le_bytes()));
            row.extend(std::iter::repeat_n(0u8, 4 * (o - next.len())));
        }
        if k > 0 {
            for i in 0..n {
                let mask = next_legal.get(i).cloned().flatten().unwrap_or_else(|| vec![true; k]);
                row.extend(mask.iter().map(|&m| m as u8));
                row.extend(std::iter::repeat_n(0u8, k - mask.len()));
            }
        }
        debug_assert_eq!(row.len(), layout.row_bytes());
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
        let rows = read_journal(spec, path, None, |row| {
            r.observations.extend_from_slice(&row.obs);
            r.actions.extend_from_slice(&row.actions);
            r.states.extend_from_slice(&row.state);
            r.legal.extend_from_slice(&row.legal);
            r.episode_return += row.rewards.iter().map(|&x| x as f64).sum::<f64>() / row.rewards.len() as f64;
            r.rewards.extend_from_slice(&row.rewards);
            r.terminals.push(row.terminal as u8);
            r.truncations.push(row.truncated as u8);
            if row.terminal || row.truncated {
                r.returns.push(std::mem::take(&mut r.episode_return));
            }
            Ok(())
        })?;
        let row = JournalLayout::of(spec).row_bytes();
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
                let layout = JournalLayout::of(&self.spec);
                let last = (self.terminals.len() - 1) * layout.row_bytes();
                file.write_all_at(&[1], (last + layout.truncated_at()) as u64)
                    .context("mark the journal's last row truncated")?;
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
                provenance: None,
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

/// The byte layout of one journal row: observations, actions, rewards and state as f32,
/// the terminal and truncation flags and the legal masks as u8, then the step's next
/// observations (f32, zeros after a terminal step) and next legal masks (u8).
#[derive(Clone, Copy, Debug)]
struct JournalLayout {
    n: usize,
    o: usize,
    a: usize,
    k: usize,
    s: usize,
}

impl JournalLayout {
    fn of(spec: &EnvSpec) -> Self {
        let a = spec.max_action_width();
        JournalLayout {
            n: spec.n_agents(),
            o: spec.max_obs_dim(),
            a,
            k: if spec.is_discrete() { a } else { 0 },
            s: spec.state_dim,
        }
    }

    /// Offset of the terminal flag within a row; the truncation flag follows it.
    fn terminal_at(&self) -> usize {
        4 * (self.n * self.o + self.n * self.a + self.n + self.s)
    }

    fn truncated_at(&self) -> usize {
        self.terminal_at() + 1
    }

    fn row_bytes(&self) -> usize {
        self.terminal_at() + 2 + 2 * self.n * self.k + 4 * self.n * self.o
    }
}

/// One step of a rollout journal, as the env published it: the dataset row's fields plus
/// the next observations and legal masks (each agent's padded to the widest).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct JournalRow {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub state: Vec<f32>,
    pub terminal: bool,
    pub truncated: bool,
    pub legal: Vec<u8>,
    pub next_obs: Vec<f32>,
    pub next_legal: Vec<u8>,
}

/// Calls `f` on each whole row of the journal at `path` (at most `limit` rows), in
/// order, and returns how many it read; a torn last row (a process killed mid-write) is
/// not a row. A missing journal has none.
pub fn read_journal(
    spec: &EnvSpec,
    path: &Path,
    limit: Option<usize>,
    mut f: impl FnMut(&JournalRow) -> Result<()>,
) -> Result<usize> {
    let l = JournalLayout::of(spec);
    let mut bytes = Vec::new();
    match std::fs::File::open(path) {
        Ok(mut file) => file.read_to_end(&mut bytes).with_context(|| format!("read {}", path.display()))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e).with_context(|| format!("open the rollout journal {}", path.display())),
    };
    let mut row = JournalRow::default();
    let rows = (bytes.len() / l.row_bytes()).min(limit.unwrap_or(usize::MAX));
    for (t, chunk) in bytes.chunks_exact(l.row_bytes()).take(rows).enumerate() {
        parse_row(&l, chunk, &mut row).with_context(|| format!("{}: row {t}", path.display()))?;
        f(&row)?;
    }
    Ok(rows)
}

/// The bytes of one journal row of `spec`'s env.
pub fn journal_row_bytes(spec: &EnvSpec) -> usize {
    JournalLayout::of(spec).row_bytes()
}

/// Calls `f` on each row of `bytes`, a whole number of journal rows of `spec`'s env as
/// [`read_journal`] reads them from a file (the bridge between hosts carries them so).
pub fn parse_journal_rows(
    spec: &EnvSpec,
    bytes: &[u8],
    mut f: impl FnMut(&JournalRow, &[u8]) -> Result<()>,
) -> Result<usize> {
    let l = JournalLayout::of(spec);
    ensure!(
        bytes.len().is_multiple_of(l.row_bytes()),
        "{} bytes are not whole journal rows of {} ({} bytes each)",
        bytes.len(),
        spec.id,
        l.row_bytes()
    );
    let mut row = JournalRow::default();
    for (t, chunk) in bytes.chunks_exact(l.row_bytes()).enumerate() {
        parse_row(&l, chunk, &mut row).with_context(|| format!("row {t}"))?;
        f(&row, chunk)?;
    }
    Ok(bytes.len() / l.row_bytes())
}

fn parse_row(l: &JournalLayout, chunk: &[u8], row: &mut JournalRow) -> Result<()> {
    let f32s = |b: &[u8], out: &mut Vec<f32>| {
        out.clear();
        out.extend(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])));
    };
    let mut at = 0;
    let mut next = |len: usize| {
        let b = &chunk[at..at + len];
        at += len;
        b
    };
    f32s(next(4 * l.n * l.o), &mut row.obs);
    f32s(next(4 * l.n * l.a), &mut row.actions);
    f32s(next(4 * l.n), &mut row.rewards);
    f32s(next(4 * l.s), &mut row.state);
    let flags = next(2);
    ensure!(flags[0] <= 1 && flags[1] <= 1, "flags {flags:?}: not a rollout journal row of this env");
    (row.terminal, row.truncated) = (flags[0] == 1, flags[1] == 1);
    row.legal = next(l.n * l.k).to_vec();
    f32s(next(4 * l.n * l.o), &mut row.next_obs);
    row.next_legal = next(l.n * l.k).to_vec();
    Ok(())
}

/// How many whole rows the journal at `path` holds (0 if it is absent).
pub fn journal_rows(spec: &EnvSpec, path: &Path) -> Result<usize> {
    match std::fs::metadata(path) {
        Ok(m) => Ok(m.len() as usize / JournalLayout::of(spec).row_bytes()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
        Err(e) => Err(e).with_context(|| format!("stat {}", path.display())),
    }
}

/// Cuts the journal at `path` to its first `rows` rows (a run resumed from a checkpoint
/// that had seen that many); an error if it holds fewer.
pub fn truncate_journal(spec: &EnvSpec, path: &Path, rows: usize) -> Result<()> {
    let row = JournalLayout::of(spec).row_bytes();
    let file = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .with_context(|| format!("open the rollout journal {}", path.display()))?;
    let have = file.metadata()?.len() as usize / row;
    ensure!(have >= rows, "{} holds {have} whole rows, fewer than the {rows} to resume from", path.display());
    file.set_len((rows * row) as u64).with_context(|| format!("cut {}", path.display()))?;
    file.sync_all().with_context(|| format!("fsync {}", path.display()))
}
