//! Benchmark datasets of graded quality, made by one command from behaviour policies this
//! project trains itself (`macflow dataset make <recipe.toml>`), by the recipe D4RL's and
//! OMAR's datasets follow:
//!
//! 1. **Behaviour training**: MATD3 online from scratch through the process graph, in
//!    lockstep (so a recipe and a seed give the same policies), evaluated every
//!    `eval_every` updates with its exploration noise off; every evaluation keeps the
//!    networks (the policy pool, `<behaviour run>/policies/`).
//! 2. **Expert** = the best-evaluating pool checkpoint; **Medium** = among the checkpoints
//!    up to the Expert's, the one whose evaluation return is closest to
//!    `random + medium_fraction × (expert − random)`, where `random` is the uniform random
//!    policy's return on the same evaluation episodes (D4RL's normalized score: a Medium
//!    policy scores `100 × medium_fraction`). Each collects at least `transitions`
//!    transitions (whole episodes) with Gaussian noise of std `collect_noise` on its
//!    actions, as the behaviour policy explored. The evaluations picked on are the
//!    behaviour run's own, exploration off (`select_by = "greedy"`), or each checkpoint
//!    evaluated again as it will collect, with that noise (`"collection"`,
//!    [`SelectBy`]).
//! 3. **Medium-Replay** = the behaviour run's own rollouts up to the Medium checkpoint:
//!    every episode that ended within the env steps that checkpoint had seen.
//! 4. **Medium-Expert** = Medium's rows followed by Expert's.
//! 5. **Random** = at least `transitions` transitions of the uniform random policy.
//!
//! Everything lands in `<data_dir>/<scenario>/<kind>.safetensors` with provenance in each
//! file's metadata, and `<data_dir>/<scenario>/datasets.json` indexes them (file, sha256,
//! transitions, episodes, returns, checkpoint and its evaluation). Every file is written
//! atomically; a second call finds what is made and skips it; a call after a kill resumes
//! the behaviour run from its last checkpoint (exactly, as it runs in lockstep) and
//! collects again a dataset that was being collected.
use crate::data::Dataset;
use crate::data::collect::{Until, collect_until};
use crate::env::{EnvOptions, RandomPolicy, make_env};
use crate::eval::{EvalLog, EvalRow, evaluate_policy};
use crate::fsutil::atomic_write;
use crate::runtime::{learner_node::pool_checkpoint, supervisor};
use crate::seeds::{self, Stream};
use anyhow::{Context, Result, bail, ensure};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The dataset kinds, in the order they are made (a kind's inputs come before it).
pub const KINDS: &[&str] = &["random", "expert", "medium", "medium-replay", "medium-expert"];

/// A recipe: `configs/datasets/<scenario>.toml`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    /// Names the output folders: `<data_dir>/<scenario>/`, `<run_dir>/<scenario>/`.
    pub scenario: String,
    /// Environment id (`macflow env list`).
    pub env: String,
    #[serde(default = "one")]
    pub agent_obsk: usize,
    /// Seeds the behaviour run and every collection.
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "data_dir")]
    pub data_dir: PathBuf,
    #[serde(default = "run_dir")]
    pub run_dir: PathBuf,
    /// The kinds to make, a subset of [`KINDS`].
    pub kinds: Vec<String>,
    /// Transitions each collected kind holds at least (whole episodes); Medium-Expert
    /// holds both of its parts.
    #[serde(default = "transitions")]
    pub transitions: usize,
    /// Medium's normalized score: the fraction of the way from the random policy's return
    /// to the Expert's.
    #[serde(default = "medium_fraction")]
    pub medium_fraction: f64,
    /// Std of the Gaussian noise on the checkpoints' actions while collecting.
    #[serde(default = "collect_noise")]
    pub collect_noise: f64,
    /// Episodes of each evaluation behind the normalization references ([`References`]).
    #[serde(default = "reference_episodes")]
    pub reference_episodes: usize,
    /// Which evaluations of the pool Expert and Medium are picked on.
    #[serde(default)]
    pub select_by: SelectBy,
    /// Episodes of each pool checkpoint's evaluation with `select_by = "collection"`.
    #[serde(default = "select_episodes")]
    pub select_episodes: usize,
    /// The CPU kernels the making runs on. The same recipe gives the same datasets on every
    /// CPU with these kernels and other datasets on other kernels, so the recipe names them
    /// and `macflow dataset make` refuses to run on others.
    #[serde(default)]
    pub kernels: Kernels,
    /// The behaviour run: a process graph's algorithm and phases (`offline_steps` is 0).
    pub behaviour: BehaviourRun,
    /// Per kind, the data sha256 ([`crate::data::Dataset::data_sha256`]) of the published
    /// making: the datasets docs/datasets.md lists and the committed sweeps trained on.
    /// `make` checks each kind against it as soon as the kind is made or found, and stops at
    /// the first that differs, since every sweep beside the committed cells would refuse
    /// those datasets, hours later ([`make`]'s `allow_unpublished` goes on instead).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub published: BTreeMap<String, String>,
}

/// Which evaluations of the policy pool Expert and Medium are picked on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SelectBy {
    /// The behaviour run's evaluations, exploration off (its `eval_episodes`).
    #[default]
    Greedy,
    /// Each checkpoint evaluated again with `collect_noise` on its actions, over
    /// `select_episodes` episodes: the return its data will have. Where episodes end when
    /// the robot falls (Hopper, Ant), a checkpoint can be the best without noise and fall
    /// early with it, and its "Expert" data then returns a fraction of its evaluation.
    Collection,
}

/// The kernels a making runs on ([`crate::nn::kernels`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernels {
    /// AVX2 and FMA: every x86-64 CPU of the last decade makes the same bits.
    #[default]
    Avx2,
    /// AVX-512: only CPUs with it; what MPE Spread's published tables were made on.
    Avx512,
}

impl Kernels {
    /// Their name in a recipe and in a dataset's provenance.
    pub fn name(self) -> &'static str {
        match self {
            Kernels::Avx2 => "avx2",
            Kernels::Avx512 => "avx512",
        }
    }

    /// The value of [`crate::nn::KERNELS_VAR`] that selects them.
    pub fn var_value(self) -> &'static str {
        match self {
            Kernels::Avx2 => "avx2",
            Kernels::Avx512 => "native",
        }
    }
}

/// The behaviour run's part of a process graph (see `runtime::graph`).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BehaviourRun {
    #[serde(default = "matd3")]
    pub algo: String,
    #[serde(default)]
    pub algo_config: toml::Table,
    /// `[phases]` of the graph, without `offline_steps` (always 0 here).
    pub phases: toml::Table,
    #[serde(default)]
    pub runtime: toml::Table,
}

fn one() -> usize {
    1
}
fn data_dir() -> PathBuf {
    "data".into()
}
fn run_dir() -> PathBuf {
    "runs/datasets".into()
}
fn transitions() -> usize {
    1_000_000
}
fn medium_fraction() -> f64 {
    0.4
}
fn collect_noise() -> f64 {
    0.1
}
fn reference_episodes() -> usize {
    100
}
fn select_episodes() -> usize {
    30
}
fn matd3() -> String {
    "matd3".into()
}

impl Recipe {
    /// Reads and checks `path`; every error names the file and the key.
    pub fn load(path: &Path) -> Result<Recipe> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read recipe {}", path.display()))?;
        let r: Recipe = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end()))?;
        r.check(path)?;
        Ok(r)
    }

    fn check(&self, path: &Path) -> Result<()> {
        let f = path.display();
        make_env(&self.env, &EnvOptions { agent_obsk: self.agent_obsk })
            .with_context(|| format!("{f}: env"))?;
        ensure!(!self.kinds.is_empty(), "{f}: kinds is empty; choose from {}", KINDS.join(", "));
        for k in &self.kinds {
            ensure!(
                KINDS.contains(&k.as_str()),
                "{f}: kinds: unknown kind '{k}'; known: {}",
                KINDS.join(", ")
            );
        }
        for (k, digest) in &self.published {
            ensure!(
                self.kinds.contains(k),
                "{f}: published.{k}: not one of the recipe's kinds ({})",
                self.kinds.join(", ")
            );
            ensure!(
                digest.len() == 64
                    && digest.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b)),
                "{f}: published.{k}: a data sha256 is 64 lowercase hex digits, got {digest:?}"
            );
        }
        ensure!(self.transitions > 0, "{f}: transitions must be positive");
        ensure!(
            self.medium_fraction > 0.0 && self.medium_fraction < 1.0,
            "{f}: medium_fraction must be in (0, 1), got {}",
            self.medium_fraction
        );
        ensure!(self.collect_noise >= 0.0, "{f}: collect_noise must be ≥ 0");
        ensure!(self.reference_episodes > 0, "{f}: reference_episodes must be positive");
        ensure!(self.select_episodes > 0, "{f}: select_episodes must be positive");
        let ph = &self.behaviour.phases;
        ensure!(
            !ph.contains_key("offline_steps"),
            "{f}: behaviour.phases.offline_steps: a behaviour run trains online from scratch"
        );
        ensure!(
            ph.get("lockstep").is_none_or(|v| v.as_bool() == Some(true)),
            "{f}: behaviour.phases.lockstep must be true (a recipe and a seed give the same datasets)"
        );
        ensure!(
            ph.get("eval_every").and_then(|v| v.as_integer()).is_some_and(|v| v > 0),
            "{f}: behaviour.phases.eval_every must be a positive integer (the policy pool)"
        );
        if self.needs_behaviour() {
            let graph: crate::runtime::graph::Graph =
                toml::Value::Table(self.behaviour_graph())
                    .try_into()
                    .map_err(|e| anyhow::anyhow!("{f}: [behaviour]: {}", e.to_string().trim_end()))?;
            graph.validate(path).with_context(|| format!("{f}: [behaviour]"))?;
        }
        Ok(())
    }

    /// The recipe at toy size (`--tiny`): the same pipeline in a couple of minutes, into
    /// `<scenario>-tiny` folders so that it never mixes with full-size files.
    pub fn tiny(mut self) -> Recipe {
        self.scenario = format!("{}-tiny", self.scenario);
        // Toy-size datasets are other data than the published making's.
        self.published.clear();
        self.transitions = 2_000;
        self.reference_episodes = 3;
        self.select_episodes = 2;
        self.behaviour.algo_config.insert("hidden".into(), toml::Value::Array(vec![32.into(), 32.into()]));
        for (k, v) in [
            ("online_steps", 3_000),
            ("learning_starts", 500),
            ("batch_size", 64),
            ("eval_every", 500),
            ("eval_episodes", 2),
            ("checkpoint_every", 500),
            ("publish_every", 50),
        ] {
            self.behaviour.phases.insert(k.into(), toml::Value::Integer(v));
        }
        self
    }

    fn needs_behaviour(&self) -> bool {
        self.kinds.iter().any(|k| k != "random")
    }

    pub fn out_dir(&self) -> PathBuf {
        self.data_dir.join(&self.scenario)
    }

    pub fn behaviour_dir(&self) -> PathBuf {
        self.run_dir.join(&self.scenario).join("behaviour")
    }

    /// The behaviour run's process graph (TOML table).
    fn behaviour_graph(&self) -> toml::Table {
        let mut phases = self.behaviour.phases.clone();
        phases.insert("offline_steps".into(), 0.into());
        phases.insert("lockstep".into(), true.into());
        let mut g = toml::Table::new();
        g.insert("name".into(), format!("{}-behaviour", self.scenario).into());
        g.insert("env".into(), self.env.clone().into());
        g.insert("agent_obsk".into(), (self.agent_obsk as i64).into());
        g.insert("algo".into(), self.behaviour.algo.clone().into());
        g.insert("algo_config".into(), self.behaviour.algo_config.clone().into());
        g.insert("seed".into(), (self.seed as i64).into());
        g.insert("out".into(), self.run_dir.join(&self.scenario).display().to_string().into());
        g.insert("phases".into(), phases.into());
        g.insert("runtime".into(), self.behaviour.runtime.clone().into());
        g
    }
}

/// One dataset's entry in `datasets.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetEntry {
    pub file: PathBuf,
    /// The file's SHA-256 (its bytes, metadata included: it differs between two makings of
    /// the same data, whose behaviour runs have their own run ids).
    pub sha256: String,
    /// The SHA-256 of the transitions alone ([`crate::data::Dataset::data_sha256`]): equal
    /// for two makings of the same data ("" in an index written before the field existed).
    #[serde(default)]
    pub data_sha256: String,
    pub transitions: usize,
    pub episodes: usize,
    pub return_mean: f64,
    pub return_std: f64,
    pub return_min: f64,
    pub return_max: f64,
    /// The pool checkpoint the data came from (Expert, Medium; Medium-Replay's cut point).
    pub checkpoint: Option<CheckpointRef>,
    pub collect_noise: Option<f64>,
    pub seed: Option<u64>,
}

/// A pool checkpoint with its evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointRef {
    pub path: PathBuf,
    pub sha256: String,
    pub eval: EvalRow,
}

/// The returns a normalized score runs between (`[report] normalize` of a sweep): the
/// uniform random policy's and the Expert checkpoint's (exploration off), each the mean
/// over `episodes` evaluation episodes of their own. The behaviour run's evaluations use
/// few episodes (10), which suits picking checkpoints on the same episodes but leaves
/// each reference a standard error of up to a third of the distance between them on MPE
/// Spread (docs/datasets.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct References {
    pub random: f64,
    pub random_std: f64,
    pub expert: f64,
    pub expert_std: f64,
    pub episodes: usize,
    /// The episodes' seed (`seeds::seed_of(recipe seed, Evaluation, 1)`).
    pub seed: u64,
    /// The Expert checkpoint evaluated.
    pub expert_checkpoint_sha256: String,
}

impl References {
    /// Evaluates both policies over the recipe's `reference_episodes`, on the same episodes.
    fn evaluate(recipe: &Recipe, expert: &CheckpointRef) -> Result<References> {
        let seed = seeds::seed_of(recipe.seed, Stream::Evaluation, 1);
        let mut env = make_env(&recipe.env, &EnvOptions { agent_obsk: recipe.agent_obsk })?;
        let random = evaluate_policy(&mut RandomPolicy, env.as_mut(), recipe.reference_episodes, seed)?;
        let expert_eval = crate::train::eval_checkpoint(
            &expert.path,
            &recipe.env,
            recipe.reference_episodes,
            seed,
            crate::nn::DeviceKind::Flex,
            recipe.agent_obsk,
        )?;
        Ok(References {
            random: random.mean_return,
            random_std: random.std_return,
            expert: expert_eval.mean_return,
            expert_std: expert_eval.std_return,
            episodes: recipe.reference_episodes,
            seed,
            expert_checkpoint_sha256: expert.sha256.clone(),
        })
    }
}

/// The evaluations of the policy pool that Expert and Medium are picked on
/// ([`Recipe::select_by`]): a row per pool checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    pub by: SelectBy,
    pub episodes: usize,
    /// The episodes' seed: every checkpoint and the random policy meet the same episodes.
    pub seed: u64,
    /// The uniform random policy's return on those episodes (without noise).
    pub random_return: f64,
    pub rows: Vec<EvalRow>,
}

/// `<data_dir>/<scenario>/datasets.json`.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Index {
    pub scenario: String,
    pub env: String,
    /// The recipe as it was used.
    pub recipe: Option<Recipe>,
    pub behaviour_run: Option<PathBuf>,
    /// The uniform random policy's return on the behaviour run's evaluation episodes
    /// (what Medium's pick measures against, beside the pool's evaluations on the same
    /// episodes).
    pub random_return: Option<f64>,
    /// The normalization references, once the Expert exists.
    #[serde(default)]
    pub references: Option<References>,
    /// The evaluations Expert and Medium were picked on.
    #[serde(default)]
    pub selection: Option<Selection>,
    pub kinds: BTreeMap<String, DatasetEntry>,
    pub program: String,
}

impl Index {
    pub fn path(out_dir: &Path) -> PathBuf {
        out_dir.join("datasets.json")
    }

    pub fn load(out_dir: &Path) -> Result<Option<Index>> {
        let p = Self::path(out_dir);
        if !p.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&p).with_context(|| format!("read {}", p.display()))?;
        Ok(Some(serde_json::from_str(&text).with_context(|| format!("{}", p.display()))?))
    }

    fn save(&self, out_dir: &Path) -> Result<()> {
        atomic_write(&Self::path(out_dir), serde_json::to_string_pretty(self)?.as_bytes())
    }
}

/// The hex SHA-256 of a file.
pub fn sha256_file(path: &Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    let mut f = std::fs::File::open(path).with_context(|| format!("open {}", path.display()))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h).with_context(|| format!("read {}", path.display()))?;
    Ok(format!("{:x}", h.finalize()))
}

/// The Expert row: the best evaluation return (the earliest of equals).
pub fn pick_expert(rows: &[EvalRow]) -> Result<&EvalRow> {
    rows.iter()
        .reduce(|best, r| if r.mean_return > best.mean_return { r } else { best })
        .context("the behaviour run has no evaluations")
}

/// The Medium row: among the rows up to the Expert's update count, the one whose return
/// is closest to `random + fraction × (expert − random)` (the earliest of equals).
pub fn pick_medium<'a>(rows: &'a [EvalRow], expert: &'a EvalRow, random: f64, fraction: f64) -> &'a EvalRow {
    let target = random + fraction * (expert.mean_return - random);
    rows.iter()
        .filter(|r| r.updates <= expert.updates)
        .reduce(
            |best, r| {
                if (r.mean_return - target).abs() < (best.mean_return - target).abs() { r } else { best }
            },
        )
        .unwrap_or(expert)
}

/// What `make` did.
#[derive(Debug, Serialize)]
pub struct MakeReport {
    pub out_dir: PathBuf,
    pub made: Vec<String>,
    pub already_present: Vec<String>,
    /// The normalization references, if evaluated by this call.
    pub references: Option<References>,
    /// Per kind with a `published` digest: whether its data equal the published making's.
    pub published: BTreeMap<String, bool>,
}

/// `macflow dataset make`: makes the recipe's `kinds` (or `only`, a subset), skipping
/// what is made. A kind whose data differ from the recipe's `published` digest stops it
/// with an error (the file is kept: it is a whole dataset, only not the published one),
/// unless `allow_unpublished`, where it is reported in [`MakeReport::published`].
pub fn make(
    recipe_file: &Path,
    recipe: &Recipe,
    only: Option<&[String]>,
    allow_unpublished: bool,
    progress: bool,
) -> Result<MakeReport> {
    let kinds: Vec<String> = match only {
        Some(only) => {
            for k in only {
                ensure!(
                    KINDS.contains(&k.as_str()),
                    "--kinds: unknown kind '{k}'; known: {}",
                    KINDS.join(", ")
                );
            }
            only.to_vec()
        }
        None => recipe.kinds.clone(),
    };
    let running = crate::nn::kernels();
    ensure!(
        running == recipe.kernels.name(),
        "{}: kernels = \"{}\", but this process runs the {running} kernels ({}={}); on these the \
         recipe makes other datasets. `macflow dataset make` sets the variable from the recipe when it \
         is unset; a CPU without them cannot make this recipe's datasets",
        recipe_file.display(),
        recipe.kernels.name(),
        crate::nn::KERNELS_VAR,
        std::env::var(crate::nn::KERNELS_VAR).unwrap_or_else(|_| "unset".into()),
    );
    let out = recipe.out_dir();
    // Made, and held: two makings of one recipe would train one behaviour run from two
    // processes.
    let _claim = crate::fsutil::lock_dir(&out, "macflow dataset make")?;
    let mut index = Index::load(&out)?.unwrap_or_default();
    if let (Some(before), false) = (&index.recipe, index.kinds.is_empty()) {
        let changed = recipe_changes(before, recipe)?;
        ensure!(
            changed.is_empty(),
            "{}: its datasets were made by another recipe (keys that differ in {}: {}); move that folder \
             away (or set another data_dir) to make them by this one",
            out.display(),
            recipe_file.display(),
            changed.join(", ")
        );
    }
    index.scenario = recipe.scenario.clone();
    index.env = recipe.env.clone();
    index.recipe = Some(recipe.clone());
    index.program = format!("macflow {}", env!("CARGO_PKG_VERSION"));
    let mut report = MakeReport {
        out_dir: out.clone(),
        made: vec![],
        already_present: vec![],
        references: None,
        published: BTreeMap::new(),
    };
    let check = |kind: &str, entry: &DatasetEntry| {
        check_published(recipe_file, recipe, kind, entry, allow_unpublished)
            .map(|same| same.map(|same| (kind.to_string(), same)))
    };
    // A kind's inputs are made first, in KINDS order.
    let mut wanted: Vec<&str> = KINDS.iter().copied().filter(|k| kinds.iter().any(|w| w == k)).collect();
    if wanted.contains(&"medium-expert") {
        for dep in ["expert", "medium"] {
            if !wanted.contains(&dep) {
                wanted.push(dep);
            }
        }
        wanted.sort_by_key(|k| KINDS.iter().position(|x| x == k));
    }
    let spec = make_env(&recipe.env, &EnvOptions { agent_obsk: recipe.agent_obsk })?.spec().clone();
    let mut pool: Option<Pool> = None;
    for kind in wanted {
        let file = out.join(format!("{kind}.safetensors"));
        if let Some(e) = index.kinds.get(kind)
            && file.exists()
            && sha256_file(&file)? == e.sha256
        {
            report.published.extend(check(kind, e)?);
            report.already_present.push(kind.to_string());
            continue;
        }
        let (ds, checkpoint, noise, seed) = match kind {
            "random" => {
                let seed = seeds::seed_of(recipe.seed, Stream::Collection, 0);
                (collect_kind(recipe, &mut RandomPolicy, seed, "random", progress)?, None, None, Some(seed))
            }
            _ => {
                if pool.is_none() {
                    pool = Some(Pool::train(recipe_file, recipe, progress)?);
                }
                let pool = pool.as_ref().expect("just made");
                index.behaviour_run = Some(pool.run_dir.clone());
                index.random_return = Some(pool.selection.random_return);
                index.selection = Some(pool.selection.clone());
                match kind {
                    "expert" | "medium" => {
                        let row = if kind == "expert" { &pool.expert } else { &pool.medium };
                        let ck = pool.checkpoint(row)?;
                        let seed = seeds::seed_of(
                            recipe.seed,
                            Stream::Collection,
                            if kind == "expert" { 1 } else { 2 },
                        );
                        let overrides = serde_json::json!({ "exploration_noise": recipe.collect_noise });
                        let mut policy = crate::train::CheckpointPolicy::load_with(
                            &ck.path,
                            &spec,
                            crate::nn::DeviceKind::Flex,
                            Some(&overrides),
                        )?;
                        let ds = collect_kind(recipe, &mut policy, seed, kind, progress)?;
                        (ds, Some(ck), Some(recipe.collect_noise), Some(seed))
                    }
                    "medium-replay" => {
                        let rollouts = Dataset::load_for(&pool.run_dir.join("rollouts.safetensors"), &spec)?;
                        let ds = rollouts.whole_episodes_within(pool.medium.env_steps as usize)?;
                        ensure!(
                            ds.meta.transitions > 0,
                            "medium-replay: no episode of the behaviour run ended before the Medium checkpoint (env step {})",
                            pool.medium.env_steps
                        );
                        (ds, Some(pool.checkpoint(&pool.medium)?), None, None)
                    }
                    "medium-expert" => {
                        let medium = Dataset::load_for(&out.join("medium.safetensors"), &spec)?;
                        let expert = Dataset::load_for(&out.join("expert.safetensors"), &spec)?;
                        (medium.concat(&expert)?, None, None, None)
                    }
                    _ => unreachable!("KINDS are matched above"),
                }
            }
        };
        let mut ds = ds;
        ds.meta.provenance = Some(serde_json::json!({
            "kind": kind,
            "scenario": recipe.scenario,
            "recipe_file": recipe_file,
            // What the data should hash to is no part of the data's provenance.
            "recipe": Recipe { published: BTreeMap::new(), ..recipe.clone() },
            "behaviour_run": index.behaviour_run,
            "checkpoint": checkpoint,
            "collect_noise": noise,
            "seed": seed,
            "kernels": crate::nn::kernels(),
            "parts": ds.meta.provenance.take(),
        }));
        ds.save(&file)?;
        let returns = ds.episode_returns();
        let (min, max) =
            returns.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &r| (a.min(r), b.max(r)));
        index.kinds.insert(
            kind.to_string(),
            DatasetEntry {
                file: file.clone(),
                sha256: sha256_file(&file)?,
                data_sha256: crate::data::Dataset::data_sha256(&file)?,
                transitions: ds.meta.transitions,
                episodes: ds.meta.episodes,
                return_mean: ds.meta.mean_return,
                return_std: ds.meta.std_return,
                return_min: min,
                return_max: max,
                checkpoint,
                collect_noise: noise,
                seed,
            },
        );
        index.save(&out)?;
        report.published.extend(check(kind, &index.kinds[kind])?);
        if progress {
            eprintln!(
                "{kind}: {} transitions, {} episodes, return {:.1} ± {:.1} → {}",
                ds.meta.transitions,
                ds.meta.episodes,
                ds.meta.mean_return,
                ds.meta.std_return,
                file.display()
            );
        }
        report.made.push(kind.to_string());
    }
    // The references follow the Expert checkpoint and the recipe's episode count. They
    // need the checkpoint itself: a data folder copied without its behaviour run keeps the
    // references it has.
    if let Some(expert) = index.kinds.get("expert").and_then(|e| e.checkpoint.clone()) {
        let seed = seeds::seed_of(recipe.seed, Stream::Evaluation, 1);
        let current = index.references.as_ref().is_some_and(|r| {
            r.episodes == recipe.reference_episodes
                && r.seed == seed
                && r.expert_checkpoint_sha256 == expert.sha256
        });
        if !current && expert.path.exists() {
            let references = References::evaluate(recipe, &expert)?;
            index.references = Some(references.clone());
            index.save(&out)?;
            report.references = Some(references);
        }
    }
    Ok(report)
}

/// Whether `entry`'s data are the published making of `kind` (`None`: the recipe has no
/// digest for it). Other data are an error unless `allow_unpublished`, where they are
/// reported on stderr.
fn check_published(
    recipe_file: &Path,
    recipe: &Recipe,
    kind: &str,
    entry: &DatasetEntry,
    allow_unpublished: bool,
) -> Result<Option<bool>> {
    let Some(want) = recipe.published.get(kind) else { return Ok(None) };
    // An index written before `data_sha256` existed has "" there.
    let got = match entry.data_sha256.as_str() {
        "" => Dataset::data_sha256(&entry.file)?,
        d => d.to_string(),
    };
    if &got == want {
        return Ok(Some(true));
    }
    let what = format!(
        "{}: published.{kind}: {} has data sha256 {got}, not the published making's {want}: other \
         datasets than docs/datasets.md lists, which the sweeps beside the committed cells refuse",
        recipe_file.display(),
        entry.file.display()
    );
    ensure!(
        allow_unpublished,
        "{what}. The file is kept; pass --allow-unpublished to make the other kinds anyway, and sweep \
         them into a folder of their own (`macflow sweep FILE --out DIR`)"
    );
    eprintln!("warning: {what}");
    Ok(Some(false))
}

/// The recipe keys whose values differ between `before` (as a data folder's datasets were
/// made) and `now`. `kinds` and `reference_episodes` may change: a kind is added or left out,
/// and the references are evaluated again for a new episode count; `data_dir` and
/// `run_dir` say where the folders are, which may have moved; `published` is what the data
/// should hash to, not how they are made.
fn recipe_changes(before: &Recipe, now: &Recipe) -> Result<Vec<String>> {
    let (before, now) = (serde_json::to_value(before)?, serde_json::to_value(now)?);
    let (Some(before), Some(now)) = (before.as_object(), now.as_object()) else {
        bail!("a recipe serializes to an object")
    };
    Ok(now
        .iter()
        .filter(|(k, v)| {
            !matches!(k.as_str(), "kinds" | "reference_episodes" | "data_dir" | "run_dir" | "published")
                && before.get(*k) != Some(v)
        })
        .map(|(k, _)| k.clone())
        .collect())
}

/// Collects one kind with a progress bar.
fn collect_kind(
    recipe: &Recipe,
    policy: &mut dyn crate::env::BehaviourPolicy,
    seed: u64,
    kind: &str,
    progress: bool,
) -> Result<Dataset> {
    let mut env = make_env(&recipe.env, &EnvOptions { agent_obsk: recipe.agent_obsk })?;
    let bar = if progress {
        indicatif::ProgressBar::new(recipe.transitions as u64).with_style(
            indicatif::ProgressStyle::with_template(&format!(
                "collect {kind:<7} {{bar:30}} {{pos}}/{{len}} transitions  eta {{eta}}  {{msg}}"
            ))
            .expect("template"),
        )
    } else {
        indicatif::ProgressBar::hidden()
    };
    let ds = collect_until(
        env.as_mut(),
        policy,
        Until::Transitions(recipe.transitions),
        seed,
        recipe.agent_obsk,
        |_, rows, ret| {
            bar.set_position(rows.min(recipe.transitions) as u64);
            bar.set_message(format!("last return {ret:.1}"));
        },
    )?;
    bar.finish_and_clear();
    Ok(ds)
}

/// The finished behaviour run and the checkpoints picked from its pool.
struct Pool {
    run_dir: PathBuf,
    expert: EvalRow,
    medium: EvalRow,
    selection: Selection,
}

impl Pool {
    /// Runs (or resumes, or finds finished) the behaviour run, then picks Expert and
    /// Medium from its evaluations.
    fn train(recipe_file: &Path, recipe: &Recipe, progress: bool) -> Result<Pool> {
        let run_dir = recipe.behaviour_dir();
        if !supervisor::is_complete(&run_dir) {
            if crate::runtime::graph::RunInfo::path(&run_dir).exists() {
                supervisor::resume(&run_dir, progress)?;
            } else {
                let graph_file = recipe.run_dir.join(&recipe.scenario).join("behaviour.toml");
                atomic_write(&graph_file, toml::to_string(&recipe.behaviour_graph())?.as_bytes())?;
                supervisor::run_in(&graph_file, &run_dir, progress)
                    .with_context(|| format!("the behaviour run of {}", recipe_file.display()))?;
            }
            ensure!(
                supervisor::is_complete(&run_dir),
                "the behaviour run in {} did not complete; run the same command again to resume it",
                run_dir.display()
            );
        }
        let rows = EvalLog::read(&EvalLog::path(&run_dir))?;
        let selection = match recipe.select_by {
            SelectBy::Greedy => {
                let info = crate::runtime::graph::RunInfo::load(&run_dir)?;
                let (episodes, seed) =
                    (info.graph.phases.eval_episodes, seeds::seed_of(info.graph.seed, Stream::Evaluation, 0));
                let mut env = make_env(&recipe.env, &EnvOptions { agent_obsk: recipe.agent_obsk })?;
                let random_return =
                    evaluate_policy(&mut RandomPolicy, env.as_mut(), episodes, seed)?.mean_return;
                Selection { by: SelectBy::Greedy, episodes, seed, random_return, rows }
            }
            SelectBy::Collection => Self::evaluate_as_collecting(recipe, &run_dir, &rows, progress)?,
        };
        let expert = pick_expert(&selection.rows)?.clone();
        let medium =
            pick_medium(&selection.rows, &expert, selection.random_return, recipe.medium_fraction).clone();
        Ok(Pool { run_dir, expert, medium, selection })
    }

    /// `select_by = "collection"`: every pool checkpoint of `rows` evaluated again with the
    /// collection noise, all on the same `select_episodes` episodes.
    fn evaluate_as_collecting(
        recipe: &Recipe,
        run_dir: &Path,
        rows: &[EvalRow],
        progress: bool,
    ) -> Result<Selection> {
        let seed = seeds::seed_of(recipe.seed, Stream::Evaluation, 3);
        let episodes = recipe.select_episodes;
        let mut env = make_env(&recipe.env, &EnvOptions { agent_obsk: recipe.agent_obsk })?;
        let spec = env.spec().clone();
        let random_return = evaluate_policy(&mut RandomPolicy, env.as_mut(), episodes, seed)?.mean_return;
        let overrides = serde_json::json!({ "exploration_noise": recipe.collect_noise });
        let bar = if progress {
            indicatif::ProgressBar::new(rows.len() as u64).with_style(
                indicatif::ProgressStyle::with_template(
                    "select  {bar:30} {pos}/{len} pool checkpoints with noise  {msg}",
                )
                .expect("template"),
            )
        } else {
            indicatif::ProgressBar::hidden()
        };
        let mut noisy = Vec::with_capacity(rows.len());
        for row in rows {
            let path = pool_checkpoint(run_dir, row.updates);
            let mut policy = crate::train::CheckpointPolicy::load_with(
                &path,
                &spec,
                crate::nn::DeviceKind::Flex,
                Some(&overrides),
            )?;
            let r = evaluate_policy(&mut policy, env.as_mut(), episodes, seed).with_context(|| {
                format!("evaluating {} with noise {}", path.display(), recipe.collect_noise)
            })?;
            bar.inc(1);
            bar.set_message(format!("update {}: {:.1}", row.updates, r.mean_return));
            noisy.push(EvalRow::new(row.phase, row.updates, row.env_steps, &r));
        }
        bar.finish_and_clear();
        Ok(Selection { by: SelectBy::Collection, episodes, seed, random_return, rows: noisy })
    }

    fn checkpoint(&self, row: &EvalRow) -> Result<CheckpointRef> {
        let path = pool_checkpoint(&self.run_dir, row.updates);
        if !path.exists() {
            bail!("the policy pool has no checkpoint for update {} ({})", row.updates, path.display());
        }
        Ok(CheckpointRef { sha256: sha256_file(&path)?, path, eval: row.clone() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::EvalPhase;

    fn row(updates: u64, mean_return: f64) -> EvalRow {
        EvalRow {
            phase: EvalPhase::Online,
            updates,
            env_steps: updates + 100,
            episodes: 5,
            mean_return,
            std_return: 1.0,
            min_return: mean_return - 1.0,
            max_return: mean_return + 1.0,
        }
    }

    #[test]
    fn expert_is_the_best_and_medium_the_closest_to_the_fraction_before_it() {
        // random −100, expert 300 at update 400: the 0.4 target is −100 + 0.4·400 = 60.
        let rows =
            [row(0, -90.0), row(100, 20.0), row(200, 70.0), row(300, 55.0), row(400, 300.0), row(500, 62.0)];
        let expert = pick_expert(&rows).unwrap();
        assert_eq!(expert.updates, 400);
        // 55 (|−5|) beats 70 (|10|); 62 (|2|) is after the expert, so not a candidate.
        assert_eq!(pick_medium(&rows, expert, -100.0, 0.4).updates, 300);
        // Equals: the earliest.
        let tie = [row(0, 10.0), row(100, 50.0), row(200, 50.0)];
        assert_eq!(pick_expert(&tie).unwrap().updates, 100);
        assert!(pick_expert(&[]).is_err());
    }

    #[test]
    fn the_rules_pick_from_a_hand_made_evals_csv() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("evals.csv");
        std::fs::write(
            &path,
            "phase,updates,env_steps,episodes,mean_return,std_return,min_return,max_return\n\
             offline,0,0,10,-50.0,5.0,-60.0,-40.0\n\
             online,1000,2000,10,400.0,50.0,300.0,500.0\n\
             online,2000,3000,10,900.0,80.0,700.0,1000.0\n\
             online,3000,4000,10,2000.0,90.0,1800.0,2200.0\n\
             online,4000,5000,10,1800.0,90.0,1600.0,2000.0\n",
        )
        .unwrap();
        let rows = EvalLog::read(&path).unwrap();
        let expert = pick_expert(&rows).unwrap();
        assert_eq!((expert.updates, expert.env_steps), (3000, 4000));
        // random 0: target 0.4 × 2000 = 800, nearest 900 (update 2000).
        assert_eq!(pick_medium(&rows, expert, 0.0, 0.4).updates, 2000);
        // random −2000: target −2000 + 0.4 × 4000 = −400, nearest −50 (update 0).
        assert_eq!(pick_medium(&rows, expert, -2000.0, 0.4).updates, 0);
        std::fs::write(&path, "phase,updates\nonline,x\n").unwrap();
        let err = format!("{:#}", EvalLog::read(&path).unwrap_err());
        assert!(err.contains("evals.csv: row 1"), "{err}");
    }
}
