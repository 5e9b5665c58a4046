//! The offline MARL baselines of the paper's continuous-control table, MACQL, ICQ, OMAR
//! and OMIGA: the checks every learner here passes (finite losses that fall, checkpoints
//! with optimizer state, the deployed one-pass policy, the CLI), and for each the
//! property that defines it, on games small enough to know the answer.
use macflow::algo::deploy::AgentPolicy;
use macflow::algo::icq::icq_targets;
use macflow::algo::macql::MaCql;
use macflow::algo::omar::cem_search;
use macflow::algo::omiga::omiga_value_loss;
use macflow::algo::{Algorithm, checkpoint, make};
use macflow::data::Dims;
use macflow::data::batch::{Batch, DatasetSampler};
use macflow::data::collect::collect;
use macflow::env::{Action, EnvOptions, RandomPolicy, make_env};
use macflow::nn::DeviceKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

/// Each algorithm with small settings, and the metric its critic minimizes.
const ALGOS: [(&str, &str); 4] =
    [("macql", "td_loss"), ("icq", "critic_loss"), ("omar", "td_loss"), ("omiga", "critic_loss")];

fn small(name: &str) -> serde_json::Value {
    let mut cfg = json!({"hidden": [16, 16]});
    if name == "macql" || name == "omar" {
        cfg["cql_samples"] = json!(2);
    }
    if name == "icq" || name == "omiga" {
        cfg["mixer_hidden"] = json!([8]);
    }
    cfg
}

fn hopper_data(episodes: usize) -> macflow::data::Dataset {
    let mut env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    collect(env.as_mut(), &mut RandomPolicy, episodes, 0, 1, |_, _| {}).unwrap()
}

fn scalar(a: &Action) -> f64 {
    match a {
        Action::Continuous(v) => v[0],
        Action::Discrete(_) => panic!("continuous action expected"),
    }
}

#[test]
fn each_trains_checkpoints_with_optimizer_state_and_resumes_exactly() {
    let ds = hopper_data(3);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let mut env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let obs = env.reset(4);
    for (name, loss) in ALGOS {
        let cfg = small(name);
        let mut algo = make(name, env.spec(), DeviceKind::Flex, 0, Some(&cfg)).unwrap();
        assert_eq!(algo.name(), name);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let batch = sampler.sample(32, &mut rng);
        let mut losses = Vec::new();
        // The same batch over and over: the critic's loss on it must fall.
        for _ in 0..60 {
            let m = algo.update(&batch, &mut rng).unwrap();
            assert!(m.values().all(|v| v.is_finite()), "{name}: {m:?}");
            losses.push(m[loss]);
        }
        assert!(
            losses[55..].iter().sum::<f64>() < 0.5 * losses[..5].iter().sum::<f64>(),
            "{name} {loss}: {losses:?}"
        );

        let dir = tempfile::tempdir().unwrap();
        let (p, opt) = (dir.path().join("ckpt.safetensors"), dir.path().join("opt.safetensors"));
        algo.save(&p).unwrap();
        checkpoint::save_optimizers(&algo.optimizers(), 60, &opt).unwrap();
        let header = checkpoint::read_header(&std::fs::read(&p).unwrap()).unwrap();
        assert_eq!(header.algo, name);
        let mut back = make(&header.algo, env.spec(), DeviceKind::Flex, 99, Some(&header.config)).unwrap();
        let acts = |a: &dyn Algorithm| -> Vec<Action> {
            (0..3)
                .map(|i| {
                    let o: Vec<f32> = obs[i].iter().map(|&x| x as f32).collect();
                    a.act(i, &o, &[0.3], None).unwrap()
                })
                .collect()
        };
        assert_ne!(acts(algo.as_ref()), acts(back.as_ref()), "{name}: seeds 0 and 99 act alike");
        back.load(&p).unwrap();
        assert!(checkpoint::load_optimizers(&mut back.optimizers_mut(), 60, &opt).unwrap());
        assert_eq!(acts(algo.as_ref()), acts(back.as_ref()), "{name}");
        // With the optimizer state, the next updates are the uninterrupted run's, bit for bit.
        let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(5), ChaCha8Rng::seed_from_u64(5));
        for _ in 0..3 {
            let b = sampler.sample(16, &mut r1);
            let _ = sampler.sample(16, &mut r2);
            assert_eq!(algo.update(&b, &mut r1).unwrap(), back.update(&b, &mut r2).unwrap(), "{name}");
        }
        assert_eq!(acts(algo.as_ref()), acts(back.as_ref()), "{name} after resumed updates");
        // `macflow eval` rebuilds it from the header alone.
        let r = macflow::train::eval_checkpoint(&p, "hopper-3x1", 1, 0, DeviceKind::Flex, 1).unwrap();
        assert!(r.mean_return.is_finite(), "{name}");
        // Another algorithm's checkpoint is refused, naming the file.
        let other = if name == "omiga" { "icq" } else { "omiga" };
        let mut wrong = make(other, env.spec(), DeviceKind::Flex, 0, Some(&small(other))).unwrap();
        let e = format!("{:#}", wrong.load(&p).unwrap_err());
        assert!(e.contains("ckpt.safetensors") && e.contains(&format!("holds algorithm '{name}'")), "{e}");
    }
}

/// The actor processes' one forward pass over the deployed weights acts as `act` does,
/// on `[-1, 1]` boxes and on MPE Spread's `[0, 1]`, with and without exploration noise.
#[test]
fn deployed_weights_act_as_the_algorithm_does() {
    for env_id in ["hopper-3x1", "mpe-spread"] {
        let mut env = make_env(env_id, &EnvOptions::default()).unwrap();
        let spec = env.spec().clone();
        let obs = env.reset(3);
        for (name, _) in ALGOS {
            for noise_std in [0.0, 0.2] {
                let mut cfg = small(name);
                cfg["exploration_noise"] = json!(noise_std);
                let algo = make(name, &spec, DeviceKind::Flex, 7, Some(&cfg)).unwrap();
                let w = algo.deployed_weights().unwrap();
                for (agent, obs_i) in obs.iter().enumerate() {
                    let mut policy = AgentPolicy::new(&w.spec, &spec, agent).unwrap();
                    let o: Vec<f32> = obs_i.iter().map(|&x| x as f32).collect();
                    let got = policy.act(&w.flat, &o, None, &mut ChaCha8Rng::seed_from_u64(11)).unwrap();
                    let noise = macflow::algo::nets::normal(
                        &mut ChaCha8Rng::seed_from_u64(11),
                        algo.noise_dim(agent),
                    );
                    let want = algo.act(agent, &o, &noise, None).unwrap();
                    let (Action::Continuous(g), Action::Continuous(w)) = (&got, &want) else {
                        unreachable!()
                    };
                    for (x, y) in g.iter().zip(w) {
                        assert!((x - y).abs() < 1e-5, "{name} on {env_id}, agent {agent}: {g:?} vs {w:?}");
                    }
                }
            }
        }
    }
}

#[test]
fn discrete_actions_and_other_configs_are_clear_errors() {
    let discrete = make_env("mpe-spread-discrete", &EnvOptions::default()).unwrap();
    let hopper = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    for (name, _) in ALGOS {
        let e = make(name, discrete.spec(), DeviceKind::Flex, 0, None).err().unwrap().to_string();
        assert!(e.contains("continuous actions only") && e.contains("mpe-spread-discrete"), "{name}: {e}");
        let e =
            make(name, hopper.spec(), DeviceKind::Flex, 0, Some(&json!({"flow_steps": 3}))).err().unwrap();
        assert!(e.to_string().contains("unknown field `flow_steps`"), "{name}: {e}");
        let e = make(name, hopper.spec(), DeviceKind::Flex, 0, Some(&json!({"tau": 2.0}))).err().unwrap();
        assert!(e.to_string().contains("tau must be in [0, 1]"), "{name}: {e}");
    }
}

/// A one-step batch on the XOR game's spec (two agents, observation `[1]`, one action
/// each in [-1, 1]; every transition terminal) with the given actions and rewards.
fn one_step_batch(actions: Vec<f32>, rewards: Vec<f32>) -> Batch {
    let b = actions.len() / 2;
    Batch {
        size: b,
        dims: Dims { t: b, n: 2, o: 1, a: 1, s: 1, k: 0 },
        obs: vec![1.0; 2 * b],
        actions,
        rewards,
        next_obs: vec![0.0; 2 * b],
        terminal: vec![1.0; b],
        next_actions: Some(vec![0.0; 2 * b]),
        legal: None,
        next_legal: None,
    }
}

/// Data actions in [-0.2, 0.2] with the team reward `a_0 + a_1`: a critic free to
/// extrapolate values the unseen (0.9, 0.9) above any data action; CQL's penalty must
/// hold it below the best data action, and without the penalty it does not.
#[test]
fn macql_penalty_holds_unseen_actions_below_the_data() {
    let spec = make_env("xor", &EnvOptions::default()).unwrap().spec().clone();
    let train = |cql_alpha: f64, importance_sampling: bool| {
        let cfg = macflow::algo::merge_config(
            macflow::algo::macql::MaCqlConfig::default(),
            &json!({"hidden": [32, 32], "adam": {"lr": 1e-3}, "cql_alpha": cql_alpha, "cql_samples": 4,
                   "cql_importance_sampling": importance_sampling}),
        )
        .unwrap();
        let mut algo = MaCql::new(&spec, cfg, DeviceKind::Flex, 0).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..400 {
            let actions: Vec<f32> = (0..2 * 64).map(|_| rng.random_range(-0.2..0.2)).collect();
            let rewards = actions.chunks(2).flat_map(|p| [p[0] + p[1]; 2]).collect();
            algo.update(&one_step_batch(actions, rewards), &mut rng).unwrap();
        }
        let q = algo.q_tot(&[1.0, 1.0, 1.0, 1.0], &[0.2, 0.2, 0.9, 0.9]);
        (q[0], q[1])
    };
    let (data, unseen) = train(3.0, true);
    assert!(unseen < data - 0.1, "α_cql 3: Q(0.9, 0.9) = {unseen} vs Q(0.2, 0.2) = {data}");
    let (data, unseen) = train(0.0, true);
    assert!(unseen > data, "α_cql 0: Q(0.9, 0.9) = {unseen} vs Q(0.2, 0.2) = {data}");
    // CQL's `min_q_version = 2` (raw values, the data's among them) holds it down too.
    let (data, unseen) = train(3.0, false);
    assert!(unseen < data - 0.1, "α_cql 3, version 2: Q(0.9, 0.9) = {unseen} vs Q(0.2, 0.2) = {data}");
}

#[test]
fn macql_policy_share_by_hand() {
    use burn::tensor::{Tensor, TensorData};
    use macflow::algo::macql::cql_policy_share;
    let device = DeviceKind::Flex.device();
    let ln2 = std::f32::consts::LN_2;
    // Column 0 is the uniform sample. Row 0: equal values, weight 2/3 on columns 1 and 2.
    // Row 1: exp-weights 2, 1, 2, so 3/5 on columns 1 and 2.
    let q = |t: f32| {
        let v = vec![0.0, 0.0, 0.0, t * ln2, 0.0, t * ln2];
        Tensor::<2>::from_data(TensorData::new(v, [2, 3]), &device)
    };
    let want = (2.0 / 3.0 + 3.0 / 5.0) / 2.0;
    assert!((cql_policy_share(q(1.0), 1..3, 1.0) - want).abs() < 1e-6);
    // The temperature divides the values first: T = 2 on doubled values is the same.
    assert!((cql_policy_share(q(2.0), 1..3, 2.0) - want).abs() < 1e-6);
    // Every column a policy column: all the weight; column 1 alone: 1/3 and 1/5.
    assert!((cql_policy_share(q(1.0), 0..3, 1.0) - 1.0).abs() < 1e-6);
    assert!((cql_policy_share(q(1.0), 1..2, 1.0) - (1.0 / 3.0 + 1.0 / 5.0) / 2.0).abs() < 1e-6);
}

#[test]
fn icq_targets_by_hand() {
    // B = 3, N = 2, γ = 0.5. Rows 0 and 1 bootstrap from Q̄' = 2 and 4; row 2 is terminal
    // (its Q̄' of 100 must not enter the softmax). With α = 2 the weights over the two
    // live rows are 2 e^{1} / (e^{1} + e^{2}) = 2 / (1 + e) and 2 e / (1 + e).
    let rewards = [1.0, 3.0, 0.0, 0.0, 5.0, 5.0];
    let terminal = [0.0, 0.0, 1.0];
    let q = [2.0, 4.0, 100.0];
    let e = std::f32::consts::E;
    let y = icq_targets(&rewards, &terminal, &q, 2, 0.5, 2.0);
    let want = [2.0 + 0.5 * 2.0 / (1.0 + e) * 2.0, 0.5 * 2.0 * e / (1.0 + e) * 4.0, 5.0];
    for (g, w) in y.iter().zip(want) {
        assert!((g - w).abs() < 1e-5, "{y:?} vs {want:?}");
    }
    // A large α weighs every live row alike: the SARSA target.
    let y = icq_targets(&rewards, &terminal, &q, 2, 0.5, 1e9);
    assert!((y[0] - 3.0).abs() < 1e-4 && (y[1] - 2.0).abs() < 1e-4 && y[2] == 5.0, "{y:?}");
}

/// ICQ's critic bootstraps from the data's next actions only: a batch without them is
/// refused, and changing them (all else equal) changes the critic's loss.
#[test]
fn icq_bootstraps_from_the_data_next_actions() {
    let ds = hopper_data(2);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = sampler.sample(32, &mut rng);
    assert!(batch.terminal.contains(&0.0));
    let loss = |b: &Batch| {
        let mut icq = make("icq", env.spec(), DeviceKind::Flex, 0, Some(&small("icq"))).unwrap();
        icq.update(b, &mut ChaCha8Rng::seed_from_u64(1)).unwrap()["critic_loss"]
    };
    assert_eq!(loss(&batch), loss(&batch));
    let mut other = batch.clone();
    other.next_actions = Some(other.next_actions.unwrap().iter().map(|a| -a).collect());
    assert_ne!(loss(&batch), loss(&other));
    let mut none = batch.clone();
    none.next_actions = None;
    let mut icq = make("icq", env.spec(), DeviceKind::Flex, 0, Some(&small("icq"))).unwrap();
    let e = icq.update(&none, &mut rng).unwrap_err().to_string();
    assert!(e.contains("next actions") && e.contains("needs_next_actions"), "{e}");
}

/// Data with two modes per agent, −0.5 (team reward 0) and 0.5 (reward 1): plain BC acts
/// between them, the advantage-weighted BC of ICQ and OMIGA picks the rewarded mode.
#[test]
fn icq_and_omiga_weighted_bc_pick_the_rewarded_data_mode() {
    let spec = make_env("xor", &EnvOptions::default()).unwrap().spec().clone();
    let run = |name: &str, extra: serde_json::Value| {
        let mut cfg = json!({"hidden": [32, 32], "adam": {"lr": 1e-3}, "mixer_hidden": [16]});
        cfg.as_object_mut().unwrap().extend(extra.as_object().unwrap().clone());
        let mut algo = make(name, &spec, DeviceKind::Flex, 0, Some(&cfg)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for _ in 0..600 {
            let actions: Vec<f32> =
                (0..64).flat_map(|_| [if rng.random::<bool>() { 0.5 } else { -0.5 }; 2]).collect();
            let rewards = actions.chunks(2).flat_map(|p| [(p[0] > 0.0) as u8 as f32; 2]).collect();
            algo.update(&one_step_batch(actions, rewards), &mut rng).unwrap();
        }
        [0, 1].map(|i| scalar(&algo.act(i, &[1.0], &[0.0], None).unwrap()))
    };
    let icq = run("icq", json!({"actor_temperature": 0.05}));
    assert!(icq.iter().all(|a| (a - 0.5).abs() < 0.15), "ICQ {icq:?}");
    let omiga = run("omiga", json!({"alpha": 0.05}));
    assert!(omiga.iter().all(|a| (a - 0.5).abs() < 0.15), "OMIGA {omiga:?}");
    // With temperatures so large that every weight is about 1, both are BC: between the modes.
    let flat = run("omiga", json!({"alpha": 1e6}));
    assert!(flat.iter().all(|a| a.abs() < 0.3), "OMIGA α 1e6 {flat:?}");
    let flat = run("icq", json!({"actor_temperature": 1e6}));
    assert!(flat.iter().all(|a| a.abs() < 0.3), "ICQ β 1e6 {flat:?}");
}

/// OMIGA's value loss is minimized where `E exp(w (q − v) / α) = 1`, i.e. at the
/// in-sample soft maximum `v* = (α / w) ln E exp(w q / α)` over the data's values `q`:
/// no action outside the data enters it.
#[test]
fn omiga_value_loss_is_minimized_at_the_in_sample_soft_maximum() {
    let d = DeviceKind::Flex.device();
    let (q, w, alpha) = ([0.0f32, 1.0, 3.0], 0.5f32, 2.0f64);
    let v_star =
        (alpha as f32 / w) * (q.iter().map(|&x| (w * x / alpha as f32).exp()).sum::<f32>() / 3.0).ln();
    assert!(v_star > 1.33 && v_star < 3.0, "{v_star}");
    // The loss is scaled by exp(−z_max), which depends on v: undo it to compare values.
    let loss = |v: f32| {
        let t = |x: Vec<f32>| macflow::algo::nets::tensor2(x, 1, 3, &d);
        let z: Vec<f32> = q.iter().map(|&x| (w * (x - v) / alpha as f32).clamp(-10.0, 10.0)).collect();
        let z_max = z.iter().copied().fold(-1.0f32, f32::max);
        omiga_value_loss(t(z), t(vec![w; 3]), t(vec![v; 3]), alpha).into_scalar::<f32>() * z_max.exp()
    };
    for dv in [-0.3f32, -0.05, 0.05, 0.3] {
        assert!(
            loss(v_star) < loss(v_star + dv),
            "v* {v_star}: loss {} vs {} at {dv:+}",
            loss(v_star),
            loss(v_star + dv)
        );
    }
}

/// OMAR's search finds the peak of a known Q far from where it starts, and improves on
/// the start in every row; with one round and one sample it cannot.
#[test]
fn omar_search_climbs_a_known_q() {
    let q = |x: &[f32], peak: f32| -> Vec<f32> { x.iter().map(|&v| -(v - peak).powi(2)).collect() };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let start = [-0.5f32, 0.9, 0.0];
    let (best, score) = cem_search(&start, 1, 2.0, 3, 10, 10, &mut rng, |c| q(c, 0.6));
    for (r, (&b, &s)) in best.iter().zip(&score).enumerate() {
        assert!((b - 0.6).abs() < 0.15, "row {r}: {best:?}");
        assert!(s > q(&[start[r]], 0.6)[0] || (start[r] - 0.6).abs() < 0.15, "row {r}: {s}");
        assert_eq!(s, q(&[b], 0.6)[0]);
    }
    // Two action dimensions, rows independent.
    let (best, _) = cem_search(&[0.0, 0.0, 0.5, -0.5], 2, 1.0, 4, 20, 5, &mut rng, |c| {
        c.chunks(2).map(|p| -(p[0] - 0.3).powi(2) - (p[1] + 0.7).powi(2)).collect()
    });
    for p in best.chunks(2) {
        assert!((p[0] - 0.3).abs() < 0.2 && (p[1] + 0.7).abs() < 0.2, "{best:?}");
    }
}

/// The quadratic game with uniform data. With `mixing = 1` OMAR's actors get no gradient
/// from their critics, only the pull toward the actions the search finds on them: they
/// reach each agent's rewarding action only if the search finds it.
#[test]
fn omar_actors_rectified_by_the_search_alone_reach_the_rewarding_actions() {
    let spec = make_env("xor", &EnvOptions::default()).unwrap().spec().clone();
    let cfg = json!({"hidden": [32, 32], "adam": {"lr": 1e-3}, "cql_samples": 4, "mixing": 1.0});
    let mut algo = make("omar", &spec, DeviceKind::Flex, 0, Some(&cfg)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let c = [0.6f32, -0.6];
    let mut gains = Vec::new();
    for _ in 0..500 {
        let actions: Vec<f32> = (0..2 * 128).map(|_| rng.random_range(-1.0..1.0)).collect();
        let rewards = actions.iter().enumerate().map(|(j, &a)| -(a - c[j % 2]).powi(2)).collect();
        gains.push(algo.update(&one_step_batch(actions, rewards), &mut rng).unwrap()["search_gain"]);
    }
    let acts = [0, 1].map(|i| scalar(&algo.act(i, &[1.0], &[0.0], None).unwrap()));
    assert!((acts[0] - 0.6).abs() < 0.15 && (acts[1] + 0.6).abs() < 0.15, "OMAR {acts:?}");
    assert!(gains.iter().all(|&g| g >= 0.0) && gains[..50].iter().sum::<f64>() > 0.0, "{gains:?}");
}

#[test]
fn cli_trains_evaluates_and_resumes_each() {
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_macflow");
    let run = |args: &[&str]| {
        let out = std::process::Command::new(bin).args(args).current_dir(dir.path()).output().unwrap();
        assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    run(&["collect", "--env", "hopper-3x1", "--episodes", "2", "--out", "d.safetensors"]);
    for (name, critic_loss) in ALGOS {
        let cfg = small(name).to_string();
        let out_dir = format!("run-{name}");
        let train = [
            "train",
            "--algo",
            name,
            "--env",
            "hopper-3x1",
            "--dataset",
            "d.safetensors",
            "--steps",
            "6",
            "--eval-every",
            "3",
            "--eval-episodes",
            "1",
            "--batch-size",
            "8",
            "--config",
            &cfg,
            "--out",
            &out_dir,
            "--resume",
        ];
        let out = run(&train);
        assert!(out.contains(&format!("{name} on hopper-3x1: 6 steps")), "{out}");
        let ckpt = format!("{out_dir}/checkpoint.safetensors");
        let r: serde_json::Value = serde_json::from_str(&run(&[
            "eval",
            "--checkpoint",
            &ckpt,
            "--env",
            "hopper-3x1",
            "--episodes",
            "1",
        ]))
        .unwrap();
        assert_eq!(r["episodes"], 1, "{name}");

        // The probe reads the checkpoint, writes nothing but its JSON, and repeats itself.
        let before = std::fs::read(dir.path().join(&ckpt)).unwrap();
        let probe = |json: &str| {
            run(&[
                "probe",
                "--checkpoint",
                &ckpt,
                "--env",
                "hopper-3x1",
                "--dataset",
                "d.safetensors",
                "--batches",
                "3",
                "--batch-size",
                "8",
                "--json",
                json,
            ]);
            serde_json::from_str::<serde_json::Value>(
                &std::fs::read_to_string(dir.path().join(json)).unwrap(),
            )
            .unwrap()
        };
        let (p, again) = (probe("p1.json"), probe("p2.json"));
        assert_eq!(p["metrics"], again["metrics"], "{name}");
        assert_eq!(
            std::fs::read(dir.path().join(&ckpt)).unwrap(),
            before,
            "{name}: probe changed the checkpoint"
        );
        assert_eq!(p["algo"], name);
        assert!(p["metrics"][critic_loss]["mean"].as_f64().unwrap().is_finite(), "{name}: {p}");
        assert!(
            p["metrics"][critic_loss]["std"].as_f64().unwrap() > 0.0,
            "{name}: one batch three times? {p}"
        );
    }
    // A checkpoint probed in another env: one error naming both, and no JSON written.
    let out = std::process::Command::new(bin)
        .args(["probe", "--checkpoint", "run-macql/checkpoint.safetensors", "--env", "mpe-spread"])
        .args(["--dataset", "d.safetensors", "--json", "wrong.json"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("run-macql/checkpoint.safetensors")
            && err.contains("mpe-spread"),
        "{err}"
    );
    assert!(!dir.path().join("wrong.json").exists());
}
