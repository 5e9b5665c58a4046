//! MAC-Flow: update mechanics on small networks, what each loss may touch, checkpoints,
//! and the pure-coordination outcome of appendix H.2 at small size.
use macflow::algo::macflow::{
    ActorQ, CriticKind, DistillReduction, FlowKind, MacFlow, MacFlowConfig, TdActions,
};
use macflow::algo::nets::{normal, uniform};
use macflow::algo::{Algorithm, EvalNoise, make};
use macflow::data::batch::DatasetSampler;
use macflow::data::collect::collect;
use macflow::env::{EnvOptions, RandomPolicy, make_env};
use macflow::nn::DeviceKind;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn small() -> MacFlowConfig {
    MacFlowConfig { hidden: vec![32, 32], ..MacFlowConfig::default() }
}

fn hopper_data(episodes: usize) -> macflow::data::Dataset {
    let mut env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    collect(env.as_mut(), &mut RandomPolicy, episodes, 0, 1, |_, _| {}).unwrap()
}

/// Parameters of one of the networks, flattened, for before/after comparisons.
fn weights(algo: &MacFlow, which: &str) -> Vec<f32> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.safetensors");
    algo.save(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut names: Vec<String> =
        st.names().into_iter().filter(|n| n.starts_with(which)).map(String::from).collect();
    names.sort();
    assert!(!names.is_empty(), "no tensors under {which}");
    names
        .iter()
        .flat_map(|n| {
            st.tensor(n)
                .unwrap()
                .data()
                .chunks(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn one_update_reports_every_loss_and_finite_values() {
    let ds = hopper_data(2);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let mut algo = MacFlow::new(env.spec(), small(), DeviceKind::Flex, 0).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let m = algo.update(&sampler.sample(16, &mut rng), &mut rng).unwrap();
    for k in ["flow_loss", "critic_loss", "distill_loss", "w2_upper_bound", "q_mean", "actor_loss"] {
        assert!(m[k].is_finite(), "{k} = {:?}", m.get(k));
    }
    assert!((m["w2_upper_bound"] - m["distill_loss"].sqrt()).abs() < 1e-9);
}

#[test]
fn each_loss_updates_only_its_own_network() {
    let ds = hopper_data(2);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let run = |cfg: MacFlowConfig| {
        let mut algo = MacFlow::new(env.spec(), cfg, DeviceKind::Flex, 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let before = (weights(&algo, "flow."), weights(&algo, "critic."), weights(&algo, "one_step_policy"));
        algo.update(&sampler.sample(16, &mut rng), &mut rng).unwrap();
        let after = (weights(&algo, "flow."), weights(&algo, "critic."), weights(&algo, "one_step_policy"));
        (before, after)
    };
    let (b, with_q) = run(small());
    let (_, without_q) = run(MacFlowConfig { q_max: false, ..small() });
    let (_, no_distill) = run(MacFlowConfig { distill: false, ..small() });
    // Every network moves in a full update.
    assert_ne!(b.0, with_q.0);
    assert_ne!(b.1, with_q.1);
    assert_ne!(b.2, with_q.2);
    // The Q term of eq. (9) back-propagates through the critic, but must change neither
    // the critic nor the flow: both are identical with and without it.
    assert_eq!(with_q.0, without_q.0, "the actor loss leaked into the flow");
    assert_eq!(with_q.1, without_q.1, "the actor loss leaked into the critic");
    assert_ne!(with_q.2, without_q.2);
    // Without Stage II the one-step policies are untouched.
    assert_eq!(b.2, no_distill.2);
    assert_eq!(with_q.0, no_distill.0);
}

#[test]
fn the_snapshot_order_scores_the_actor_with_the_critic_before_its_step() {
    let ds = hopper_data(2);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let spec = env.spec();
    let make =
        |actor_q| MacFlow::new(spec, MacFlowConfig { actor_q, ..small() }, DeviceKind::Flex, 3).unwrap();
    let (mut in_order, mut snapshot) = (make(ActorQ::Updated), make(ActorQ::Snapshot));
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (b, n, a) = (16, spec.n_agents(), spec.max_action_width());
    let batch = sampler.sample(b, &mut rng);
    // The noise the update draws: flow BC's x_0 and t, the TD target's z, then eq. (9)'s z.
    let mut peek = rng.clone();
    normal(&mut peek, b * n * a);
    uniform(&mut peek, b);
    normal(&mut peek, b * n * a);
    let z = normal(&mut peek, b * n * a);
    // Q_tot of the one-step policies' actions under the critic as it is before the update.
    let (_, raw) = snapshot.joint_and_factorized(&batch.obs, &z, b).unwrap();
    let actions: Vec<f32> = raw.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
    let (q, _) = snapshot.q_tot_action_grad(&batch.obs, &actions, b).unwrap();
    let q_before = q.iter().map(|&x| x as f64).sum::<f64>() / b as f64;

    let m_snapshot = snapshot.update(&batch, &mut rng.clone()).unwrap();
    let m_in_order = in_order.update(&batch, &mut rng.clone()).unwrap();
    let tol = 1e-5 * (1.0 + q_before.abs());
    assert!(
        (m_snapshot["q_policy"] - q_before).abs() < tol,
        "snapshot: the actor saw Q {} where the critic before its step gives {q_before}",
        m_snapshot["q_policy"]
    );
    assert!(
        (m_in_order["q_policy"] - q_before).abs() > 10.0 * tol,
        "in order, the actor should see the critic after its step, not before ({q_before})"
    );
    // Flow BC and the critic step read nothing the actor step writes: both orders give
    // them bit for bit; only the one-step policies differ.
    for net in ["flow.", "critic.", "target_critic."] {
        assert_eq!(weights(&in_order, net), weights(&snapshot, net), "{net}");
    }
    assert_ne!(weights(&in_order, "one_step_policy"), weights(&snapshot, "one_step_policy"));
    // The concurrent branches are reproducible: the same seed gives the same networks.
    let mut again = make(ActorQ::Snapshot);
    again.update(&batch, &mut rng.clone()).unwrap();
    for net in ["flow.", "critic.", "one_step_policy"] {
        assert_eq!(weights(&again, net), weights(&snapshot, net), "{net}");
    }
}

#[test]
fn the_concurrent_schedule_is_the_update_of_the_steps_one_after_the_other() {
    // On a pool of one thread every `join_on_own_cores` runs its two pieces in turn, so
    // Algorithm 1's steps (flow BC included, which on two threads runs beside the
    // critic's Adam step) run one after the other; on two threads they run at once.
    let ds = hopper_data(2);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let run = |threads: usize, actor_q| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let mut algo =
            MacFlow::new(env.spec(), MacFlowConfig { actor_q, ..small() }, DeviceKind::Flex, 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..2 {
            let batch = sampler.sample(16, &mut rng);
            pool.install(|| algo.update(&batch, &mut rng)).unwrap();
        }
        ["flow.", "critic.", "target_critic.", "one_step_policy"].map(|net| weights(&algo, net))
    };
    for actor_q in [ActorQ::Updated, ActorQ::Snapshot] {
        assert!(run(1, actor_q) == run(2, actor_q), "{actor_q:?}");
    }
}

#[test]
fn distillation_shrinks_the_w2_bound() {
    // q_max off: Stage II is pure distillation of the (training) flow; the W2 upper bound
    // sqrt(E ||mu_w - mu_phi||^2) must come down as the one-step policies catch up.
    let ds = hopper_data(3);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let cfg = MacFlowConfig {
        q_max: false,
        adam: macflow::nn::AdamSettings { lr: 1e-3, ..Default::default() },
        ..small()
    };
    let mut algo = MacFlow::new(env.spec(), cfg, DeviceKind::Flex, 1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut w2 = Vec::new();
    for _ in 0..300 {
        w2.push(algo.update(&sampler.sample(64, &mut rng), &mut rng).unwrap()["w2_upper_bound"]);
    }
    let early = w2[..20].iter().sum::<f64>() / 20.0;
    let late = w2[280..].iter().sum::<f64>() / 20.0;
    assert!(late < 0.6 * early, "W2 bound {early:.3} -> {late:.3}");
}

#[test]
fn distillation_reduction_scales_the_term_by_agents_and_dimensions() {
    // Pure distillation (q_max off): the actor's loss is α times the term, whose logged
    // value is eq. (9)'s sum; the mean reduction divides α by N·A (3 agents of 1 dimension).
    let ds = hopper_data(2);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    for (reduction, factor) in [(DistillReduction::Sum, 3.0), (DistillReduction::Mean, 1.0)] {
        let cfg = MacFlowConfig { q_max: false, distill_reduction: reduction, ..small() };
        let mut algo = MacFlow::new(env.spec(), cfg, DeviceKind::Flex, 1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let m = algo.update(&sampler.sample(16, &mut rng), &mut rng).unwrap();
        let want = factor * m["distill_loss"];
        assert!((m["actor_loss"] - want).abs() < 1e-9 * want.abs().max(1.0), "{reduction:?}: {m:?}");
        assert_eq!(m["w2_upper_bound"], m["distill_loss"].sqrt());
    }
}

/// XOR's observation never changes, so with the noise fixed every episode takes the same
/// joint action and gets the same return; fresh noise spreads them; zero noise is the
/// per-agent policy at z = 0.
#[test]
fn evaluation_noise_fresh_fixed_or_zero() {
    let mut env = make_env("xor", &EnvOptions::default()).unwrap();
    let spec = env.spec().clone();
    let eval = |mode: EvalNoise, env: &mut dyn macflow::env::MultiAgentEnv| {
        let algo =
            MacFlow::new(&spec, MacFlowConfig { eval_noise: mode, ..small() }, DeviceKind::Flex, 3).unwrap();
        macflow::eval::evaluate(&algo, env, 8, 5).unwrap()
    };
    let fresh = eval(EvalNoise::Fresh, env.as_mut());
    assert!(fresh.std_return > 0.0, "{fresh:?}");
    let fixed = eval(EvalNoise::Fixed, env.as_mut());
    assert!(fixed.returns.iter().all(|&r| r == fixed.returns[0]), "{fixed:?}");
    assert_eq!(fixed, eval(EvalNoise::Fixed, env.as_mut()), "the fixed draw comes from the seed");
    let zero = eval(EvalNoise::Zero, env.as_mut());
    assert!(zero.returns.iter().all(|&r| r == zero.returns[0]), "{zero:?}");
    let algo = MacFlow::new(&spec, small(), DeviceKind::Flex, 3).unwrap();
    env.reset(0);
    let acts: Vec<_> = (0..2).map(|i| algo.act(i, &[1.0], &[0.0], None).unwrap()).collect();
    let step = env.step(&acts).unwrap();
    assert_eq!(zero.returns[0], step.rewards.iter().sum::<f64>() / 2.0);
    // The centralized ablation has no per-agent policy to act at z = 0.
    let joint = MacFlow::new(
        &spec,
        MacFlowConfig { distill: false, eval_noise: EvalNoise::Zero, ..small() },
        DeviceKind::Flex,
        3,
    )
    .unwrap();
    let e = format!("{:#}", macflow::eval::evaluate(&joint, env.as_mut(), 1, 0).unwrap_err());
    assert!(e.contains("eval_noise = zero acts per agent"), "{e}");
}

/// `macflow-released` is the paper's MAC-Flow with the released code's switches, asks for
/// windowed batches, and its checkpoint rebuilds it (config in the header) for evaluation.
#[test]
fn the_released_code_preset() {
    let cfg = MacFlowConfig::released();
    assert_eq!(
        (cfg.flow, cfg.td_actions, cfg.actor_q, cfg.distill_reduction, cfg.alpha, cfg.adam.eps),
        (FlowKind::Individual, TdActions::OneStep, ActorQ::Snapshot, DistillReduction::Mean, 1.0, 1e-8)
    );
    assert_eq!((cfg.batch_window, cfg.eval_noise), (Some(20), EvalNoise::Fixed));
    let ds = hopper_data(2);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let over = serde_json::json!({"hidden": [16], "batch_window": 4});
    let mut algo = make("macflow-released", env.spec(), DeviceKind::Flex, 0, Some(&over)).unwrap();
    assert_eq!(algo.batch_window(), Some(4));
    assert_eq!(algo.eval_noise(), EvalNoise::Fixed);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = sampler.sample_for(8, algo.batch_window(), &mut rng);
    assert!(algo.update(&batch, &mut rng).unwrap().values().all(|v| v.is_finite()));
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.safetensors");
    algo.save(&p).unwrap();
    let header = macflow::algo::checkpoint::read_header(&std::fs::read(&p).unwrap()).unwrap();
    let back = make(&header.algo, env.spec(), DeviceKind::Flex, 0, Some(&header.config)).unwrap();
    assert_eq!((back.batch_window(), back.eval_noise()), (Some(4), EvalNoise::Fixed));
}

#[test]
fn checkpoint_round_trip_reproduces_actions() {
    let ds = hopper_data(2);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let mut env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let mut algo =
        make("macflow", env.spec(), DeviceKind::Flex, 0, Some(&serde_json::json!({"hidden": [16, 16]})))
            .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for _ in 0..3 {
        algo.update(&sampler.sample(8, &mut rng), &mut rng).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ckpt.safetensors");
    algo.save(&p).unwrap();
    let obs = env.reset(4);
    let noise = vec![0.3f32];
    let want: Vec<_> = (0..3)
        .map(|i| algo.act(i, &obs[i].iter().map(|&x| x as f32).collect::<Vec<_>>(), &noise, None).unwrap())
        .collect();
    let mut fresh =
        make("macflow", env.spec(), DeviceKind::Flex, 99, Some(&serde_json::json!({"hidden": [16, 16]})))
            .unwrap();
    fresh.load(&p).unwrap();
    let got: Vec<_> = (0..3)
        .map(|i| fresh.act(i, &obs[i].iter().map(|&x| x as f32).collect::<Vec<_>>(), &noise, None).unwrap())
        .collect();
    assert_eq!(want, got);
    // Wrong network size, wrong env, not a checkpoint: clear errors naming the file.
    let mut other =
        make("macflow", env.spec(), DeviceKind::Flex, 0, Some(&serde_json::json!({"hidden": [8]}))).unwrap();
    let e = format!("{:#}", other.load(&p).unwrap_err());
    assert!(e.contains("ckpt.safetensors"), "{e}");
    let cheetah = make_env("halfcheetah-6x1", &EnvOptions::default()).unwrap();
    let mut wrong_env =
        make("macflow", cheetah.spec(), DeviceKind::Flex, 0, Some(&serde_json::json!({"hidden": [16, 16]})))
            .unwrap();
    let e = format!("{:#}", wrong_env.load(&p).unwrap_err());
    assert!(e.contains("trained on env 'hopper-3x1'"), "{e}");
    std::fs::write(&p, b"nope").unwrap();
    assert!(format!("{:#}", fresh.load(&p).unwrap_err()).contains("not a valid safetensors checkpoint"));
}

/// A learner restarted from a checkpoint with its optimizer state takes exactly the step the
/// uninterrupted one takes, for every algorithm; without the optimizer state (Adam moments
/// at zero) it does not.
#[test]
fn resuming_with_the_optimizer_state_continues_the_same_optimization() {
    use macflow::algo::checkpoint::{load_optimizers, save_optimizers};
    let ds = hopper_data(2);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let over = serde_json::json!({"hidden": [16, 16]});
    for name in ["macflow", "bc", "flow-bc", "diffusion-bc", "matd3bc", "ma-fql"] {
        let mut algo = make(name, env.spec(), DeviceKind::Flex, 0, Some(&over)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..3 {
            algo.update(&sampler.sample(8, &mut rng), &mut rng).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        let (ckpt, optim) = (dir.path().join("c.safetensors"), dir.path().join("o.safetensors"));
        algo.save(&ckpt).unwrap();
        save_optimizers(&algo.optimizers(), 3, &optim).unwrap();
        let batch = sampler.sample(8, &mut rng);
        let step = |a: &mut Box<dyn Algorithm>| {
            a.update(&batch, &mut ChaCha8Rng::seed_from_u64(2)).unwrap();
            let p = dir.path().join("after.safetensors");
            a.save(&p).unwrap();
            let bytes = std::fs::read(&p).unwrap();
            let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            let mut names: Vec<String> = st.names().into_iter().map(String::from).collect();
            names.sort();
            names.iter().flat_map(|n| st.tensor(n).unwrap().data().to_vec()).collect::<Vec<u8>>()
        };
        let want = step(&mut algo);
        let mut resumed = make(name, env.spec(), DeviceKind::Flex, 5, Some(&over)).unwrap();
        resumed.load(&ckpt).unwrap();
        resumed.resume_at(3);
        assert!(!load_optimizers(&mut resumed.optimizers_mut(), 4, &optim).unwrap(), "{name}: wrong tag");
        assert!(load_optimizers(&mut resumed.optimizers_mut(), 3, &optim).unwrap(), "{name}");
        assert!(step(&mut resumed) == want, "{name}: the resumed step differs");
        let mut cold = make(name, env.spec(), DeviceKind::Flex, 5, Some(&over)).unwrap();
        cold.load(&ckpt).unwrap();
        cold.resume_at(3);
        assert!(step(&mut cold) != want, "{name}: without moments the step should differ");
    }
}

#[test]
fn both_devices_train_and_agree_at_initialization() {
    let ds = hopper_data(1);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let obs: Vec<f32> = vec![0.1; 8];
    let mut acts = Vec::new();
    for device in [DeviceKind::Flex, DeviceKind::Ndarray] {
        let mut algo = MacFlow::new(env.spec(), small(), device, 7).unwrap();
        acts.push(algo.act(0, &obs, &[0.5], None).unwrap());
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let m = algo.update(&sampler.sample(8, &mut rng), &mut rng).unwrap();
        assert!(m["critic_loss"].is_finite(), "{device}");
    }
    match (&acts[0], &acts[1]) {
        (macflow::env::Action::Continuous(a), macflow::env::Action::Continuous(b)) => {
            assert!((a[0] - b[0]).abs() < 1e-5)
        }
        _ => panic!("continuous actions expected"),
    }
}

/// Each ablation switch changes what it names and nothing else, read off the networks'
/// outputs and one update's metrics: an IGM critic's ∂Q_tot/∂a_i ignores the other agents'
/// actions and a centralized one's does not; per-agent flows ignore the other agents'
/// observations and the joint flow does not; without distillation the joint flow acts, so
/// an agent's action depends on the others' observations; without the Q term the one-step
/// policies' step does not depend on which critic the actor sees; the TD actions' source
/// changes the critic's loss alone.
#[test]
fn each_ablation_switch_changes_what_it_names_and_nothing_else() {
    let ds = hopper_data(1);
    let sampler = DatasetSampler::new(&ds).unwrap();
    let env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let spec = env.spec();
    let build = |cfg: MacFlowConfig| MacFlow::new(spec, cfg, DeviceKind::Flex, 0).unwrap();
    let (b, n, o, a) = (4, spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let obs: Vec<f32> = normal(&mut rng, b * n * o);
    let z: Vec<f32> = normal(&mut rng, b * n * a);
    let actions: Vec<f32> = normal(&mut rng, b * n * a).iter().map(|x| x.clamp(-1.0, 1.0)).collect();
    // Agent 1's action and observation, changed in every row.
    let mut other_actions = actions.clone();
    let mut other_obs = obs.clone();
    for r in 0..b {
        other_actions[(r * n + 1) * a] = -other_actions[(r * n + 1) * a];
        for j in 0..o {
            other_obs[(r * n + 1) * o + j] += 1.0;
        }
    }
    let agent0 = |v: &[f32], w: usize| -> Vec<f32> {
        (0..b).flat_map(|r| v[r * n * w..r * n * w + w].to_vec()).collect()
    };
    let max_diff = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);

    // The critic: ∂Q_tot/∂a_0 with agent 1's action changed.
    for (critic, coupled) in [(CriticKind::Igm, false), (CriticKind::Centralized, true)] {
        let algo = build(MacFlowConfig { critic, ..small() });
        let (_, g) = algo.q_tot_action_grad(&obs, &actions, b).unwrap();
        let (_, g_other) = algo.q_tot_action_grad(&obs, &other_actions, b).unwrap();
        let d = max_diff(&agent0(&g, a), &agent0(&g_other, a));
        assert_eq!(d > 1e-6, coupled, "{critic:?}: ∂Q_tot/∂a_0 moved by {d} when a_1 changed");
    }
    // The flow: agent 0's flow sample (same z) with agent 1's observation changed.
    for (flow, coupled) in [(FlowKind::Joint, true), (FlowKind::Individual, false)] {
        let algo = build(MacFlowConfig { flow, ..small() });
        let (x, _) = algo.joint_and_factorized(&obs, &z, b).unwrap();
        let (x_other, _) = algo.joint_and_factorized(&other_obs, &z, b).unwrap();
        let d = max_diff(&agent0(&x, a), &agent0(&x_other, a));
        assert_eq!(d > 1e-6, coupled, "{flow:?} flow: agent 0's sample moved by {d} when o_1 changed");
    }
    // Distillation: who acts. Agent 0's action from the same random stream, with agent 1's
    // observation changed.
    let row = |v: &[f32], r: usize| -> Vec<Vec<f64>> {
        (0..n).map(|i| v[(r * n + i) * o..(r * n + i + 1) * o].iter().map(|&x| x as f64).collect()).collect()
    };
    for (distill, coupled) in [(true, false), (false, true)] {
        let algo = build(MacFlowConfig { distill, ..small() });
        let act = |v: &[f32]| {
            let acts =
                algo.act_all(&row(v, 0), &[None, None, None], &mut ChaCha8Rng::seed_from_u64(9)).unwrap();
            match &acts[0] {
                macflow::env::Action::Continuous(x) => x[0],
                _ => panic!("continuous actions expected"),
            }
        };
        // The joint flow's actions can sit on the box's edge at initialization, so only the
        // one-step policies' independence is read off the actions; the joint flow's coupling
        // is the flow check above.
        let d = (act(&obs) - act(&other_obs)).abs();
        if !coupled {
            assert_eq!(d, 0.0, "distill = {distill}: agent 0's action moved by {d} when o_1 changed");
        }
        assert_eq!(algo.deployed_weights().is_ok(), distill, "distill = {distill}: per-agent deployment");
        let own: Vec<f32> = obs[..o].to_vec();
        assert_eq!(algo.act(0, &own, &z[..a], None).is_ok(), distill, "distill = {distill}: acting alone");
    }
    // One update of each pair of configs on the same batch and random stream.
    let batch = sampler.sample(8, &mut rng);
    let update = |cfg: MacFlowConfig| {
        let mut algo = build(cfg);
        let m = algo.update(&batch, &mut rng.clone()).unwrap();
        (m, algo.deployed_weights().unwrap().flat)
    };
    // The Q term is the actor's only channel to the critic: without it, the one-step
    // policies' step is the same whichever critic (before or after its step) they see.
    for (q_max, coupled) in [(true, true), (false, false)] {
        let (_, in_order) = update(MacFlowConfig { q_max, ..small() });
        let (_, snapshot) = update(MacFlowConfig { q_max, actor_q: ActorQ::Snapshot, ..small() });
        assert_eq!(in_order != snapshot, coupled, "q_max = {q_max}: the actor's step and the critic");
    }
    // The TD actions' source changes the critic's loss; in the snapshot order flow BC, the
    // distillation and the actor's Q term do not see it.
    let snap = || MacFlowConfig { actor_q: ActorQ::Snapshot, ..small() };
    let (flow_td, _) = update(snap());
    let (one_step_td, _) = update(MacFlowConfig { td_actions: TdActions::OneStep, ..snap() });
    assert_ne!(flow_td["critic_loss"], one_step_td["critic_loss"]);
    for k in ["flow_loss", "distill_loss", "q_policy"] {
        assert_eq!(flow_td[k], one_step_td[k], "{k} changed with the TD actions");
    }
    // The critic's form never reaches flow BC or the distillation target.
    let (central, _) = update(MacFlowConfig { critic: CriticKind::Centralized, ..snap() });
    assert_ne!(flow_td["critic_loss"], central["critic_loss"]);
    assert_eq!(flow_td["flow_loss"], central["flow_loss"]);
    assert_eq!(flow_td["distill_loss"], central["distill_loss"]);

    let mut algo = MacFlow::new(
        env.spec(),
        MacFlowConfig { td_actions: TdActions::OneStep, ..small() },
        DeviceKind::Flex,
        0,
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    assert!(algo.update(&sampler.sample(8, &mut rng), &mut rng).unwrap()["critic_loss"].is_finite());
    assert!(
        make("macflow-nope", env.spec(), DeviceKind::Flex, 0, None)
            .err()
            .unwrap()
            .to_string()
            .contains("unknown algorithm")
    );
    let e = make("macflow", env.spec(), DeviceKind::Flex, 0, Some(&serde_json::json!({"alpah": 1.0})))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("unknown field `alpah`"), "{e}");
}

/// Discrete MAC-Flow deploys only legal actions, by argmax and by sampling, whatever the
/// mask and the noise. (That it learns the rewarded joint action of a discrete game is
/// `pure_coordination_outcome_at_small_size`: the matrix games are discrete.)
#[test]
fn discrete_macflow_deploys_only_legal_actions() {
    let mut env = make_env("mpe-spread-discrete", &EnvOptions::default()).unwrap();
    let ds = collect(env.as_mut(), &mut RandomPolicy, 2, 0, 1, |_, _| {}).unwrap();
    let sampler = DatasetSampler::new(&ds).unwrap();
    let spec = env.spec().clone();
    let (n, k) = (spec.n_agents(), spec.max_action_width());
    for temperature in [0.0, 1.0] {
        let mut algo =
            MacFlow::new(&spec, MacFlowConfig { temperature, ..small() }, DeviceKind::Flex, 0).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for _ in 0..3 {
            let m = algo.update(&sampler.sample(16, &mut rng), &mut rng).unwrap();
            assert!(m["distill_loss"].is_finite() && m["distill_loss"] > 0.0);
        }
        let obs = env.observations();
        for trial in 0..40 {
            // A random non-empty legal set per agent.
            let masks: Vec<Vec<bool>> = (0..n)
                .map(|i| {
                    let mut m: Vec<bool> = (0..k).map(|j| (trial * 7 + i * 3 + j * 5) % 3 != 0).collect();
                    m[(trial + i) % k] = true;
                    m
                })
                .collect();
            let legal: Vec<Option<Vec<bool>>> = masks.iter().cloned().map(Some).collect();
            let acts = algo.act_all(&obs, &legal, &mut rng).unwrap();
            for (i, act) in acts.iter().enumerate() {
                let macflow::env::Action::Discrete(x) = act else { panic!("discrete actions expected") };
                assert!(
                    masks[i][*x],
                    "T = {temperature}: agent {i} took illegal action {x} of {:?}",
                    masks[i]
                );
                let noise = normal(&mut rng, k);
                let obs_i: Vec<f32> = obs[i].iter().map(|&v| v as f32).collect();
                let one = algo.act(i, &obs_i, &noise, Some(&masks[i])).unwrap();
                let macflow::env::Action::Discrete(y) = one else { panic!("discrete actions expected") };
                assert!(masks[i][y], "agent {i}: act took illegal action {y} of {:?}", masks[i]);
            }
        }
    }
}

#[test]
fn pure_coordination_outcome_at_small_size() {
    pure_coordination_outcome(macflow::nn::Matmul::F32);
}

/// The same outcome with the Dense layers in bf16 on the CPU's bf16 engine (f32 on a CPU without one).
#[test]
fn pure_coordination_outcome_in_bf16() {
    pure_coordination_outcome(macflow::nn::Matmul::Bf16);
}

fn pure_coordination_outcome(matmul: macflow::nn::Matmul) {
    let opts = macflow::experiment::ExperimentOptions {
        steps: 800,
        hidden: vec![64, 64],
        dataset_episodes: 2000,
        samples: 2000,
        matmul,
        ..Default::default()
    };
    let r = macflow::experiment::pure_coordination::run(&opts).unwrap();
    // The joint flow reproduces the dataset's frequencies ...
    for a in 0..2 {
        for b in 0..2 {
            assert!(
                (r.joint_flow[a][b] - r.dataset[a][b]).abs() < 0.1,
                "joint flow {:?} vs dataset {:?}",
                r.joint_flow,
                r.dataset
            );
        }
    }
    // ... MAC-Flow's factorized policies put the largest share on (1, 1) ...
    let best = r.macflow.iter().flatten().cloned().fold(0.0, f64::max);
    assert_eq!(r.macflow[1][1], best, "macflow table {:?}", r.macflow);
    assert!(r.macflow[1][1] > r.no_igm[1][1] + 0.02, "macflow {:?} vs no-IGM {:?}", r.macflow, r.no_igm);
    // ... and without IGM guidance they come out near the uniform product.
    for p in r.no_igm.iter().flatten() {
        assert!((p - 0.25).abs() < 0.12, "no-IGM table {:?}", r.no_igm);
    }
    assert!(r.returns.macflow > r.returns.joint_flow);
}

#[test]
fn lean_deployment_path_matches_act() {
    let env = make_env("halfcheetah-6x1", &EnvOptions::default()).unwrap();
    for sharing in ["shared", "per_agent"] {
        let cfg = serde_json::json!({"hidden": [64, 64], "sharing": sharing});
        let concrete = MacFlow::new(
            env.spec(),
            macflow::algo::merge_config(MacFlowConfig::default(), &cfg).unwrap(),
            DeviceKind::Flex,
            3,
        )
        .unwrap();
        for agent in [0, 2, 5] {
            let o = env.spec().agents[agent].obs_dim;
            let obs: Vec<f32> = (0..o).map(|j| (j as f32 * 0.7 + agent as f32).sin()).collect();
            let noise = [-0.4f32];
            let burn = match concrete.act(agent, &obs, &noise, None).unwrap() {
                macflow::env::Action::Continuous(v) => v[0],
                _ => unreachable!(),
            };
            let mut lean = concrete.deployed_policy(agent).unwrap();
            let out = lean.forward(&obs, &noise).unwrap()[0].clamp(-1.0, 1.0) as f64;
            assert!(
                (burn - out).abs() < 1e-5 * (1.0 + burn.abs()),
                "{sharing} agent {agent}: burn {burn} lean {out}"
            );
        }
    }
}

#[test]
fn benchmarks_report_every_phase_and_deployed_actor() {
    let b = macflow::bench::bench_train("hopper-3x1", &[16], 8, 2, 1).unwrap();
    assert!(macflow::nn::fused::enabled(), "the benchmark leaves the fused ops on");
    // bf16 figures exactly where the CPU runs bf16 products in hardware, and the speed-up is
    // their ratio.
    assert_eq!(b.ms_per_update_bf16.is_some(), macflow::nn::bf16_matmul::available());
    if let Some(bf16) = b.ms_per_update_bf16 {
        assert!((b.bf16_speedup.unwrap() - b.ms_per_update_f32 / bf16).abs() < 1e-9);
    }
    // Every phase of Algorithm 1's update is accounted for.
    let phases: Vec<&str> = b.phases_ms_f32.keys().map(String::as_str).collect();
    assert_eq!(
        phases,
        [
            "actor_step",
            "critic_adam",
            "critic_heads",
            "distill_flow_rollout",
            "flow_bc",
            "polyak",
            "td_next_actions",
            "td_target_critics"
        ]
    );
    // Cores busy per phase: the process's CPU time over the phase's wall time.
    assert_eq!(b.phases_cores_busy.keys().collect::<Vec<_>>(), b.phases_ms_f32.keys().collect::<Vec<_>>());
    assert!(b.phases_cores_busy.values().all(|&c| c.is_finite() && c >= 0.0), "{:?}", b.phases_cores_busy);
    let i = macflow::bench::bench_inference("hopper-3x1", &[16], 5).unwrap();
    assert_eq!(i.baselines.keys().collect::<Vec<_>>(), ["icq", "macql", "matd3bc", "omar", "omiga"]);
    assert!(i.baselines.values().all(|p| p.p50_us <= p.p99_us), "{:?}", i.baselines);
    // No speed comparison here: tests do not depend on timing (the figures are the
    // benchmark's, in the README).
}

#[test]
fn xor_joint_flow_keeps_both_modes_and_factorized_policies_collapse() {
    xor_outcome(macflow::nn::Matmul::F32);
}

/// The same outcome with the Dense layers in bf16 on the CPU's bf16 engine (f32 on a CPU without one).
#[test]
fn xor_outcome_in_bf16() {
    xor_outcome(macflow::nn::Matmul::Bf16);
}

fn xor_outcome(matmul: macflow::nn::Matmul) {
    let opts = macflow::experiment::ExperimentOptions {
        steps: 1500,
        hidden: vec![64, 64],
        dataset_episodes: 2000,
        samples: 2000,
        matmul,
        ..Default::default()
    };
    let r = macflow::experiment::xor::run(&opts).unwrap();
    assert!(r.dataset.mode_neg_pos > 0.45 && r.dataset.mode_pos_neg > 0.45, "{:?}", r.dataset);
    // The joint flow keeps both anti-aligned modes ...
    assert!(
        r.joint_flow.mode_neg_pos > 0.3 && r.joint_flow.mode_pos_neg > 0.3,
        "joint flow {:?}",
        r.joint_flow
    );
    // ... the factorized policies cannot: most of their joint mass leaves the modes and
    // their actions move toward the centre.
    let joint = r.joint_flow.mode_neg_pos + r.joint_flow.mode_pos_neg;
    let factorized = r.macflow.mode_neg_pos + r.macflow.mode_pos_neg;
    assert!(factorized < 0.5 * joint, "factorized {:?} vs joint {:?}", r.macflow, r.joint_flow);
    assert!(
        r.macflow.mean_abs_action < r.joint_flow.mean_abs_action - 0.05,
        "{:?} vs {:?}",
        r.macflow,
        r.joint_flow
    );
}

#[test]
fn bc_fits_the_unit_gaussian_optimum_and_round_trips() {
    // XOR data: a constant observation, each agent's action ±1 (two modes). The unit-variance
    // Gaussian's NLL is minimised by the per-agent mean, where the loss per row is
    // ½ Σ_i Var(a_i), both computable from the dataset by hand.
    let mut env = make_env("xor", &EnvOptions::default()).unwrap();
    let mut modes = macflow::env::registry::behaviour_policy("xor", "modes").unwrap();
    let ds = collect(env.as_mut(), modes.as_mut(), 2000, 0, 1, |_, _| {}).unwrap();
    let sampler = DatasetSampler::new(&ds).unwrap();
    let (mut mean, mut var) = ([0.0f64; 2], 0.0f64);
    for (i, m) in mean.iter_mut().enumerate() {
        let xs: Vec<f64> = (0..2000).map(|t| ds.actions[t * 2 + i] as f64).collect();
        *m = xs.iter().sum::<f64>() / 2000.0;
        var += xs.iter().map(|x| (x - *m).powi(2)).sum::<f64>() / 2000.0;
    }
    let optimum = 0.5 * var;
    let cfg = serde_json::json!({"hidden": [32, 32], "adam": {"lr": 1e-3}});
    let mut bc = make("bc", env.spec(), DeviceKind::Flex, 0, Some(&cfg)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let losses: Vec<f64> =
        (0..300).map(|_| bc.update(&sampler.sample(256, &mut rng), &mut rng).unwrap()["bc_loss"]).collect();
    let late = losses[280..].iter().sum::<f64>() / 20.0;
    assert!((late - optimum).abs() < 0.05 * optimum, "BC loss {late:.4} vs optimum {optimum:.4}");
    let obs = env.reset(1);
    let none = vec![None; 2];
    let mut r = ChaCha8Rng::seed_from_u64(0);
    for (i, a) in bc.act_all(&obs, &none, &mut r).unwrap().iter().enumerate() {
        let macflow::env::Action::Continuous(v) = a else { panic!("continuous") };
        assert!((v[0] - mean[i]).abs() < 0.1, "agent {i}: BC acts {} vs data mean {}", v[0], mean[i]);
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bc.safetensors");
    bc.save(&p).unwrap();
    let mut back = make("bc", env.spec(), DeviceKind::Flex, 5, Some(&cfg)).unwrap();
    back.load(&p).unwrap();
    assert_eq!(bc.act_all(&obs, &none, &mut r).unwrap(), back.act_all(&obs, &none, &mut r).unwrap());
}
