//! Benchmarks behind `macflow bench ...`. Timings on shared machines are noisy, so
//! each benchmark interleaves the things it compares within one run and reports the
//! median of several rounds, plus their ratio.
use crate::env::{Action, BehaviourPolicy, MultiAgentEnv, RandomPolicy, mamujoco::MaMuJoCo};
use anyhow::Result;
use rand::SeedableRng;
use serde::Serialize;
use std::collections::BTreeMap;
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
    /// The same network on the lean batch-1 path (`deploy::AgentPolicy`, `InferenceMlp`).
    pub one_step_lean: Percentiles,
    /// Flow BC's policy, `flow_steps` Euler steps of its velocity network on the lean path
    /// (`DeployedFlow`, `InferenceMlp`).
    pub flow10: Percentiles,
    /// The same Flow BC policy through burn (`Algorithm::act`), for reference.
    pub flow10_burn: Percentiles,
    /// `one_step_lean` again, `calls` times back to back after the interleaved rounds:
    /// with its weights (3.2 MB at 512x4, more than a core's L2) still cached. Interleaved,
    /// each one-step call starts cold, while the multi-step policies reuse their weights
    /// from the second network evaluation on, so the interleaved ratios understate the
    /// step counts; this figure shows by how much.
    pub one_step_lean_back_to_back: Percentiles,
    /// `one_step_lean` with the weights rounded to half floats ([`crate::nn::Precision::F16`]):
    /// 1.6 MB instead of 3.2 MB for the paper's 512x4 network.
    pub one_step_f16: Percentiles,
    /// `one_step_f16`, back to back.
    pub one_step_f16_back_to_back: Percentiles,
    /// `one_step_lean` with the hidden-to-hidden layers in int8 ([`crate::nn::Precision::Int8`]):
    /// 0.8 MB of weights for the paper's network.
    pub one_step_int8: Percentiles,
    /// `one_step_int8`, back to back.
    pub one_step_int8_back_to_back: Percentiles,
    /// Diffusion BC's policy, `diffusion_steps` DDPM reverse steps on the lean path
    /// (`DeployedDiffusion`, `InferenceMlp`). Not measured through burn: that would be
    /// about `diffusion_steps` times `one_step_burn` and would dominate the run.
    pub ddpm200: Percentiles,
    /// The headline figures, every one on the lean path so that they differ only by the
    /// number of network evaluations (1, `flow_steps`, `diffusion_steps`) and the
    /// arithmetic between them.
    pub one_step_us_p50: f64,
    pub one_step_us_p99: f64,
    pub flow10_us_p50: f64,
    pub flow10_us_p99: f64,
    pub ddpm200_us_p50: f64,
    pub ddpm200_us_p99: f64,
    /// p50 ratios.
    pub flow10_over_one_step: f64,
    pub ddpm200_over_one_step: f64,
    /// The one-pass deployed actors of the Gaussian- and deterministic-actor baselines
    /// (`matd3bc`, `macql`, `icq`, `omar`, `omiga`) on the lean path, by name, interleaved
    /// with the rest: the same network shape as the one-step policy without its noise input
    /// (and, for the Gaussian heads, twice the outputs).
    pub baselines: BTreeMap<String, Percentiles>,
    /// Which code path each figure used.
    pub paths: BTreeMap<&'static str, &'static str>,
    pub flow_steps: usize,
    pub diffusion_steps: usize,
    pub calls: usize,
    pub machine: String,
}

/// Per-agent action latency for one observation (batch 1), agent 0 of `env_id`, the
/// three policies at their default configs with hidden sizes `hidden`, interleaved call
/// by call so that machine noise hits them alike. Weights are the (untrained) initial
/// ones: latency does not depend on their values.
pub fn bench_inference(env_id: &str, hidden: &[usize], calls: usize) -> Result<InferenceBench> {
    use crate::algo::Algorithm;
    use crate::algo::diffusion_bc::{DiffusionBc, DiffusionBcConfig};
    use crate::algo::flow_bc::{FlowBc, FlowBcConfig};
    use crate::algo::macflow::{MacFlow, MacFlowConfig};
    use crate::nn::DeviceKind;
    anyhow::ensure!(calls > 0, "bench inference needs at least one call");
    let env = crate::env::make_env(env_id, &crate::env::EnvOptions::default())?;
    let spec = env.spec().clone();
    let hidden = hidden.to_vec();
    let macflow = MacFlow::new(
        &spec,
        MacFlowConfig { hidden: hidden.clone(), ..Default::default() },
        DeviceKind::Flex,
        0,
    )?;
    let flow_cfg = FlowBcConfig { hidden: hidden.clone(), ..Default::default() };
    let ddpm_cfg = DiffusionBcConfig { hidden: hidden.clone(), ..Default::default() };
    let (flow_steps, diffusion_steps) = (flow_cfg.flow_steps, ddpm_cfg.diffusion_steps);
    let flow = FlowBc::new(&spec, flow_cfg, DeviceKind::Flex, 0)?;
    let ddpm = DiffusionBc::new(&spec, ddpm_cfg, DeviceKind::Flex, 0)?;
    let (mut one_step_lean, mut flow_lean, mut ddpm_lean) =
        (macflow.deployed_policy(0)?, flow.deployed_policy(0)?, ddpm.deployed_policy(0)?);
    let mut one_step_f16 = macflow.deployed_policy(0)?.with_precision(crate::nn::Precision::F16);
    let mut one_step_int8 = macflow.deployed_policy(0)?.with_precision(crate::nn::Precision::Int8);
    let baseline_names = ["matd3bc", "macql", "icq", "omar", "omiga"];
    let mut baseline_policies = baseline_names
        .iter()
        .map(|name| {
            let algo = crate::algo::make(
                name,
                &spec,
                DeviceKind::Flex,
                0,
                Some(&serde_json::json!({ "hidden": hidden })),
            )?;
            crate::algo::deploy::AgentPolicy::owning(&algo.deployed_weights()?, &spec, 0)
        })
        .collect::<Result<Vec<_>>>()?;
    let mut baseline_times = vec![Vec::with_capacity(calls); baseline_names.len()];
    let o = spec.agents[0].obs_dim;
    let obs: Vec<f32> = (0..o).map(|i| (i as f32 * 0.3).sin()).collect();
    let noise = |len: usize| -> Vec<f32> { (0..len).map(|j| (j as f32 * 0.7).sin()).collect() };
    let (z_one, z_flow, z_ddpm) =
        (noise(macflow.noise_dim(0)), noise(flow.noise_dim(0)), noise(ddpm.noise_dim(0)));
    // Every output feeds a sum checked at the end, so no call can be optimized away.
    let first = |a: Action| match a {
        Action::Continuous(v) => v[0],
        Action::Discrete(k) => k as f64,
    };
    // Warm-up builds the burn inference copies and touches every weight once.
    let mut sink = first(macflow.act(0, &obs, &z_one, None)?)
        + first(flow.act(0, &obs, &z_flow, None)?)
        + ddpm_lean.sample(&obs, &z_ddpm)[0] as f64;
    let mut times: [Vec<f64>; 7] = Default::default();
    let mut baseline_sink = 0.0;
    let mut time = |slot: usize, f: &mut dyn FnMut() -> Result<f64>| -> Result<()> {
        let t = Instant::now();
        sink += f()?;
        times[slot].push(t.elapsed().as_secs_f64() * 1e6);
        Ok(())
    };
    for _ in 0..calls {
        time(0, &mut || Ok(first(macflow.act(0, &obs, &z_one, None)?)))?;
        time(1, &mut || Ok(one_step_lean.forward(&obs, &z_one)?[0] as f64))?;
        time(2, &mut || Ok(flow_lean.sample(&obs, &z_flow)[0] as f64))?;
        time(3, &mut || Ok(first(flow.act(0, &obs, &z_flow, None)?)))?;
        time(4, &mut || Ok(ddpm_lean.sample(&obs, &z_ddpm)[0] as f64))?;
        time(5, &mut || Ok(one_step_f16.forward(&obs, &z_one)?[0] as f64))?;
        time(6, &mut || Ok(one_step_int8.forward(&obs, &z_one)?[0] as f64))?;
        for (policy, times) in baseline_policies.iter_mut().zip(&mut baseline_times) {
            let t = Instant::now();
            baseline_sink += policy.forward(&obs, &[])?[0] as f64;
            times.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    // Back to back, one policy at a time: its weights stay in cache, as in an actor that
    // has a core to itself.
    let mut back_to_back: [Vec<f64>; 3] = Default::default();
    let policies = [&mut one_step_lean, &mut one_step_f16, &mut one_step_int8];
    for (slot, policy) in policies.into_iter().enumerate() {
        for _ in 0..calls {
            let t = Instant::now();
            sink += policy.forward(&obs, &z_one)?[0] as f64;
            back_to_back[slot].push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    assert!(sink.is_finite() && baseline_sink.is_finite());
    let [one_step_burn, one_step, flow10, flow10_burn, ddpm200, one_step_f16, one_step_int8] =
        times.map(percentiles);
    let [back_to_back, back_to_back_f16, back_to_back_int8] = back_to_back.map(percentiles);
    Ok(InferenceBench {
        env: env_id.into(),
        hidden,
        one_step_burn,
        one_step_lean: one_step,
        one_step_lean_back_to_back: back_to_back,
        one_step_f16,
        one_step_f16_back_to_back: back_to_back_f16,
        one_step_int8,
        one_step_int8_back_to_back: back_to_back_int8,
        flow10,
        flow10_burn,
        ddpm200,
        one_step_us_p50: one_step.p50_us,
        one_step_us_p99: one_step.p99_us,
        flow10_us_p50: flow10.p50_us,
        flow10_us_p99: flow10.p99_us,
        ddpm200_us_p50: ddpm200.p50_us,
        ddpm200_us_p99: ddpm200.p99_us,
        flow10_over_one_step: flow10.p50_us / one_step.p50_us,
        ddpm200_over_one_step: ddpm200.p50_us / one_step.p50_us,
        baselines: baseline_names
            .iter()
            .zip(baseline_times)
            .map(|(name, times)| (name.to_string(), percentiles(times)))
            .collect(),
        paths: BTreeMap::from([
            ("one_step_burn", "MacFlow::act (burn-flex)"),
            ("one_step_lean / one_step_us_*", "MacFlow::deployed_policy -> AgentPolicy (InferenceMlp)"),
            ("one_step_lean_back_to_back", "AgentPolicy (InferenceMlp), weights cached"),
            ("one_step_f16", "AgentPolicy (InferenceMlp, f16 weights)"),
            ("one_step_f16_back_to_back", "AgentPolicy (InferenceMlp, f16 weights), weights cached"),
            ("one_step_int8", "AgentPolicy (InferenceMlp, int8 hidden layers)"),
            ("one_step_int8_back_to_back", "AgentPolicy (InferenceMlp, int8 hidden layers), weights cached"),
            ("flow10 / flow10_us_*", "FlowBc::deployed_policy -> DeployedFlow (InferenceMlp, Euler)"),
            ("flow10_burn", "FlowBc::act (burn-flex, Euler)"),
            (
                "ddpm200 / ddpm200_us_*",
                "DiffusionBc::deployed_policy -> DeployedDiffusion (InferenceMlp, DDPM)",
            ),
        ]),
        flow_steps,
        diffusion_steps,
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
    /// One full MAC-Flow update (flow BC, critic, distillation), TD actions from the joint
    /// flow, with `matmul = "f32"`.
    pub ms_per_update_f32: f64,
    /// The same update with `matmul = "bf16"` (the Dense layers on the bf16 engine), timed in
    /// the same interleaved rounds; None where the CPU has no bf16 engine.
    pub ms_per_update_bf16: Option<f64>,
    /// `ms_per_update_f32 / ms_per_update_bf16`.
    pub bf16_speedup: Option<f64>,
    /// The same with `td_actions = one_step` (one Euler rollout fewer per update).
    pub ms_per_update_td_one_step: f64,
    /// The same with `actor_q = snapshot` (the released code's losses from one parameter
    /// snapshot): the critic step and the flow BC + actor steps run concurrently.
    pub ms_per_update_snapshot: f64,
    /// Both of the released code's choices at once (`actor_q = snapshot`,
    /// `td_actions = one_step`): its update, as a JAX implementation of it would run.
    pub ms_per_update_released: f64,
    /// `ms_per_update_one_thread` with burn's own LayerNorm, GELU composition and Adam
    /// instead of this crate's fused ones (`nn::fused`, `nn::train::FusedAdam`), timed in
    /// the same interleaved rounds.
    pub ms_per_update_burn_ops: f64,
    /// `ms_per_update_burn_ops / ms_per_update_one_thread`: what the fused ops gain, on
    /// one thread each.
    pub fused_speedup: f64,
    /// `ms_per_update` run inside a 1-thread rayon pool, timed in the same rounds (the
    /// default pool has a thread per core, over which burn-flex splits its large matrix
    /// products and some element-wise operations; see `DeviceKind::device`).
    pub ms_per_update_one_thread: f64,
    /// One 10-step Euler rollout of the joint flow at this batch size (an update has two
    /// with the paper's TD actions).
    pub ms_per_flow_rollout: f64,
    /// Where `ms_per_update_f32` goes: mean milliseconds per update of each phase (flow
    /// BC, the TD target's next actions and target critics, the critic step, the
    /// distillation target's flow rollout, the actor step, Polyak), over all measured updates.
    pub phases_ms_f32: BTreeMap<String, f64>,
    /// The same for `ms_per_update_bf16`.
    pub phases_ms_bf16: BTreeMap<String, f64>,
    /// Per phase: CPU time of the process over wall time (2.0: both cores busy here).
    pub phases_cores_busy: BTreeMap<String, f64>,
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
    use crate::algo::macflow::{ActorQ, MacFlow, MacFlowConfig, TdActions};
    use crate::data::batch::DatasetSampler;
    use crate::nn::DeviceKind;
    let mut env = crate::env::make_env(env_id, &crate::env::EnvOptions::default())?;
    let ds = crate::data::collect::collect(env.as_mut(), &mut RandomPolicy, 1, 0, 1, |_, _| {})?;
    let sampler = DatasetSampler::new(&ds)?;
    // An env with other action boxes (MPE's [0, 1]) is learned in [-1, 1] units, as
    // `algo::make` wraps it; the timed update is the same whatever the actions' values.
    let spec = crate::algo::unit_box::unit_spec(env.spec()).unwrap_or_else(|| env.spec().clone());
    let cfg = MacFlowConfig { hidden: hidden.to_vec(), ..MacFlowConfig::default() };
    let mut paper = MacFlow::new(&spec, cfg.clone(), DeviceKind::Flex, 0)?;
    let mut one_step = MacFlow::new(
        &spec,
        MacFlowConfig { td_actions: TdActions::OneStep, ..cfg.clone() },
        DeviceKind::Flex,
        0,
    )?;
    let mut snapshot =
        MacFlow::new(&spec, MacFlowConfig { actor_q: ActorQ::Snapshot, ..cfg.clone() }, DeviceKind::Flex, 0)?;
    let mut released = MacFlow::new(
        &spec,
        MacFlowConfig { actor_q: ActorQ::Snapshot, td_actions: TdActions::OneStep, ..cfg.clone() },
        DeviceKind::Flex,
        0,
    )?;
    crate::nn::fused::set_enabled(false);
    let burn_ops = MacFlow::new(&spec, cfg.clone(), DeviceKind::Flex, 0);
    crate::nn::fused::set_enabled(true);
    let mut burn_ops = burn_ops?;
    let mut single = MacFlow::new(&spec, cfg.clone(), DeviceKind::Flex, 0)?;
    let bf16_hw = crate::nn::bf16_matmul::available();
    let mut bf16 = MacFlow::new(
        &spec,
        MacFlowConfig { matmul: crate::nn::Matmul::Bf16, ..cfg.clone() },
        DeviceKind::Flex,
        0,
    )?;
    let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for (algo, fused) in [
        (&mut paper, true),
        (&mut one_step, true),
        (&mut snapshot, true),
        (&mut released, true),
        (&mut burn_ops, false),
        (&mut single, true),
        (&mut bf16, true),
    ] {
        crate::nn::fused::set_enabled(fused);
        for _ in 0..2 {
            algo.update(&sampler.sample(batch_size, &mut rng), &mut rng)?;
        }
    }
    paper.record_phases();
    bf16.record_phases();
    let (mut a, mut b, mut c, mut d, mut f, mut g, mut h, mut k) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..rounds {
        let batches: Vec<_> = (0..updates).map(|_| sampler.sample(batch_size, &mut rng)).collect();
        let mut rng2 = rng.clone();
        let t = Instant::now();
        // On a pool thread: its fused-ops switch has the default (on).
        one_thread
            .install(|| batches.iter().try_for_each(|batch| single.update(batch, &mut rng2).map(drop)))?;
        d.push(t.elapsed().as_secs_f64() * 1e3 / updates as f64);
        for (algo, out, fused, run_it) in [
            (&mut paper, &mut a, true, true),
            (&mut one_step, &mut b, true, true),
            (&mut snapshot, &mut g, true, true),
            (&mut released, &mut h, true, true),
            (&mut burn_ops, &mut c, false, true),
            (&mut bf16, &mut k, true, bf16_hw),
        ] {
            if !run_it {
                continue;
            }
            let batches: Vec<_> = (0..updates).map(|_| sampler.sample(batch_size, &mut rng)).collect();
            let run = |algo: &mut MacFlow, rng: &mut rand_chacha::ChaCha8Rng| {
                // Per thread: set on the worker that runs the updates.
                crate::nn::fused::set_enabled(fused);
                let done = batches.iter().try_for_each(|b| algo.update(b, rng).map(drop));
                crate::nn::fused::set_enabled(true);
                done
            };
            let t = Instant::now();
            if fused {
                crate::nn::on_compute_pool(|| run(algo, &mut rng))?;
            } else {
                // burn's own ops, on one thread as `ms_per_update_one_thread`.
                one_thread.install(|| run(algo, &mut rng))?;
            }
            out.push(t.elapsed().as_secs_f64() * 1e3 / updates as f64);
        }
        crate::nn::fused::set_enabled(true);
        let (p, r) = (&mut paper, &mut rng); // `&mut`: MacFlow is Send, not Sync
        f.push(crate::nn::on_compute_pool(move || p.time_flow_rollout(batch_size, r)).as_secs_f64() * 1e3);
    }
    crate::nn::fused::set_enabled(true);
    let (ms_per_update, ms_per_update_burn_ops, ms_per_update_one_thread) = (median(a), median(c), median(d));
    let ms_per_update_bf16 = bf16_hw.then(|| median(k));
    Ok(TrainBench {
        env: env_id.into(),
        hidden: hidden.to_vec(),
        batch_size,
        flow_steps: cfg.flow_steps,
        ms_per_update_f32: ms_per_update,
        ms_per_update_bf16,
        bf16_speedup: ms_per_update_bf16.map(|b| ms_per_update / b),
        ms_per_update_td_one_step: median(b),
        ms_per_update_snapshot: median(g),
        ms_per_update_released: median(h),
        ms_per_update_burn_ops,
        fused_speedup: ms_per_update_burn_ops / ms_per_update_one_thread,
        ms_per_update_one_thread,
        ms_per_flow_rollout: median(f),
        phases_ms_f32: paper.phase_times().map(|p| p.mean_ms()).unwrap_or_default(),
        phases_ms_bf16: if bf16_hw {
            bf16.phase_times().map(|p| p.mean_ms()).unwrap_or_default()
        } else {
            BTreeMap::new()
        },
        phases_cores_busy: paper.phase_times().map(|p| p.cores_busy()).unwrap_or_default(),
        updates_per_round: updates,
        rounds,
        machine: machine(),
    })
}

/// `macflow bench train --algo <name>` for an algorithm other than MAC-Flow: its update
/// on a random dataset of the env, timed per round on the compute pool.
#[derive(Debug, Serialize)]
pub struct AlgoTrainBench {
    pub algo: String,
    pub env: String,
    pub hidden: Vec<usize>,
    pub batch_size: usize,
    /// Median over rounds of the mean milliseconds per update, `matmul = "f32"`.
    pub ms_per_update_f32: f64,
    /// The same with `matmul = "bf16"` (the bf16 engine), timed in the same interleaved
    /// rounds; None where the CPU has no bf16 engine.
    pub ms_per_update_bf16: Option<f64>,
    /// `ms_per_update_f32 / ms_per_update_bf16`.
    pub bf16_speedup: Option<f64>,
    pub ms_per_update_rounds_f32: Vec<f64>,
    pub ms_per_update_rounds_bf16: Vec<f64>,
    pub machine: String,
}

pub fn bench_train_algo(
    algo: &str,
    env_id: &str,
    hidden: &[usize],
    batch_size: usize,
    updates: usize,
    rounds: usize,
) -> Result<AlgoTrainBench> {
    use crate::data::batch::DatasetSampler;
    anyhow::ensure!(updates > 0 && rounds > 0, "--updates and --rounds must be positive");
    let mut env = crate::env::make_env(env_id, &crate::env::EnvOptions::default())?;
    let ds = crate::data::collect::collect(env.as_mut(), &mut RandomPolicy, 2, 0, 1, |_, _| {})?;
    let sampler = DatasetSampler::new(&ds)?;
    let settings: &[crate::nn::Matmul] = if crate::nn::bf16_matmul::available() {
        &[crate::nn::Matmul::F32, crate::nn::Matmul::Bf16]
    } else {
        &[crate::nn::Matmul::F32]
    };
    let mut learners = settings
        .iter()
        .map(|m| {
            let overrides = serde_json::json!({ "hidden": hidden, "matmul": m.name() });
            crate::algo::make(algo, env.spec(), crate::nn::DeviceKind::Flex, 0, Some(&overrides))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for learner in learners.iter_mut() {
        for _ in 0..2 {
            let batch = sampler.sample(batch_size, &mut rng);
            crate::nn::on_compute_pool(|| learner.update(&batch, &mut rng))?;
        }
    }
    let mut per_round = vec![Vec::with_capacity(rounds); learners.len()];
    for _ in 0..rounds {
        let batches: Vec<_> = (0..updates).map(|_| sampler.sample(batch_size, &mut rng)).collect();
        for (learner, times) in learners.iter_mut().zip(per_round.iter_mut()) {
            let mut rng = rng.clone();
            let t = Instant::now();
            for batch in &batches {
                crate::nn::on_compute_pool(|| learner.update(batch, &mut rng))?;
            }
            times.push(t.elapsed().as_secs_f64() * 1e3 / updates as f64);
        }
    }
    let f32_ms = median(per_round[0].clone());
    let bf16_ms = per_round.get(1).map(|r| median(r.clone()));
    Ok(AlgoTrainBench {
        algo: algo.to_string(),
        env: env_id.to_string(),
        hidden: hidden.to_vec(),
        batch_size,
        ms_per_update_f32: f32_ms,
        ms_per_update_bf16: bf16_ms,
        bf16_speedup: bf16_ms.map(|b| f32_ms / b),
        ms_per_update_rounds_f32: per_round[0].clone(),
        ms_per_update_rounds_bf16: per_round.get(1).cloned().unwrap_or_default(),
        machine: machine(),
    })
}

/// `macflow bench subnormals`: milliseconds of one `[rows, width] · [width, width]` product
/// (burn-flex, on one thread) with normal inputs and with 30% of the left input
/// subnormal, each with subnormals kept (IEEE) and flushed ([`crate::nn::flush_subnormals`]).
#[derive(Debug, Serialize)]
pub struct SubnormalBench {
    pub rows: usize,
    pub width: usize,
    pub ms_normal_ieee: f64,
    pub ms_subnormal_ieee: f64,
    pub ms_normal_flushed: f64,
    pub ms_subnormal_flushed: f64,
    /// `ms_subnormal_ieee / ms_normal_ieee`: what subnormal inputs cost without the flush.
    pub subnormal_slowdown_ieee: f64,
}

pub fn bench_subnormals(rows: usize, width: usize, reps: usize) -> Result<SubnormalBench> {
    use burn::tensor::{Tensor, TensorData};
    use rand::Rng;
    anyhow::ensure!(rows > 0 && width > 0 && reps > 0, "--rows, --width and --reps must be positive");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let a: Vec<f32> = (0..rows * width).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let sub: Vec<f32> = a.iter().map(|&x| if rng.random::<f32>() < 0.3 { 1e-39 } else { x }).collect();
    let b: Vec<f32> = (0..width * width).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    // A pool of one thread each, whose flag is set as it starts (gemm's parallel loops
    // run on the calling thread's pool).
    let time = |left: &[f32], flush: bool| -> Result<f64> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .start_handler(
                move |_| if flush { crate::nn::flush_subnormals() } else { crate::nn::keep_subnormals() },
            )
            .build()?;
        Ok(pool.install(|| {
            let dev = crate::nn::DeviceKind::Flex.device();
            let x = Tensor::<2>::from_data(TensorData::new(left.to_vec(), [rows, width]), &dev);
            let w = Tensor::<2>::from_data(TensorData::new(b.clone(), [width, width]), &dev);
            let _ = x.clone().matmul(w.clone()).into_data();
            let t = Instant::now();
            for _ in 0..reps {
                let _ = x.clone().matmul(w.clone()).into_data();
            }
            t.elapsed().as_secs_f64() * 1e3 / reps as f64
        }))
    };
    let (ni, si) = (time(&a, false)?, time(&sub, false)?);
    let (nf, sf) = (time(&a, true)?, time(&sub, true)?);
    Ok(SubnormalBench {
        rows,
        width,
        ms_normal_ieee: ni,
        ms_subnormal_ieee: si,
        ms_normal_flushed: nf,
        ms_subnormal_flushed: sf,
        subnormal_slowdown_ieee: si / ni,
    })
}

/// One matrix product of `macflow bench matmul`: `[m × k] · [k × n]` in the layout one of
/// a Dense layer's three products uses.
#[derive(Debug, Serialize)]
pub struct MatmulCase {
    /// `forward` (X·W), `input_grad` (dY·Wᵀ) or `weight_grad` (Xᵀ·dY).
    pub product: &'static str,
    pub m: usize,
    pub k: usize,
    pub n: usize,
    /// burn-flex's f32 product (the gemm crate, AVX-512 FMAs) on one thread.
    pub gflops_f32: f64,
    /// The bf16 engine's kernel on operands already packed.
    pub gflops_bf16_kernel: Option<f64>,
    /// The bf16 kernel including the rounding and packing of both operands (what a Dense
    /// layer pays when neither operand is cached).
    pub gflops_bf16_packed: Option<f64>,
    /// Microseconds of packing both operands.
    pub pack_us: f64,
}

/// `macflow bench matmul`: GFLOP/s of the products training uses, f32 against bf16 on the CPU's bf16 engine,
/// beside the peaks of both engines on one core.
#[derive(Debug, Serialize)]
pub struct MatmulBench {
    /// The bf16 engine ([`crate::nn::bf16_matmul::engine_name`]).
    pub bf16_engine: &'static str,
    /// Its instruction on registers only (`TDPBF16PS` or `VDPBF16PS`,
    /// [`crate::nn::bf16_matmul::peak_gflops`]).
    pub bf16_peak_gflops: Option<f64>,
    /// AVX-512 f32 FMAs on registers only (16 independent accumulators).
    pub fma_peak_gflops: Option<f64>,
    pub cases: Vec<MatmulCase>,
    pub machine: String,
}

/// GFLOP/s of AVX-512 FMAs on registers only, or None without AVX-512.
pub fn fma_peak_gflops(iters: usize) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        if !is_x86_feature_detected!("avx512f") {
            return None;
        }
        #[target_feature(enable = "avx512f")]
        fn run(iters: usize) -> f32 {
            use std::arch::x86_64::*;
            let mut acc = [_mm512_set1_ps(0.0); 16];
            let (x, y) = (_mm512_set1_ps(0.999), _mm512_set1_ps(1e-3));
            for _ in 0..iters {
                for a in acc.iter_mut() {
                    *a = _mm512_fmadd_ps(*a, x, y);
                }
            }
            acc.iter().map(|a| _mm512_reduce_add_ps(*a)).sum()
        }
        let t = Instant::now();
        // SAFETY: AVX-512F was detected at run time.
        let sink = unsafe { run(iters) };
        let s = t.elapsed().as_secs_f64();
        std::hint::black_box(sink);
        Some(iters as f64 * 16.0 * 16.0 * 2.0 / s / 1e9)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = iters;
        None
    }
}

pub fn bench_matmul(rows: &[usize], width: usize, reps: usize) -> Result<MatmulBench> {
    use crate::nn::bf16_matmul;
    use burn::tensor::{Tensor, TensorData};
    use rand::Rng;
    anyhow::ensure!(!rows.is_empty() && width > 0 && reps > 0, "--rows, --width and --reps must be positive");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut random = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .start_handler(|_| crate::nn::flush_subnormals())
        .build()?;
    let dev = crate::nn::DeviceKind::Flex.device();
    let time = |f: &mut dyn FnMut()| -> f64 {
        f();
        let t = Instant::now();
        for _ in 0..reps {
            f();
        }
        t.elapsed().as_secs_f64() / reps as f64
    };
    let mut cases = Vec::new();
    for &b in rows {
        // (product, m, k, n, A transposed, B transposed) for a width×width Dense layer at
        // batch b: the source arrays are row-major X [b×w], W [w×w], dY [b×w].
        for (product, m, k, n, ta, tb) in [
            ("forward", b, width, width, false, false),
            ("input_grad", b, width, width, false, true),
            ("weight_grad", width, b, width, true, false),
        ] {
            let (a, bm) = (random(m * k), random(k * n));
            let flops = 2.0 * (m * k * n) as f64;
            let gflops_f32 = pool.install(|| {
                let ta_t = Tensor::<2>::from_data(
                    TensorData::new(a.clone(), if ta { [k, m] } else { [m, k] }),
                    &dev,
                );
                let tb_t = Tensor::<2>::from_data(
                    TensorData::new(bm.clone(), if tb { [n, k] } else { [k, n] }),
                    &dev,
                );
                let (at, bt) =
                    (if ta { ta_t.transpose() } else { ta_t }, if tb { tb_t.transpose() } else { tb_t });
                flops / time(&mut || drop(at.clone().matmul(bt.clone()).into_data())) / 1e9
            });
            let pack_s = time(&mut || {
                std::hint::black_box((bf16_matmul::pack_a(&a, m, k, ta), bf16_matmul::pack_b(&bm, k, n, tb)));
            });
            let (mut kernel, mut packed) = (None, None);
            if bf16_matmul::available() {
                let (pa, pb) = (bf16_matmul::pack_a(&a, m, k, ta), bf16_matmul::pack_b(&bm, k, n, tb));
                let mut out = vec![0.0f32; m * n];
                kernel = Some(flops / time(&mut || bf16_matmul::matmul(&pa, &pb, &mut out)) / 1e9);
                packed = Some(
                    flops
                        / time(&mut || {
                            let (pa, pb) =
                                (bf16_matmul::pack_a(&a, m, k, ta), bf16_matmul::pack_b(&bm, k, n, tb));
                            bf16_matmul::matmul(&pa, &pb, &mut out)
                        })
                        / 1e9,
                );
            }
            cases.push(MatmulCase {
                product,
                m,
                k,
                n,
                gflops_f32,
                gflops_bf16_kernel: kernel,
                gflops_bf16_packed: packed,
                pack_us: pack_s * 1e6,
            });
        }
    }
    Ok(MatmulBench {
        bf16_engine: bf16_matmul::engine_name(),
        bf16_peak_gflops: bf16_matmul::peak_gflops(2_000_000),
        fma_peak_gflops: fma_peak_gflops(20_000_000),
        cases,
        machine: machine(),
    })
}

/// One layer's gradient under bf16 products against f32, on the same weights and batch.
#[derive(Debug, Serialize)]
pub struct LayerGradientError {
    pub layer: usize,
    pub input: usize,
    pub output: usize,
    /// `‖g_bf16 − g_f32‖ / ‖g_f32‖` of the kernel's gradient.
    pub weight_rel_error: f64,
    pub bias_rel_error: f64,
    /// Cosine between the two kernel gradients.
    pub weight_cosine: f64,
}

/// `macflow bench bf16-grads`: per-layer gradient error of bf16 products at MAC-Flow's
/// shapes, for the critic (per-agent input, LayerNorm) and the joint flow (all agents'
/// observations and actions), on observations from the env and MSE losses to fixed
/// random targets.
#[derive(Debug, Serialize)]
pub struct Bf16GradientBench {
    pub env: String,
    pub hidden: Vec<usize>,
    pub batch_size: usize,
    /// The engine the bf16 side ran on (`none`: on its f32 emulation, the same numbers).
    pub bf16_engine: &'static str,
    /// Relative error of the network outputs.
    pub critic_output_rel_error: f64,
    pub critic: Vec<LayerGradientError>,
    pub flow_output_rel_error: f64,
    pub joint_flow: Vec<LayerGradientError>,
}

fn rel_error(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (num / den.max(1e-300)).sqrt()
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum::<f64>().sqrt();
    dot / (na * nb).max(1e-300)
}

/// Gradients of `mean (net(x) − target)²` for one network under both settings.
fn gradient_errors(
    cfg: &crate::nn::MlpConfig,
    rows: usize,
    x: &[f32],
    target: &[f32],
) -> Result<(f64, Vec<LayerGradientError>)> {
    use crate::nn::{DeviceKind, Matmul};
    use burn::tensor::{Tensor, TensorData};
    let dev = DeviceKind::Flex.autodiff_device();
    let mut runs = Vec::new();
    for m in [Matmul::F32, Matmul::Bf16] {
        let c = cfg.clone().with_matmul(m);
        // Force the bf16 kernels' host path even where the CPU has no bf16 engine: the dense op
        // emulates them, so the study's numbers hold for every machine.
        let net = c.init(7, &dev)?;
        let xt = Tensor::<2>::from_data(TensorData::new(x.to_vec(), [rows, cfg.input]), &dev);
        let tt = Tensor::<2>::from_data(TensorData::new(target.to_vec(), [rows, cfg.output]), &dev);
        let y = if m == Matmul::Bf16 && !crate::nn::bf16_matmul::available() {
            let mut h = xt;
            for (i, layer) in net.layers.iter().enumerate() {
                h = crate::nn::bf16_dense::dense(h, layer.weight.val(), layer.bias.as_ref().unwrap().val());
                if i + 1 < net.layers.len() {
                    h = match net.norms.get(i) {
                        Some(n) => crate::nn::fused::gelu_layer_norm(
                            h,
                            n.gamma.val(),
                            n.beta.as_ref().expect("LayerNorm beta").val(),
                            c.layer_norm_eps,
                            c.gelu,
                        ),
                        None => crate::nn::fused::gelu(h, c.gelu),
                    };
                }
            }
            h
        } else {
            net.forward(xt)
        };
        let out = crate::algo::nets::to_vec(y.clone());
        let grads = (y - tt).powf_scalar(2.0).mean().backward();
        let per_layer: Vec<(Vec<f32>, Vec<f32>)> = net
            .layers
            .iter()
            .map(|l| {
                let w = crate::algo::nets::to_vec(l.weight.val().grad(&grads).expect("weight grad"));
                let b = crate::algo::nets::to_vec(
                    l.bias.as_ref().unwrap().val().grad(&grads).expect("bias grad"),
                );
                (w, b)
            })
            .collect();
        runs.push((out, per_layer));
    }
    let (f32_run, bf16_run) = (&runs[0], &runs[1]);
    let layers = cfg
        .layer_dims()
        .into_iter()
        .enumerate()
        .map(|(i, (input, output))| LayerGradientError {
            layer: i,
            input,
            output,
            weight_rel_error: rel_error(&bf16_run.1[i].0, &f32_run.1[i].0),
            bias_rel_error: rel_error(&bf16_run.1[i].1, &f32_run.1[i].1),
            weight_cosine: cosine(&bf16_run.1[i].0, &f32_run.1[i].0),
        })
        .collect();
    Ok((rel_error(&bf16_run.0, &f32_run.0), layers))
}

pub fn bench_bf16_gradients(env_id: &str, hidden: &[usize], batch_size: usize) -> Result<Bf16GradientBench> {
    use rand::Rng;
    anyhow::ensure!(batch_size > 0 && !hidden.is_empty(), "--batch-size and --hidden must be positive");
    let mut env = crate::env::make_env(env_id, &crate::env::EnvOptions::default())?;
    let ds = crate::data::collect::collect(env.as_mut(), &mut RandomPolicy, 4, 0, 1, |_, _| {})?;
    let spec = env.spec().clone();
    let (n, o) = (spec.n_agents(), spec.max_obs_dim());
    let a = spec.max_action_width();
    let t = ds.meta.transitions;
    anyhow::ensure!(
        t >= batch_size,
        "{env_id}: a random dataset of {t} transitions is smaller than the batch"
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let picks: Vec<usize> = (0..batch_size).map(|_| rng.random_range(0..t)).collect();
    let obs = |s: usize, i: usize| &ds.observations[(s * n + i) * o..(s * n + i + 1) * o];
    // Critic rows: [o_i, a_i, one-hot i] per agent of each sample (shared network).
    let mut critic_x = Vec::new();
    for &s in &picks {
        for i in 0..n {
            critic_x.extend_from_slice(obs(s, i));
            critic_x.extend((0..a).map(|_| rng.random_range(-1.0f32..1.0)));
            critic_x.extend((0..n).map(|j| if i == j { 1.0 } else { 0.0 }));
        }
    }
    let critic_target: Vec<f32> = (0..batch_size * n).map(|_| rng.random_range(-50.0f32..50.0)).collect();
    let critic_cfg = crate::nn::MlpConfig::new(o + a + n, hidden, 1, true);
    let (critic_out, critic) = gradient_errors(&critic_cfg, batch_size * n, &critic_x, &critic_target)?;
    // Joint flow rows: [all observations, x_t, t], target velocity a − x_0.
    let mut flow_x = Vec::new();
    for &s in &picks {
        for i in 0..n {
            flow_x.extend_from_slice(obs(s, i));
        }
        flow_x.extend((0..n * a).map(|_| rng.random_range(-1.0f32..1.0)));
        flow_x.push(rng.random::<f32>());
    }
    let flow_target: Vec<f32> = (0..batch_size * n * a).map(|_| rng.random_range(-2.0f32..2.0)).collect();
    let flow_cfg = crate::nn::MlpConfig::new(n * o + n * a + 1, hidden, n * a, false);
    let (flow_out, joint_flow) = gradient_errors(&flow_cfg, batch_size, &flow_x, &flow_target)?;
    Ok(Bf16GradientBench {
        env: env_id.into(),
        hidden: hidden.to_vec(),
        batch_size,
        bf16_engine: crate::nn::bf16_matmul::engine_name(),
        critic_output_rel_error: critic_out,
        critic,
        flow_output_rel_error: flow_out,
        joint_flow,
    })
}
