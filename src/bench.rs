//! Benchmarks behind `macflow bench ...`. Timings on shared machines are noisy, so
//! each benchmark interleaves the things it compares within one run and reports the
//! median of several rounds, plus their ratio.
use crate::env::{Action, BehaviourPolicy, MultiAgentEnv, RandomPolicy, mamujoco::MaMuJoCo};
use anyhow::Result;
use burn::tensor::Tensor;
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

/// Percentiles of per-call latencies, microseconds.
#[derive(Debug, Serialize, Clone, Copy)]
pub struct Percentiles {
    pub p50_us: f64,
    pub p99_us: f64,
}

fn percentiles(mut us: Vec<f64>) -> Percentiles {
    us.sort_by(f64::total_cmp);
    let at = |q: f64| us[((us.len() - 1) as f64 * q).round() as usize];
    Percentiles { p50_us: at(0.5), p99_us: at(0.99) }
}

#[derive(Debug, Serialize)]
pub struct InferenceBench {
    pub env: String,
    pub hidden: Vec<usize>,
    /// MAC-Flow's one-step policy through burn (`Algorithm::act`).
    pub one_step_burn: Percentiles,
    /// The same network on the lean batch-1 path (`DeployedPolicy`).
    pub one_step_lean: Percentiles,
    /// A per-agent flow policy sampled with 10 Euler steps through burn (Flow-BC-style
    /// deployment; the network of the `macflow-individual-flow` ablation).
    pub flow10: Percentiles,
    pub one_step_us_p50: f64,
    pub one_step_us_p99: f64,
    pub flow10_us_p50: f64,
    pub flow10_over_one_step: f64,
    pub calls: usize,
    pub machine: String,
}

/// Per-agent action latency for one observation (batch 1), interleaving the variants.
pub fn bench_inference(env_id: &str, hidden: &[usize], calls: usize) -> Result<InferenceBench> {
    use crate::algo::Algorithm;
    use crate::algo::macflow::{FlowKind, MacFlow, MacFlowConfig};
    use crate::algo::nets::{tensor2, to_vec};
    use crate::nn::DeviceKind;
    let env = crate::env::make_env(env_id, &crate::env::EnvOptions::default())?;
    let spec = env.spec().clone();
    let cfg = MacFlowConfig { hidden: hidden.to_vec(), ..MacFlowConfig::default() };
    let algo = MacFlow::new(&spec, cfg.clone(), DeviceKind::Flex, 0)?;
    let flow_algo = MacFlow::new(
        &spec,
        MacFlowConfig { flow: FlowKind::Individual, distill: false, ..cfg },
        DeviceKind::Flex,
        0,
    )?;
    let mut lean = algo.deployed_policy(0)?;
    let o = spec.agents[0].obs_dim;
    let a = algo.noise_dim(0);
    let obs: Vec<f32> = (0..o).map(|i| (i as f32 * 0.3).sin()).collect();
    let noise = vec![0.25f32; a];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let (mut t_burn, mut t_lean, mut t_flow) = (Vec::new(), Vec::new(), Vec::new());
    let mut sink = 0.0f64;
    // Warm-up builds the inference copies and touches the weights once.
    algo.act(0, &obs, &noise, None)?;
    let flow_obs: Vec<Vec<f64>> = spec.agents.iter().map(|s| vec![0.1; s.obs_dim]).collect();
    flow_algo.act_all(&flow_obs, &vec![None; spec.n_agents()], &mut rng)?;
    let flow_net = flow_algo.individual_flow_inference();
    let device = DeviceKind::Flex.device();
    let o_pad = spec.max_obs_dim();
    for _ in 0..calls {
        let t = Instant::now();
        if let Action::Continuous(v) = algo.act(0, &obs, &noise, None)? {
            sink += v[0];
        }
        t_burn.push(t.elapsed().as_secs_f64() * 1e6);

        let t = Instant::now();
        sink += lean.forward(&obs, &noise)[0] as f64;
        t_lean.push(t.elapsed().as_secs_f64() * 1e6);

        let t = Instant::now();
        let mut padded = obs.clone();
        padded.resize(o_pad, 0.0);
        let cond = tensor2(padded, 1, o_pad, &device);
        let mut x = tensor2(noise.clone(), 1, a, &device);
        for k in 0..10 {
            let tt = Tensor::<2>::full([1, 1], k as f32 / 10.0, &device);
            x = x.clone() + flow_net.velocity_agent(0, cond.clone(), x, tt) * 0.1;
        }
        sink += to_vec(x)[0] as f64;
        t_flow.push(t.elapsed().as_secs_f64() * 1e6);
    }
    assert!(sink.is_finite());
    let (one_step_burn, one_step_lean, flow10) =
        (percentiles(t_burn), percentiles(t_lean), percentiles(t_flow));
    let best = if one_step_lean.p50_us < one_step_burn.p50_us { one_step_lean } else { one_step_burn };
    Ok(InferenceBench {
        env: env_id.into(),
        hidden: hidden.to_vec(),
        one_step_burn,
        one_step_lean,
        flow10,
        one_step_us_p50: best.p50_us,
        one_step_us_p99: best.p99_us,
        flow10_us_p50: flow10.p50_us,
        flow10_over_one_step: flow10.p50_us / best.p50_us,
        calls,
        machine: machine(),
    })
}

#[derive(Debug, Serialize)]
pub struct TrainBench {
    pub env: String,
    pub hidden: Vec<usize>,
    pub batch_size: usize,
    pub flow_steps: usize,
    /// One full MAC-Flow update (flow BC, critic, distillation), TD actions from the joint flow.
    pub ms_per_update: f64,
    /// The same with `td_actions = one_step` (one Euler rollout fewer per update).
    pub ms_per_update_td_one_step: f64,
    /// One 10-step Euler rollout of the joint flow at this batch size (an update has two
    /// with the paper's TD actions).
    pub ms_per_flow_rollout: f64,
    pub updates_per_round: usize,
    pub rounds: usize,
    pub machine: String,
}

/// Milliseconds per MAC-Flow update at the given configuration (paper: 512x4, batch 64,
/// 10 flow steps), on a random-policy dataset of the env; interleaved rounds, medians.
pub fn bench_train(
    env_id: &str,
    hidden: &[usize],
    batch_size: usize,
    updates: usize,
    rounds: usize,
) -> Result<TrainBench> {
    use crate::algo::Algorithm;
    use crate::algo::macflow::{MacFlow, MacFlowConfig, TdActions};
    use crate::data::batch::DatasetSampler;
    use crate::nn::DeviceKind;
    let mut env = crate::env::make_env(env_id, &crate::env::EnvOptions::default())?;
    let ds = crate::data::collect::collect(env.as_mut(), &mut RandomPolicy, 1, 0, 1, |_, _| {})?;
    let sampler = DatasetSampler::new(&ds)?;
    let spec = env.spec().clone();
    let cfg = MacFlowConfig { hidden: hidden.to_vec(), ..MacFlowConfig::default() };
    let mut paper = MacFlow::new(&spec, cfg.clone(), DeviceKind::Flex, 0)?;
    let mut one_step = MacFlow::new(
        &spec,
        MacFlowConfig { td_actions: TdActions::OneStep, ..cfg.clone() },
        DeviceKind::Flex,
        0,
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for algo in [&mut paper, &mut one_step] {
        for _ in 0..2 {
            algo.update(&sampler.sample(batch_size, &mut rng), &mut rng)?;
        }
    }
    let (mut a, mut b, mut f) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..rounds {
        for (algo, out) in [(&mut paper, &mut a), (&mut one_step, &mut b)] {
            let batches: Vec<_> = (0..updates).map(|_| sampler.sample(batch_size, &mut rng)).collect();
            let t = Instant::now();
            for batch in &batches {
                algo.update(batch, &mut rng)?;
            }
            out.push(t.elapsed().as_secs_f64() * 1e3 / updates as f64);
        }
        f.push(paper.time_flow_rollout(batch_size, &mut rng).as_secs_f64() * 1e3);
    }
    Ok(TrainBench {
        env: env_id.into(),
        hidden: hidden.to_vec(),
        batch_size,
        flow_steps: cfg.flow_steps,
        ms_per_update: median(a),
        ms_per_update_td_one_step: median(b),
        ms_per_flow_rollout: median(f),
        updates_per_round: updates,
        rounds,
        machine: machine(),
    })
}
