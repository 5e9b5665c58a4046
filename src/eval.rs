//! Policy evaluation: decentralized rollouts of an [`Algorithm`] in an environment.
use crate::algo::{Algorithm, EvalNoise};
use crate::data::mean_std;
use crate::env::MultiAgentEnv;
use crate::seeds::{Fixed, fixed};
use anyhow::{Context, Result, ensure};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EvalResult {
    pub episodes: usize,
    /// Episode return: sum over steps of the mean reward over agents (as in datasets).
    pub mean_return: f64,
    pub std_return: f64,
    pub returns: Vec<f64>,
}

/// Runs `episodes` episodes; episode `e` resets with a seed drawn from `seed`, so the
/// same (policy, seed) gives the same returns.
pub fn evaluate(
    algo: &dyn Algorithm,
    env: &mut dyn MultiAgentEnv,
    episodes: usize,
    seed: u64,
) -> Result<EvalResult> {
    ensure!(episodes > 0, "evaluation needs at least one episode");
    ensure!(
        algo.spec() == env.spec(),
        "the policy was built for {} but the env is {}",
        algo.spec().id,
        env.spec().id
    );
    let mode = algo.eval_noise();
    // `fixed`: every step draws from the same stream state, so every step gets the same z.
    let mut fixed: Option<ChaCha8Rng> = None;
    episodes_of(env, episodes, seed, |env, obs, noise| {
        let legal = crate::data::collect::legal_masks(env);
        match mode {
            EvalNoise::Fresh => algo.act_all(obs, &legal, noise),
            EvalNoise::Fixed => {
                algo.act_all(obs, &legal, &mut fixed.get_or_insert_with(|| noise.clone()).clone())
            }
            EvalNoise::Zero => (0..obs.len())
                .map(|i| {
                    let o: Vec<f32> = obs[i].iter().map(|&x| x as f32).collect();
                    algo.act(i, &o, &vec![0.0; algo.noise_dim(i)], legal[i].as_deref())
                        .with_context(|| format!("eval_noise = zero acts per agent ({})", algo.name()))
                })
                .collect(),
        }
    })
}

/// `episodes` episodes of `act(env, observations, noise)`: episode `e` resets with the
/// `e`-th seed drawn from `seed`, and the policy's noise has a stream of its own.
fn episodes_of(
    env: &mut dyn MultiAgentEnv,
    episodes: usize,
    seed: u64,
    mut act: impl FnMut(&dyn MultiAgentEnv, &[Vec<f64>], &mut ChaCha8Rng) -> Result<Vec<crate::env::Action>>,
) -> Result<EvalResult> {
    ensure!(episodes > 0, "evaluation needs at least one episode");
    let mut seeds = ChaCha8Rng::seed_from_u64(seed);
    let mut noise = ChaCha8Rng::seed_from_u64(fixed(seed, Fixed::EvalPolicyNoise));
    let n = env.spec().n_agents();
    let mut returns = Vec::with_capacity(episodes);
    for e in 0..episodes {
        let mut obs = env.reset(seeds.random());
        let mut ret = 0.0;
        loop {
            let actions = act(&*env, &obs, &mut noise)?;
            let step = env.step(&actions).with_context(|| format!("evaluation episode {e}"))?;
            ret += step.rewards.iter().sum::<f64>() / n as f64;
            if step.terminated || step.truncated {
                break;
            }
            obs = step.obs;
        }
        returns.push(ret);
    }
    let (mean_return, std_return) = mean_std(&returns);
    Ok(EvalResult { episodes, mean_return, std_return, returns })
}

/// [`evaluate`] for a behaviour policy (e.g. the uniform random one), on the same
/// episodes: episode `e` resets with the same seed as there.
pub fn evaluate_policy(
    policy: &mut dyn crate::env::BehaviourPolicy,
    env: &mut dyn MultiAgentEnv,
    episodes: usize,
    seed: u64,
) -> Result<EvalResult> {
    episodes_of(env, episodes, seed, |env, _, noise| Ok(policy.act(env, noise)))
}

/// Which phase of a run an evaluation was taken in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalPhase {
    Offline,
    Online,
}

/// One row of a run's `evals.csv`: the evaluation after `updates` updates in all, when the
/// learner had seen `env_steps` online env steps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRow {
    pub phase: EvalPhase,
    pub updates: u64,
    pub env_steps: u64,
    pub episodes: usize,
    pub mean_return: f64,
    pub std_return: f64,
    pub min_return: f64,
    pub max_return: f64,
}

impl EvalRow {
    pub fn new(phase: EvalPhase, updates: u64, env_steps: u64, r: &EvalResult) -> Self {
        let min_return = r.returns.iter().copied().fold(f64::INFINITY, f64::min);
        let max_return = r.returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        EvalRow {
            phase,
            updates,
            env_steps,
            episodes: r.episodes,
            mean_return: r.mean_return,
            std_return: r.std_return,
            min_return,
            max_return,
        }
    }
}

/// A run's evaluations on either side of the offline/online switch: what the paper's RQ3
/// compares (the return when fine-tuning starts and where it ends).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PhaseEnds {
    /// The last evaluation of the offline phase (the policy online fine-tuning starts from).
    pub offline_end: Option<f64>,
    /// The best evaluation of the online phase.
    pub online_best: Option<f64>,
    /// The last evaluation of the online phase.
    pub online_end: Option<f64>,
}

impl PhaseEnds {
    pub fn of(rows: &[EvalRow]) -> Self {
        let phase = |p: EvalPhase| rows.iter().filter(move |r| r.phase == p).map(|r| r.mean_return);
        PhaseEnds {
            offline_end: phase(EvalPhase::Offline).next_back(),
            online_best: phase(EvalPhase::Online).reduce(f64::max),
            online_end: phase(EvalPhase::Online).next_back(),
        }
    }
}

/// A run's `evals.csv`, the one place that reads and writes it. Every append rewrites the
/// (small) file atomically, so a kill leaves the rows before it.
pub struct EvalLog {
    path: std::path::PathBuf,
    rows: Vec<EvalRow>,
}

impl EvalLog {
    pub fn path(run_dir: &std::path::Path) -> std::path::PathBuf {
        run_dir.join("evals.csv")
    }

    /// The log of `run_dir`, with the rows already there (none if the file is absent).
    pub fn open(run_dir: &std::path::Path) -> Result<Self> {
        let path = Self::path(run_dir);
        let rows = if path.exists() { Self::read(&path)? } else { vec![] };
        Ok(EvalLog { path, rows })
    }

    /// Reads an `evals.csv`; an error names the file and the row.
    pub fn read(path: &std::path::Path) -> Result<Vec<EvalRow>> {
        let mut reader =
            csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
        reader
            .deserialize()
            .enumerate()
            .map(|(i, r)| r.with_context(|| format!("{}: row {}", path.display(), i + 1)))
            .collect()
    }

    pub fn rows(&self) -> &[EvalRow] {
        &self.rows
    }

    /// Keeps only the rows up to `updates` (a run resumed from a checkpoint taken then).
    pub fn keep_until(&mut self, updates: u64) -> Result<()> {
        let before = self.rows.len();
        self.rows.retain(|r| r.updates <= updates);
        if self.rows.len() != before { self.write() } else { Ok(()) }
    }

    /// Drops every row (a run starting afresh).
    pub fn clear(&mut self) -> Result<()> {
        self.rows.clear();
        self.write()
    }

    pub fn push(&mut self, row: EvalRow) -> Result<()> {
        self.rows.push(row);
        self.write()
    }

    fn write(&self) -> Result<()> {
        let mut w = csv::Writer::from_writer(vec![]);
        for r in &self.rows {
            w.serialize(r)?;
        }
        if self.rows.is_empty() {
            w.write_record([
                "phase",
                "updates",
                "env_steps",
                "episodes",
                "mean_return",
                "std_return",
                "min_return",
                "max_return",
            ])?;
        }
        let bytes = w.into_inner().map_err(|e| anyhow::anyhow!("evals.csv: {e}"))?;
        crate::fsutil::atomic_write(&self.path, &bytes)
    }

    /// The curve `plot::learning_curve` draws: (updates, mean, std) per row.
    pub fn curve(&self) -> Vec<(f64, f64, f64)> {
        self.rows.iter().map(|r| (r.updates as f64, r.mean_return, r.std_return)).collect()
    }
}

/// Evaluates `algo` as deployed for evaluation: with a behaviour learner's exploration
/// noise off (see [`Algorithm::set_exploration`]).
pub fn evaluate_greedy(
    algo: &mut dyn Algorithm,
    env: &mut dyn MultiAgentEnv,
    episodes: usize,
    seed: u64,
) -> Result<EvalResult> {
    algo.set_exploration(false);
    let r = evaluate(&*algo, env, episodes, seed);
    algo.set_exploration(true);
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_log_round_trips_and_drops_rows_beyond_a_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = EvalLog::open(dir.path()).unwrap();
        let r = EvalResult { episodes: 2, mean_return: 1.5, std_return: 0.5, returns: vec![1.0, 2.0] };
        for (phase, u) in [(EvalPhase::Offline, 0), (EvalPhase::Online, 10), (EvalPhase::Online, 20)] {
            log.push(EvalRow::new(phase, u, u / 2, &r)).unwrap();
        }
        let back = EvalLog::read(&EvalLog::path(dir.path())).unwrap();
        assert_eq!(back, log.rows());
        assert_eq!((back[1].min_return, back[1].max_return, back[1].env_steps), (1.0, 2.0, 5));
        let mut again = EvalLog::open(dir.path()).unwrap();
        again.keep_until(15).unwrap();
        let kept: Vec<u64> =
            EvalLog::read(&EvalLog::path(dir.path())).unwrap().iter().map(|r| r.updates).collect();
        assert_eq!(kept, [0, 10]);
    }

    #[test]
    fn phase_ends_are_the_last_offline_and_the_best_and_last_online_evaluations() {
        let row = |phase, updates, mean_return| EvalRow {
            phase,
            updates,
            env_steps: 0,
            episodes: 1,
            mean_return,
            std_return: 0.0,
            min_return: mean_return,
            max_return: mean_return,
        };
        use EvalPhase::{Offline, Online};
        let rows = [row(Offline, 0, 1.0), row(Offline, 10, 5.0), row(Online, 20, 9.0), row(Online, 30, 7.0)];
        let e = PhaseEnds::of(&rows);
        assert_eq!((e.offline_end, e.online_best, e.online_end), (Some(5.0), Some(9.0), Some(7.0)));
        let offline_only = PhaseEnds::of(&rows[..2]);
        assert_eq!((offline_only.offline_end, offline_only.online_end), (Some(5.0), None));
    }
}
