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
///
/// The raw rounds replay exactly the physics of the env rounds (the same controls, the
/// same resets at the same steps), so the two differ only by what the env adds:
/// validation, action routing, `mj_rnePostConstraint`, observations, reward, flags.
pub fn bench_env(env_id: &str, steps: usize, rounds: usize) -> Result<EnvBench> {
    let mut env = MaMuJoCo::new(env_id, 1)?;
    let mut raw = MaMuJoCo::new(env_id, 1)?;
    let frame_skip = env.robot().frame_skip();
    // Random joint actions, drawn before timing, and their control vectors.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    env.reset(0);
    let actions: Vec<Vec<Action>> = (0..steps).map(|_| RandomPolicy.act(&env, &mut rng)).collect();
    let ctrls: Vec<Vec<f64>> = actions.iter().map(|a| env.joint_to_ctrl(a)).collect();
    let (mut env_rates, mut raw_step_s) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        let mut resets = Vec::new();
        env.reset(0);
        let t0 = Instant::now();
        for (i, a) in actions.iter().enumerate() {
            let s = env.step(a)?;
            if s.terminated || s.truncated {
                env.reset(i as u64 + 1);
                resets.push(i);
            }
        }
        env_rates.push(steps as f64 / t0.elapsed().as_secs_f64());

        raw.reset(0);
        let mut next_reset = resets.iter().peekable();
        let t0 = Instant::now();
        for (i, c) in ctrls.iter().enumerate() {
            raw.raw_physics_step(c);
            if next_reset.peek() == Some(&&i) {
                next_reset.next();
                raw.reset(i as u64 + 1);
            }
        }
        raw_step_s.push(t0.elapsed().as_secs_f64() / (steps * frame_skip) as f64);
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
