//! Benchmarks behind `macflow bench ...`. Timings on shared machines are noisy, so
//! each benchmark interleaves the things it compares within one run and reports the
//! median of several rounds, plus their ratio.
use crate::env::{Action, BehaviourPolicy, MultiAgentEnv, RandomPolicy, mamujoco::MaMuJoCo};
use anyhow::Result;
use rand::SeedableRng;
use serde::Serialize;
use std::time::Instant;

#[derive(Debug, Serialize)]
pub struct EnvBench {
    pub env: String,
    /// Full multi-agent steps per second (action routing, frame_skip mj_steps,
    /// observations, state, reward), random actions, resets included.
    pub env_steps_per_s: f64,
    /// 1 / (frame_skip x time of one raw `mj_step` on the same model): the physics bound.
    pub raw_limit_steps_per_s: f64,
    pub fraction_of_raw: f64,
    pub mj_step_us: f64,
    pub frame_skip: usize,
    pub steps_per_round: usize,
    pub rounds: usize,
    pub machine: String,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// A one-line description of this machine for benchmark reports.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    format!("{cpu}, {cores} cores available")
}

/// In-process MA-MuJoCo steps/s against the raw `mj_step` rate of the same model.
pub fn bench_env(env_id: &str, steps: usize, rounds: usize) -> Result<EnvBench> {
    let mut env = MaMuJoCo::new(env_id, 1)?;
    let mut raw = MaMuJoCo::new(env_id, 1)?;
    let frame_skip = env.robot().frame_skip();
    // A pool of random joint actions, drawn before timing.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    env.reset(0);
    let pool: Vec<Vec<Action>> = (0..1024).map(|_| RandomPolicy.act(&env, &mut rng)).collect();
    let (mut env_rates, mut raw_step_s) = (Vec::new(), Vec::new());
    let mut episode = 0;
    for _ in 0..rounds {
        let t0 = Instant::now();
        for i in 0..steps {
            let s = env.step(&pool[i % pool.len()])?;
            if s.terminated || s.truncated {
                episode += 1;
                env.reset(episode);
            }
        }
        env_rates.push(steps as f64 / t0.elapsed().as_secs_f64());

        raw.reset(0);
        let n_raw = steps * frame_skip;
        let t0 = Instant::now();
        for i in 0..n_raw {
            raw.raw_mj_step();
            if i % 5000 == 4999 {
                raw.reset(i as u64); // keep the state in the regime the env sees
            }
        }
        raw_step_s.push(t0.elapsed().as_secs_f64() / n_raw as f64);
    }
    let mj_step_s = median(raw_step_s);
    let env_steps_per_s = median(env_rates);
    let raw_limit = 1.0 / (mj_step_s * frame_skip as f64);
    Ok(EnvBench {
        env: env_id.into(),
        env_steps_per_s,
        raw_limit_steps_per_s: raw_limit,
        fraction_of_raw: env_steps_per_s / raw_limit,
        mj_step_us: mj_step_s * 1e6,
        frame_skip,
        steps_per_round: steps,
        rounds,
        machine: machine(),
    })
}
