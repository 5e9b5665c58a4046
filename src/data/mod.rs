//! The one dataset format of macflow, for every environment: a safetensors file
//! (readable from Python with `safetensors.numpy.load_file`) with JSON metadata in its
//! header. This module is the only place that encodes or decodes it.
//!
//! Tensors, for `T` transitions of `N` agents:
//!
//! | name | dtype | shape | meaning |
//! | --- | --- | --- | --- |
//! | `observations` | F32 | `[T, N, O]` | o_t of each agent, zero-padded to the largest observation `O` |
//! | `actions` | F32 | `[T, N, A]` | a_t: the continuous action (zero-padded), or one-hot for discrete spaces |
//! | `rewards` | F32 | `[T, N]` | r_t returned by the step that a_t took |
//! | `terminals` | U8 | `[T]` | 1 when that step ended the episode in a terminal state |
//! | `truncations` | U8 | `[T]` | 1 when that step hit the time limit |
//! | `states` | F32 | `[T, S]` | global state s_t, alongside o_t |
//! | `legal_actions` | U8 | `[T, N, K]` | discrete envs only: the legal-action mask at o_t |
//!
//! **Next-observation alignment.** Rows are stored episode after episode, in time order.
//! Row `t` holds `(o_t, s_t, a_t, r_t, done_t)`; its next observation `o_{t+1}` is row
//! `t + 1` whenever `terminals[t] == 0 && truncations[t] == 0`. A terminal row needs no
//! next observation (no bootstrap). A truncated row has none stored: a learner must not
//! build a TD target from it ([`Dataset::has_next`] says which rows do).
//!
//! The metadata (header key `macflow`, a JSON string) is [`DatasetMeta`].
pub mod batch;
pub mod collect;

use crate::env::{ActionSpace, EnvSpec};
use anyhow::{Context, Result, bail};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

pub const FORMAT_VERSION: u32 = 1;
const META_KEY: &str = "macflow";

/// Provenance and shape of a dataset, stored in the safetensors header.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetMeta {
    pub format_version: u32,
    pub env_id: String,
    /// MA-MuJoCo observation depth the observations were built with.
    pub agent_obsk: usize,
    /// Which joints / entities each agent controls.
    pub partition: Vec<String>,
    /// True (unpadded) observation size of each agent.
    pub obs_dims: Vec<usize>,
    pub action_spaces: Vec<ActionSpace>,
    pub state_dim: usize,
    pub behaviour_policy: String,
    pub seed: u64,
    pub episodes: usize,
    pub transitions: usize,
    /// Episode return: the sum over steps of the mean reward over agents.
    pub mean_return: f64,
    pub std_return: f64,
    /// The program that wrote the file, e.g. `macflow 0.1.0`.
    pub created_by: String,
    /// Where the data came from, for datasets made by a recipe (`macflow dataset make`):
    /// kind, recipe, behaviour run, checkpoint and its evaluation, noise, seed; for a
    /// concatenation, its parts' metadata.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<serde_json::Value>,
}

/// A dataset in memory (flat row-major buffers).
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub meta: DatasetMeta,
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminals: Vec<u8>,
    pub truncations: Vec<u8>,
    pub states: Vec<f32>,
    pub legal_actions: Option<Vec<u8>>,
}

/// Shapes derived from the metadata.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    pub t: usize,
    pub n: usize,
    pub o: usize,
    pub a: usize,
    pub s: usize,
    /// Discrete action count (0 for continuous datasets).
    pub k: usize,
}

impl DatasetMeta {
    pub fn dims(&self) -> Dims {
        let widths = self.action_spaces.iter().map(ActionSpace::width);
        let discrete = self.action_spaces.iter().any(ActionSpace::is_discrete);
        let a = widths.max().unwrap_or(0);
        Dims {
            t: self.transitions,
            n: self.obs_dims.len(),
            o: self.obs_dims.iter().copied().max().unwrap_or(0),
            a,
            s: self.state_dim,
            k: if discrete { a } else { 0 },
        }
    }

    /// Does this dataset fit `spec` (same env, agents, dims and action spaces)?
    pub fn check_fits(&self, spec: &EnvSpec) -> Result<()> {
        if self.env_id != spec.id {
            bail!("env_id is '{}', but the environment is '{}'", self.env_id, spec.id);
        }
        if self.obs_dims.len() != spec.n_agents() {
            bail!("dataset has {} agents, {} has {}", self.obs_dims.len(), spec.id, spec.n_agents());
        }
        let env_obs: Vec<usize> = spec.agents.iter().map(|a| a.obs_dim).collect();
        if self.obs_dims != env_obs {
            bail!("obs_dims are {:?}, {} has {:?}", self.obs_dims, spec.id, env_obs);
        }
        let env_actions: Vec<ActionSpace> = spec.agents.iter().map(|a| a.action.clone()).collect();
        if self.action_spaces != env_actions {
            bail!("action_spaces are {:?}, {} has {:?}", self.action_spaces, spec.id, env_actions);
        }
        if self.state_dim != spec.state_dim {
            bail!("state_dim is {}, {} has {}", self.state_dim, spec.id, spec.state_dim);
        }
        Ok(())
    }
}

impl Dataset {
    pub fn dims(&self) -> Dims {
        self.meta.dims()
    }

    /// Whether row `t` has its next observation in row `t + 1` (see the module doc).
    pub fn has_next(&self, t: usize) -> bool {
        self.terminals[t] == 0 && self.truncations[t] == 0 && t + 1 < self.meta.transitions
    }

    /// Writes the dataset atomically: a failed write leaves any existing file intact.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.validate().with_context(|| format!("refusing to write invalid dataset {}", path.display()))?;
        let d = self.dims();
        let f32_bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let mut owned: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
            ("observations", Dtype::F32, vec![d.t, d.n, d.o], f32_bytes(&self.observations)),
            ("actions", Dtype::F32, vec![d.t, d.n, d.a], f32_bytes(&self.actions)),
            ("rewards", Dtype::F32, vec![d.t, d.n], f32_bytes(&self.rewards)),
            ("terminals", Dtype::U8, vec![d.t], self.terminals.clone()),
            ("truncations", Dtype::U8, vec![d.t], self.truncations.clone()),
            ("states", Dtype::F32, vec![d.t, d.s], f32_bytes(&self.states)),
        ];
        if let Some(legal) = &self.legal_actions {
            owned.push(("legal_actions", Dtype::U8, vec![d.t, d.n, d.k], legal.clone()));
        }
        let views = owned
            .iter()
            .map(|(name, dtype, shape, bytes)| Ok((*name, TensorView::new(*dtype, shape.clone(), bytes)?)))
            .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
        let meta = HashMap::from([(META_KEY.to_string(), serde_json::to_string(&self.meta)?)]);
        let bytes = safetensors::serialize(views, Some(meta))?;
        crate::fsutil::atomic_write(path, &bytes)
    }

    /// Reads and validates a dataset; every error names the file and the field.
    pub fn load(path: &Path) -> Result<Dataset> {
        let bytes = std::fs::read(path).with_context(|| format!("cannot read dataset {}", path.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("invalid dataset {}", path.display()))
    }

    /// Like [`Dataset::load`], and also checks the dataset fits the environment `spec`.
    pub fn load_for(path: &Path, spec: &EnvSpec) -> Result<Dataset> {
        let ds = Self::load(path)?;
        ds.meta
            .check_fits(spec)
            .with_context(|| format!("dataset {} does not fit {}", path.display(), spec.id))?;
        Ok(ds)
    }

    /// A safetensors file's header: the open file, the header's length and its JSON (the
    /// tensors stay on disk).
    fn read_header(path: &Path) -> Result<(std::fs::File, u64, serde_json::Value)> {
        use std::io::Read;
        let at = || format!("invalid dataset {}", path.display());
        let mut f =
            std::fs::File::open(path).with_context(|| format!("cannot read dataset {}", path.display()))?;
        let mut len = [0u8; 8];
        f.read_exact(&mut len).with_context(at)?;
        let len = u64::from_le_bytes(len);
        anyhow::ensure!(len < 100 << 20, "{}: header of {len} bytes", at());
        let mut header = vec![0u8; len as usize];
        f.read_exact(&mut header).with_context(at)?;
        Ok((f, len, serde_json::from_slice(&header).with_context(at)?))
    }

    /// A dataset file's metadata alone, read from its header (the tensors stay on disk).
    pub fn read_meta(path: &Path) -> Result<DatasetMeta> {
        let at = || format!("invalid dataset {}", path.display());
        let (_, _, header) = Self::read_header(path)?;
        let raw = header["__metadata__"][META_KEY].as_str().with_context(|| {
            format!("{}: header has no \"{META_KEY}\" metadata (not a macflow dataset)", at())
        })?;
        serde_json::from_str(raw).with_context(|| format!("{}: metadata", at()))
    }

    /// The SHA-256 of a dataset file's transitions alone: every tensor's name, dtype, shape
    /// and bytes, in name order, and not the metadata. Two files hold the same data exactly
    /// when their digests agree, whatever their provenance says (a behaviour run's id, its
    /// checkpoints' paths), so this is what a result names as the data it trained on.
    pub fn data_sha256(path: &Path) -> Result<String> {
        use sha2::{Digest, Sha256};
        use std::io::{Read, Seek, SeekFrom};
        let at = || format!("invalid dataset {}", path.display());
        let (mut f, len, header) = Self::read_header(path)?;
        let header = header.as_object().with_context(|| format!("{}: header is not an object", at()))?;
        let mut tensors: Vec<(&String, &serde_json::Value)> =
            header.iter().filter(|(name, _)| name.as_str() != "__metadata__").collect();
        tensors.sort_by(|a, b| a.0.cmp(b.0));
        let mut h = Sha256::new();
        let mut buf = vec![0u8; 1 << 20];
        for (name, t) in tensors {
            let offsets = t["data_offsets"].as_array().with_context(|| format!("{}: tensor {name}", at()))?;
            let (Some(start), Some(end)) = (offsets[0].as_u64(), offsets.get(1).and_then(|v| v.as_u64()))
            else {
                anyhow::bail!("{}: tensor {name}: data_offsets", at());
            };
            anyhow::ensure!(start <= end, "{}: tensor {name}: data_offsets", at());
            // The description first (lengths framed so no two tensors' texts run together).
            let desc = format!("{name}\0{}\0{}\0", t["dtype"], t["shape"]);
            h.update((desc.len() as u64).to_le_bytes());
            h.update(desc.as_bytes());
            f.seek(SeekFrom::Start(8 + len + start)).with_context(at)?;
            let mut left = end - start;
            while left > 0 {
                let n = left.min(buf.len() as u64) as usize;
                f.read_exact(&mut buf[..n]).with_context(at)?;
                h.update(&buf[..n]);
                left -= n as u64;
            }
        }
        Ok(format!("{:x}", h.finalize()))
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Dataset> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| anyhow::anyhow!("not a valid safetensors file: {e}"))?;
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|e| anyhow::anyhow!("bad header: {e}"))?;
        let raw = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(META_KEY))
            .with_context(|| format!("header has no \"{META_KEY}\" metadata (not a macflow dataset)"))?;
        let version: serde_json::Value =
            serde_json::from_str(raw).with_context(|| format!("metadata \"{META_KEY}\" is not JSON"))?;
        match version.get("format_version").and_then(|v| v.as_u64()) {
            Some(v) if v == FORMAT_VERSION as u64 => {}
            Some(v) => bail!("metadata.format_version is {v}; this macflow reads version {FORMAT_VERSION}"),
            None => bail!("metadata.format_version is missing"),
        }
        let meta: DatasetMeta = serde_json::from_value(version).context("metadata")?;
        let d = meta.dims();
        let tensor = |name: &str, dtype: Dtype, shape: Vec<usize>| -> Result<Vec<u8>> {
            let view = st.tensor(name).map_err(|_| anyhow::anyhow!("tensor '{name}' is missing"))?;
            if view.dtype() != dtype {
                bail!("tensor '{name}' has dtype {:?}, expected {:?}", view.dtype(), dtype);
            }
            if view.shape() != shape.as_slice() {
                bail!("tensor '{name}' has shape {:?}, expected {:?} from the metadata", view.shape(), shape);
            }
            Ok(view.data().to_vec())
        };
        let f32s =
            |b: Vec<u8>| b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        let legal_actions = if d.k > 0 {
            Some(tensor("legal_actions", Dtype::U8, vec![d.t, d.n, d.k])?)
        } else {
            if st.names().contains(&"legal_actions") {
                bail!("tensor 'legal_actions' is present but the action spaces are continuous");
            }
            None
        };
        let ds = Dataset {
            observations: f32s(tensor("observations", Dtype::F32, vec![d.t, d.n, d.o])?),
            actions: f32s(tensor("actions", Dtype::F32, vec![d.t, d.n, d.a])?),
            rewards: f32s(tensor("rewards", Dtype::F32, vec![d.t, d.n])?),
            terminals: tensor("terminals", Dtype::U8, vec![d.t])?,
            truncations: tensor("truncations", Dtype::U8, vec![d.t])?,
            states: f32s(tensor("states", Dtype::F32, vec![d.t, d.s])?),
            legal_actions,
            meta,
        };
        ds.validate()?;
        Ok(ds)
    }

    /// Content checks shared by save and load.
    pub fn validate(&self) -> Result<()> {
        let m = &self.meta;
        let d = self.dims();
        if m.format_version != FORMAT_VERSION {
            bail!("metadata.format_version is {}, expected {FORMAT_VERSION}", m.format_version);
        }
        if m.action_spaces.len() != d.n || m.partition.len() != d.n {
            bail!("metadata.obs_dims, action_spaces and partition must all have one entry per agent");
        }
        if d.k > 0 && m.action_spaces.iter().any(|a| !a.is_discrete()) {
            bail!("metadata.action_spaces mixes discrete and continuous agents");
        }
        for (name, len, want) in [
            ("observations", self.observations.len(), d.t * d.n * d.o),
            ("actions", self.actions.len(), d.t * d.n * d.a),
            ("rewards", self.rewards.len(), d.t * d.n),
            ("terminals", self.terminals.len(), d.t),
            ("truncations", self.truncations.len(), d.t),
            ("states", self.states.len(), d.t * d.s),
        ] {
            if len != want {
                bail!("tensor '{name}' has {len} values, expected {want}");
            }
        }
        for (name, v) in [
            ("observations", &self.observations),
            ("actions", &self.actions),
            ("rewards", &self.rewards),
            ("states", &self.states),
        ] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                bail!("tensor '{name}' has a non-finite value {} at flat index {i}", v[i]);
            }
        }
        for (name, v) in [("terminals", &self.terminals), ("truncations", &self.truncations)] {
            if let Some(i) = v.iter().position(|&x| x > 1) {
                bail!("tensor '{name}'[{i}] = {} is not 0 or 1", v[i]);
            }
        }
        for (agent, &od) in m.obs_dims.iter().enumerate() {
            for t in 0..d.t {
                let row = &self.observations[(t * d.n + agent) * d.o..][..d.o];
                if row[od..].iter().any(|&x| x != 0.0) {
                    bail!(
                        "tensor 'observations'[{t}, {agent}] has non-zero padding beyond obs_dims[{agent}] = {od}"
                    );
                }
            }
        }
        for (agent, space) in m.action_spaces.iter().enumerate() {
            for t in 0..d.t {
                let row = &self.actions[(t * d.n + agent) * d.a..][..d.a];
                match space {
                    ActionSpace::Continuous { dim, low, high } => {
                        if let Some(j) =
                            row[..*dim].iter().position(|&x| (x as f64) < *low || (x as f64) > *high)
                        {
                            bail!(
                                "tensor 'actions'[{t}, {agent}, {j}] = {} is outside [{low}, {high}]",
                                row[j]
                            );
                        }
                        if row[*dim..].iter().any(|&x| x != 0.0) {
                            bail!(
                                "tensor 'actions'[{t}, {agent}] has non-zero padding beyond its {dim} dims"
                            );
                        }
                    }
                    ActionSpace::Discrete { n } => {
                        let ones = row[..*n].iter().filter(|&&x| x == 1.0).count();
                        let zeros = row.iter().filter(|&&x| x == 0.0).count();
                        if ones != 1 || zeros != d.a - 1 {
                            bail!("tensor 'actions'[{t}, {agent}] is not a one-hot vector over {n} actions");
                        }
                        if let Some(legal) = &self.legal_actions {
                            let mask = &legal[(t * d.n + agent) * d.k..][..d.k];
                            let a = row.iter().position(|&x| x == 1.0).unwrap_or(0);
                            if mask[a] != 1 {
                                bail!(
                                    "tensor 'actions'[{t}, {agent}] takes action {a}, which 'legal_actions' marks illegal"
                                );
                            }
                        }
                    }
                }
            }
        }
        if let Some(legal) = &self.legal_actions {
            if legal.len() != d.t * d.n * d.k {
                bail!("tensor 'legal_actions' has {} values, expected {}", legal.len(), d.t * d.n * d.k);
            }
            if let Some(i) = legal.iter().position(|&x| x > 1) {
                bail!("tensor 'legal_actions' has value {} at flat index {i} (not 0 or 1)", legal[i]);
            }
        } else if d.k > 0 {
            bail!("discrete dataset without tensor 'legal_actions'");
        }
        let ends = self.terminals.iter().zip(&self.truncations).filter(|(a, b)| **a == 1 || **b == 1).count();
        if ends != m.episodes {
            bail!("metadata.episodes is {}, but {} rows end an episode", m.episodes, ends);
        }
        if d.t > 0 && self.terminals[d.t - 1] == 0 && self.truncations[d.t - 1] == 0 {
            bail!("the last row does not end an episode (tensor 'terminals'/'truncations')");
        }
        Ok(())
    }

    /// Per-episode returns (sum over steps of the mean reward over agents).
    pub fn episode_returns(&self) -> Vec<f64> {
        let n = self.dims().n;
        let mut returns = Vec::new();
        let mut acc = 0.0;
        for t in 0..self.meta.transitions {
            acc += self.rewards[t * n..(t + 1) * n].iter().map(|&r| r as f64).sum::<f64>() / n as f64;
            if self.terminals[t] == 1 || self.truncations[t] == 1 {
                returns.push(acc);
                acc = 0.0;
            }
        }
        returns
    }
}

impl Dataset {
    /// The rows of the episodes that ended within the first `rows` rows (whole episodes
    /// only), with their statistics in the metadata.
    pub fn whole_episodes_within(&self, rows: usize) -> Result<Dataset> {
        let end = (0..rows.min(self.meta.transitions))
            .rev()
            .find(|&t| self.terminals[t] == 1 || self.truncations[t] == 1)
            .map_or(0, |t| t + 1);
        self.rows(0..end)
    }

    /// Rows `range` as a dataset; the range must end at an episode end.
    fn rows(&self, range: std::ops::Range<usize>) -> Result<Dataset> {
        let d = self.dims();
        let slice = |v: &[f32], w: usize| v[range.start * w..range.end * w].to_vec();
        let mut ds = Dataset {
            meta: self.meta.clone(),
            observations: slice(&self.observations, d.n * d.o),
            actions: slice(&self.actions, d.n * d.a),
            rewards: slice(&self.rewards, d.n),
            terminals: self.terminals[range.clone()].to_vec(),
            truncations: self.truncations[range.clone()].to_vec(),
            states: slice(&self.states, d.s),
            legal_actions: self
                .legal_actions
                .as_ref()
                .map(|l| l[range.start * d.n * d.k..range.end * d.n * d.k].to_vec()),
        };
        ds.refresh_statistics();
        ds.validate()?;
        Ok(ds)
    }

    /// `self`'s rows followed by `other`'s, for datasets of one env (same id, partition,
    /// observation depth, dims and action spaces); the result's provenance lists both
    /// parts' metadata.
    pub fn concat(&self, other: &Dataset) -> Result<Dataset> {
        let (a, b) = (&self.meta, &other.meta);
        for (field, same) in [
            ("env_id", a.env_id == b.env_id),
            ("agent_obsk", a.agent_obsk == b.agent_obsk),
            ("partition", a.partition == b.partition),
            ("obs_dims", a.obs_dims == b.obs_dims),
            ("action_spaces", a.action_spaces == b.action_spaces),
            ("state_dim", a.state_dim == b.state_dim),
        ] {
            if !same {
                bail!("the datasets differ in metadata.{field}: they are not of one env");
            }
        }
        let cat = |x: &[f32], y: &[f32]| [x, y].concat();
        let mut ds = Dataset {
            meta: DatasetMeta {
                behaviour_policy: format!("{} + {}", a.behaviour_policy, b.behaviour_policy),
                created_by: format!("macflow {}", env!("CARGO_PKG_VERSION")),
                provenance: Some(serde_json::json!({ "concatenation_of": [a, b] })),
                ..a.clone()
            },
            observations: cat(&self.observations, &other.observations),
            actions: cat(&self.actions, &other.actions),
            rewards: cat(&self.rewards, &other.rewards),
            terminals: [&self.terminals[..], &other.terminals[..]].concat(),
            truncations: [&self.truncations[..], &other.truncations[..]].concat(),
            states: cat(&self.states, &other.states),
            legal_actions: match (&self.legal_actions, &other.legal_actions) {
                (Some(x), Some(y)) => Some([&x[..], &y[..]].concat()),
                _ => None,
            },
        };
        ds.refresh_statistics();
        ds.validate()?;
        Ok(ds)
    }

    /// Recomputes the row and episode counts and return statistics of the metadata.
    fn refresh_statistics(&mut self) {
        self.meta.transitions = self.terminals.len();
        let returns = self.episode_returns();
        self.meta.episodes = returns.len();
        (self.meta.mean_return, self.meta.std_return) = mean_std(&returns);
    }
}

/// Mean and (population) standard deviation.
pub fn mean_std(x: &[f64]) -> (f64, f64) {
    if x.is_empty() {
        return (0.0, 0.0);
    }
    let m = x.iter().sum::<f64>() / x.len() as f64;
    let v = x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / x.len() as f64;
    (m, v.sqrt())
}

impl Dataset {
    /// What `macflow dataset info` and `macflow collect` print.
    pub fn summary(&self) -> String {
        let m = &self.meta;
        let returns = self.episode_returns();
        let (mean, std) = mean_std(&returns);
        let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
        let max = returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let lengths = m.transitions as f64 / m.episodes.max(1) as f64;
        let spaces: Vec<String> = m
            .action_spaces
            .iter()
            .map(|a| match a {
                ActionSpace::Continuous { dim, low, high } => format!("box({dim}, [{low}, {high}])"),
                ActionSpace::Discrete { n } => format!("discrete({n})"),
            })
            .collect();
        let terminal = self.terminals.iter().filter(|&&x| x == 1).count();
        let truncated = self.truncations.iter().filter(|&&x| x == 1).count();
        let provenance = match &m.provenance {
            Some(p) => format!("\nprovenance        {}", serde_json::to_string_pretty(p).unwrap_or_default()),
            None => String::new(),
        };
        format!(
            "env               {env} (agent_obsk {k})\n\
             agents            {n}: {partition}\n\
             observation dims  {obs:?} (state {s})\n\
             action spaces     {spaces}\n\
             behaviour policy  {policy}\n\
             seed              {seed}\n\
             episodes          {eps} ({terminal} terminal, {truncated} truncated, mean length {lengths:.1})\n\
             transitions       {t}\n\
             return            mean {mean:.3}  std {std:.3}  min {min:.3}  max {max:.3}\n\
             format            macflow dataset v{v}, written by {by}{provenance}",
            env = m.env_id,
            k = m.agent_obsk,
            n = m.obs_dims.len(),
            partition = m.partition.join(" | "),
            obs = m.obs_dims,
            s = m.state_dim,
            spaces = spaces.join(", "),
            policy = m.behaviour_policy,
            seed = m.seed,
            eps = m.episodes,
            t = m.transitions,
            v = m.format_version,
            by = m.created_by,
        )
    }
}
