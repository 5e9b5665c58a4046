//! The generative BC baselines of appendix F, Flow BC and Diffusion BC: checkpoints,
//! errors, the lean deployment paths, and what factorized generative BC can and cannot
//! fit on the XOR data (appendix H.3).
use macflow::algo::diffusion_bc::{DiffusionBc, DiffusionBcConfig};
use macflow::algo::flow_bc::{FlowBc, FlowBcConfig};
use macflow::algo::{Algorithm, make, merge_config};
use macflow::data::batch::DatasetSampler;
use macflow::data::collect::collect;
use macflow::env::didactic::xor::xor_mode_masses;
use macflow::env::{Action, ActionSpace, EnvOptions, RandomPolicy, make_env};
use macflow::nn::DeviceKind;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

const BASELINES: [&str; 2] = ["flow-bc", "diffusion-bc"];

fn random_data(env_id: &str, episodes: usize) -> macflow::data::Dataset {
    let mut env = make_env(env_id, &EnvOptions::default()).unwrap();
    collect(env.as_mut(), &mut RandomPolicy, episodes, 0, 1, |_, _| {}).unwrap()
}

fn first(a: &Action) -> f64 {
    match a {
        Action::Continuous(v) => v[0],
        Action::Discrete(_) => panic!("continuous action expected"),
    }
}

#[test]
fn checkpoints_round_trip_to_identical_actions() {
    let ds = random_data("hopper-3x1", 2);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let mut env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let cfg = json!({"hidden": [16, 16]});
    let dir = tempfile::tempdir().unwrap();
    for name in BASELINES {
        let mut algo = make(name, env.spec(), DeviceKind::Flex, 0, Some(&cfg)).unwrap();
        assert_eq!(algo.name(), name);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for _ in 0..3 {
            let m = algo.update(&sampler.sample(8, &mut rng), &mut rng).unwrap();
            assert!(m.values().all(|v| v.is_finite()), "{name}: {m:?}");
        }
        let p = dir.path().join(format!("{name}.safetensors"));
        algo.save(&p).unwrap();
        let obs = env.reset(4);
        let acts = |algo: &dyn Algorithm| -> Vec<Action> {
            (0..3)
                .map(|i| {
                    let o: Vec<f32> = obs[i].iter().map(|&x| x as f32).collect();
                    let noise: Vec<f32> =
                        (0..algo.noise_dim(i)).map(|j| (j as f32 * 0.37 + i as f32).sin()).collect();
                    algo.act(i, &o, &noise, None).unwrap()
                })
                .collect()
        };
        let want = acts(algo.as_ref());
        // `act` is a function of its inputs: the same call twice gives the same action.
        assert_eq!(want, acts(algo.as_ref()), "{name}");
        let mut back = make(name, env.spec(), DeviceKind::Flex, 99, Some(&cfg)).unwrap();
        assert_ne!(want, acts(back.as_ref()), "{name}: differently seeded nets should differ");
        back.load(&p).unwrap();
        assert_eq!(want, acts(back.as_ref()), "{name}");
        let none = vec![None; 3];
        let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(7), ChaCha8Rng::seed_from_u64(7));
        assert_eq!(algo.act_all(&obs, &none, &mut r1).unwrap(), back.act_all(&obs, &none, &mut r2).unwrap());
        // `macflow eval` rebuilds from the header alone.
        let r = macflow::train::eval_checkpoint(&p, "hopper-3x1", 1, 0, DeviceKind::Flex, 1).unwrap();
        assert!(r.mean_return.is_finite(), "{name}");
    }
    // One algorithm's checkpoint is not another's.
    let mut diffusion = make("diffusion-bc", env.spec(), DeviceKind::Flex, 0, Some(&cfg)).unwrap();
    let e = format!("{:#}", diffusion.load(&dir.path().join("flow-bc.safetensors")).unwrap_err());
    assert!(
        e.contains("holds algorithm 'flow-bc', not 'diffusion-bc'") && e.contains("flow-bc.safetensors"),
        "{e}"
    );
}

#[test]
fn what_does_not_fit_is_a_clear_error() {
    let cheetah = random_data("halfcheetah-6x1", 1);
    let wrong = DatasetSampler::new(&cheetah).unwrap();
    let discrete = random_data("mpe-spread-discrete", 1);
    let discrete = DatasetSampler::new(&discrete).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for name in BASELINES {
        let mut algo = make(name, env.spec(), DeviceKind::Flex, 0, Some(&json!({"hidden": [8]}))).unwrap();
        let e = algo.update(&wrong.sample(4, &mut rng), &mut rng).unwrap_err().to_string();
        assert!(e.contains("batch has [N, O, A] = [6, ") && e.contains("built for [3, "), "{name}: {e}");
        let e = algo.update(&discrete.sample(4, &mut rng), &mut rng).unwrap_err().to_string();
        assert!(e.contains("(discrete)") && e.contains("hopper-3x1"), "{name}: {e}");
        let e = algo.act(0, &[0.0; 8], &[0.0; 2], None).unwrap_err().to_string();
        assert!(e.contains("noise has 2 values"), "{name}: {e}");
        let e = algo.act(3, &[0.0; 8], &[], None).unwrap_err().to_string();
        assert!(e.contains("agent 3 out of range"), "{name}: {e}");
        let e = make(name, env.spec(), DeviceKind::Flex, 0, Some(&json!({"flow_step": 3}))).err().unwrap();
        assert!(e.to_string().contains("unknown field `flow_step`"), "{name}: {e}");
    }
    // Noise for the DDPM chain: x_K and 199 more steps of one value per action dimension.
    let ddpm = make("diffusion-bc", env.spec(), DeviceKind::Flex, 0, Some(&json!({"hidden": [8]}))).unwrap();
    assert_eq!(ddpm.noise_dim(0), 200);
    // The learners themselves refuse boxes other than [-1, 1]; `make` serves them through
    // the unit-box map, so agent 1's actions fill its [-2, 2] at twice the unit action.
    let xor = make_env("xor", &EnvOptions::default()).unwrap().spec().clone();
    let mut spec = xor.clone();
    spec.agents[1].action = ActionSpace::Continuous { dim: 1, low: -2.0, high: 2.0 };
    let e = FlowBc::new(&spec, FlowBcConfig::default(), DeviceKind::Flex, 0).err().unwrap().to_string();
    assert!(e.contains("must live in [-1, 1]"), "{e}");
    for name in BASELINES {
        let wide = make(name, &spec, DeviceKind::Flex, 0, Some(&json!({"hidden": [8]}))).unwrap();
        let unit = make(name, &xor, DeviceKind::Flex, 0, Some(&json!({"hidden": [8]}))).unwrap();
        let noise = vec![0.3; unit.noise_dim(1)];
        let (Action::Continuous(w), Action::Continuous(u)) =
            (wide.act(1, &[0.0], &noise, None).unwrap(), unit.act(1, &[0.0], &noise, None).unwrap())
        else {
            unreachable!("continuous")
        };
        assert!((w[0] - 2.0 * u[0]).abs() < 1e-5, "{name}: {w:?} vs 2 × {u:?}");
    }
    let e = DiffusionBc::new(
        env.spec(),
        DiffusionBcConfig { time_embedding_dim: 5, ..Default::default() },
        DeviceKind::Flex,
        0,
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("time_embedding_dim must be even"), "{e}");
}

#[test]
fn lean_deployment_paths_match_act() {
    let env = make_env("halfcheetah-6x1", &EnvOptions::default()).unwrap();
    for sharing in ["shared", "per_agent"] {
        let cfg = json!({"hidden": [32, 32], "sharing": sharing});
        let flow = FlowBc::new(
            env.spec(),
            merge_config(FlowBcConfig::default(), &cfg).unwrap(),
            DeviceKind::Flex,
            3,
        )
        .unwrap();
        let ddpm = DiffusionBc::new(
            env.spec(),
            merge_config(DiffusionBcConfig::default(), &cfg).unwrap(),
            DeviceKind::Flex,
            3,
        )
        .unwrap();
        for agent in [0, 2, 5] {
            let o = env.spec().agents[agent].obs_dim;
            let obs: Vec<f32> = (0..o).map(|j| (j as f32 * 0.7 + agent as f32).sin()).collect();
            let z = |k: usize| -> Vec<f32> { (0..k).map(|j| (j as f32 * 1.3 + 0.2).cos()).collect() };
            let burn = first(&flow.act(agent, &obs, &z(1), None).unwrap());
            let lean = flow.deployed_policy(agent).unwrap().sample(&obs, &z(1))[0].clamp(-1.0, 1.0) as f64;
            assert!((burn - lean).abs() < 1e-5, "flow-bc {sharing} agent {agent}: burn {burn} lean {lean}");
            let burn = first(&ddpm.act(agent, &obs, &z(200), None).unwrap());
            let lean = ddpm.deployed_policy(agent).unwrap().sample(&obs, &z(200))[0] as f64;
            assert!(
                (burn - lean).abs() < 1e-4,
                "diffusion-bc {sharing} agent {agent}: burn {burn} lean {lean}"
            );
        }
    }
}

#[test]
fn discrete_baselines_train_and_act_legally() {
    let mut env = make_env("mpe-spread-discrete", &EnvOptions::default()).unwrap();
    let ds = collect(env.as_mut(), &mut RandomPolicy, 1, 0, 1, |_, _| {}).unwrap();
    let sampler = DatasetSampler::new(&ds).unwrap();
    for name in BASELINES {
        let mut algo = make(name, env.spec(), DeviceKind::Flex, 0, Some(&json!({"hidden": [16]}))).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let m = algo.update(&sampler.sample(8, &mut rng), &mut rng).unwrap();
        assert!(m.values().all(|v| v.is_finite() && *v > 0.0), "{name}: {m:?}");
        // Only action 2 legal: whatever the network says, that is the action.
        let legal = [false, false, true, false, false];
        let o = env.spec().agents[0].obs_dim;
        let noise = vec![0.5; algo.noise_dim(0)];
        assert_eq!(algo.act(0, &vec![0.1; o], &noise, Some(&legal)).unwrap(), Action::Discrete(2), "{name}");
        assert!(macflow::eval::evaluate(algo.as_ref(), env.as_mut(), 1, 0).unwrap().mean_return.is_finite());
    }
}

/// Trains `name` on the XOR data and returns each agent's marginal draws.
fn xor_marginals(name: &str, cfg: serde_json::Value, steps: usize) -> [Vec<f64>; 2] {
    let mut env = make_env("xor", &EnvOptions::default()).unwrap();
    let mut modes = macflow::env::registry::behaviour_policy("xor", "modes").unwrap();
    let ds = collect(env.as_mut(), modes.as_mut(), 2000, 0, 1, |_, _| {}).unwrap();
    let sampler = DatasetSampler::new(&ds).unwrap();
    let spec = env.spec().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let obs = env.reset(0);
    let draws = |sample: &dyn Fn(usize, &mut ChaCha8Rng) -> Vec<f32>, rng: &mut ChaCha8Rng| {
        [0, 1].map(|i| sample(i, rng).iter().map(|&x| x.clamp(-1.0, 1.0) as f64).collect::<Vec<_>>())
    };
    match name {
        "flow-bc" => {
            let mut algo =
                FlowBc::new(&spec, merge_config(FlowBcConfig::default(), &cfg).unwrap(), DeviceKind::Flex, 0)
                    .unwrap();
            for _ in 0..steps {
                algo.update(&sampler.sample(256, &mut rng), &mut rng).unwrap();
            }
            draws(&|i, r| algo.sample(i, &obs[i], 2000, r), &mut rng)
        }
        _ => {
            let mut algo = DiffusionBc::new(
                &spec,
                merge_config(DiffusionBcConfig::default(), &cfg).unwrap(),
                DeviceKind::Flex,
                0,
            )
            .unwrap();
            for _ in 0..steps {
                algo.update(&sampler.sample(256, &mut rng), &mut rng).unwrap();
            }
            draws(&|i, r| algo.sample(i, &obs[i], 2000, r), &mut rng)
        }
    }
}

/// Each agent's marginal is the dataset's: half its mass near −1, half near +1, none
/// collapsed at the centre (where unit-Gaussian BC sits). The agents draw independently,
/// so the joint sample pairs them at random: about half of it lands on the aligned
/// corners (±1, ±1), which the data never shows.
fn assert_bimodal_marginals_and_factorized_joint(name: &str, [a0, a1]: &[Vec<f64>; 2]) {
    for (i, a) in [a0, a1].iter().enumerate() {
        let n = a.len() as f64;
        let near = |m: f64| a.iter().filter(|&&x| (x - m).abs() < 0.5).count() as f64 / n;
        let (neg, pos) = (near(-1.0), near(1.0));
        assert!(neg + pos > 0.85, "{name} agent {i}: {neg:.3} near -1, {pos:.3} near +1");
        assert!(
            (neg - 0.5).abs() < 0.12 && (pos - 0.5).abs() < 0.12,
            "{name} agent {i}: {neg:.3} / {pos:.3}"
        );
        let mean_abs = a.iter().map(|x| x.abs()).sum::<f64>() / n;
        assert!(mean_abs > 0.75, "{name} agent {i}: mean |a| {mean_abs:.3}");
    }
    let pairs: Vec<[f64; 2]> = a0.iter().zip(a1).map(|(&x, &y)| [x, y]).collect();
    let (m1, m2, elsewhere) = xor_mode_masses(&pairs, 0.5);
    assert!((m1 + m2 - 0.5).abs() < 0.15, "{name}: joint modes {m1:.3} + {m2:.3}");
    let aligned = pairs.iter().filter(|p| p[0] * p[1] > 0.25).count() as f64 / pairs.len() as f64;
    assert!((aligned - 0.5).abs() < 0.15 && aligned <= elsewhere, "{name}: aligned corners {aligned:.3}");
}

#[test]
fn xor_flow_bc_fits_each_marginal_but_not_the_joint() {
    let r = xor_marginals("flow-bc", json!({"hidden": [64, 64], "adam": {"lr": 1e-3}}), 600);
    assert_bimodal_marginals_and_factorized_joint("flow-bc", &r);
}

#[test]
fn xor_diffusion_bc_fits_each_marginal_but_not_the_joint() {
    let r = xor_marginals("diffusion-bc", json!({"hidden": [64, 64], "adam": {"lr": 1e-3}}), 600);
    assert_bimodal_marginals_and_factorized_joint("diffusion-bc", &r);
}

/// MATD3 in an env whose actions lie in [0, 1] (continuous MPE Spread): the actors act
/// inside the box, with and without exploration, and the critic learns from the data's
/// actions mapped to the actors' [-1, 1].
#[test]
fn matd3_acts_inside_boxes_other_than_the_unit_one() {
    use macflow::algo::nets::ActionBox;
    let mut env = make_env("mpe-spread", &EnvOptions::default()).unwrap();
    let spec = env.spec().clone();
    let b = ActionBox::of(&spec, "test").unwrap();
    assert_eq!((b.offset[0], b.scale[0]), (0.5, 0.5));
    assert_eq!(b.normalize(&[0.0, 1.0, 0.25]), [-1.0, 1.0, -0.5]);
    let over = serde_json::json!({"hidden": [16, 16], "exploration_noise": 2.0});
    let mut algo = macflow::algo::make("matd3", &spec, DeviceKind::Flex, 1, Some(&over)).unwrap();
    let ds = collect(env.as_mut(), &mut RandomPolicy, 2, 0, 1, |_, _| {}).unwrap();
    let sampler = macflow::data::batch::DatasetSampler::new(&ds).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for _ in 0..3 {
        let m = algo.update(&sampler.sample(16, &mut rng), &mut rng).unwrap();
        assert!(m["critic_loss"].is_finite());
    }
    for exploring in [true, false] {
        algo.set_exploration(exploring);
        let obs = env.reset(3);
        let legal = vec![None; spec.n_agents()];
        for _ in 0..20 {
            for a in algo.act_all(&obs, &legal, &mut rng).unwrap() {
                let Action::Continuous(v) = a else { panic!("continuous") };
                assert!(v.iter().all(|x| (0.0..=1.0).contains(x)), "{v:?}");
            }
        }
    }
    // The unit box maps to itself, bit for bit.
    let hc = make_env("halfcheetah-6x1", &EnvOptions::default()).unwrap();
    let unit = ActionBox::of(hc.spec(), "test").unwrap();
    let x = [-1.0f32, -0.3, 0.0, 0.7, 1.0, 0.123_456_7];
    assert_eq!(unit.normalize(&x), x);
}
