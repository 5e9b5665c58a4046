//! The dataset format: round trips, provenance, and one clear error per kind of bad file.
use macflow::data::{Dataset, collect::collect};
use macflow::env::{EnvOptions, RandomPolicy, make_env};
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::path::Path;

fn small(env_id: &str, episodes: usize, seed: u64) -> Dataset {
    let mut env = make_env(env_id, &EnvOptions::default()).unwrap();
    collect(env.as_mut(), &mut RandomPolicy, episodes, seed, 1, |_, _| {}).unwrap()
}

fn err(path: &Path) -> String {
    format!("{:#}", Dataset::load(path).unwrap_err())
}

/// Re-serializes `ds` with `edit` applied to its metadata JSON and tensors, bypassing
/// the writer's own validation, to produce the bad files the loader must reject.
fn write_raw(
    path: &Path,
    ds: &Dataset,
    edit_meta: impl Fn(&mut serde_json::Value),
    edit_tensors: impl Fn(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>),
) {
    let d = ds.dims();
    let f = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let mut tensors = vec![
        ("observations".to_string(), Dtype::F32, vec![d.t, d.n, d.o], f(&ds.observations)),
        ("actions".to_string(), Dtype::F32, vec![d.t, d.n, d.a], f(&ds.actions)),
        ("rewards".to_string(), Dtype::F32, vec![d.t, d.n], f(&ds.rewards)),
        ("terminals".to_string(), Dtype::U8, vec![d.t], ds.terminals.clone()),
        ("truncations".to_string(), Dtype::U8, vec![d.t], ds.truncations.clone()),
        ("states".to_string(), Dtype::F32, vec![d.t, d.s], f(&ds.states)),
    ];
    edit_tensors(&mut tensors);
    let mut meta = serde_json::to_value(&ds.meta).unwrap();
    edit_meta(&mut meta);
    let views: Vec<_> = tensors
        .iter()
        .map(|(n, dt, s, b)| (n.clone(), TensorView::new(*dt, s.clone(), b).unwrap()))
        .collect();
    let header = HashMap::from([("macflow".to_string(), meta.to_string())]);
    std::fs::write(path, safetensors::serialize(views, Some(header)).unwrap()).unwrap();
}

#[test]
fn round_trip_keeps_everything_and_provenance() {
    let dir = tempfile::tempdir().unwrap();
    let ds = small("hopper-3x1", 3, 5);
    let p = dir.path().join("d.safetensors");
    ds.save(&p).unwrap();
    let back = Dataset::load(&p).unwrap();
    assert_eq!(back, ds);
    assert_eq!(back.meta.env_id, "hopper-3x1");
    assert_eq!(back.meta.episodes, 3);
    assert_eq!(back.meta.seed, 5);
    assert!(back.meta.behaviour_policy.starts_with("random"));
    assert!(back.meta.created_by.starts_with("macflow "));
    // Hopper obs are [8, 9, 8]: agents 0 and 2 are zero-padded to 9.
    assert_eq!(back.meta.obs_dims, vec![8, 9, 8]);
    assert_eq!(back.dims().o, 9);
    let returns = back.episode_returns();
    assert_eq!(returns.len(), 3);
    let mean = returns.iter().sum::<f64>() / 3.0;
    assert!((mean - back.meta.mean_return).abs() < 1e-4 * (1.0 + mean.abs()));
}

#[test]
fn the_data_digest_covers_the_transitions_and_not_the_provenance() {
    let dir = tempfile::tempdir().unwrap();
    let ds = small("mpe-spread", 2, 1);
    let (a, b, c) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
        dir.path().join("c.safetensors"),
    );
    ds.save(&a).unwrap();
    let mut other_provenance = ds.clone();
    other_provenance.meta.behaviour_policy = "online rollouts of macflow run 0123456789abcdef (matd3)".into();
    other_provenance.save(&b).unwrap();
    let mut other_reward = ds.clone();
    other_reward.rewards[7] += 1e-6;
    other_reward.save(&c).unwrap();
    let file = |p: &Path| macflow::datasets::sha256_file(p).unwrap();
    let data = |p: &Path| Dataset::data_sha256(p).unwrap();
    assert_ne!(file(&a), file(&b), "the metadata is part of the file");
    assert_eq!(data(&a), data(&b), "the same transitions under other provenance");
    assert_ne!(data(&a), data(&c), "one reward changed");
    assert_eq!(data(&a).len(), 64);
    // A reshaped tensor with the same bytes is other data.
    let d = dir.path().join("d.safetensors");
    let dims = ds.dims();
    write_raw(&d, &ds, |_| {}, |_| {});
    let e = dir.path().join("e.safetensors");
    write_raw(&e, &ds, |_| {}, |t| t[2].2 = vec![dims.n, dims.t]);
    assert_eq!(data(&d), data(&a), "the digest does not depend on the writer's layout");
    assert_ne!(data(&e), data(&d));
}

#[test]
fn collection_is_reproducible_from_the_seed() {
    assert_eq!(small("halfcheetah-6x1", 1, 3), small("halfcheetah-6x1", 1, 3));
    assert_ne!(small("halfcheetah-6x1", 1, 3).observations, small("halfcheetah-6x1", 1, 4).observations);
}

#[test]
fn next_observation_alignment() {
    let ds = small("hopper-3x1", 2, 1);
    let d = ds.dims();
    // Hopper terminates early under random actions: each episode ends with a terminal row.
    let ends: Vec<usize> = (0..d.t).filter(|&t| ds.terminals[t] == 1 || ds.truncations[t] == 1).collect();
    assert_eq!(ends.len(), 2);
    assert_eq!(*ends.last().unwrap(), d.t - 1);
    for t in 0..d.t {
        assert_eq!(ds.has_next(t), !ends.contains(&t));
    }
    // Replaying the first episode's actions from its first state reproduces row t+1's observation.
    let mut env = macflow::env::mamujoco::MaMuJoCo::new("hopper-3x1", 1).unwrap();
    use macflow::env::MultiAgentEnv;
    let mut seeds = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
    let obs0 = env.reset(rand::Rng::random(&mut seeds));
    for (i, o) in obs0.iter().enumerate() {
        for (j, x) in o.iter().enumerate() {
            assert_eq!(ds.observations[i * d.o + j], *x as f32);
        }
    }
    let act: Vec<_> =
        (0..d.n).map(|i| macflow::env::Action::Continuous(vec![ds.actions[i * d.a] as f64])).collect();
    let s = env.step(&act).unwrap();
    for (i, o) in s.obs.iter().enumerate() {
        for (j, x) in o.iter().enumerate() {
            // f32 actions are what the dataset stores, so the next row matches to f32 rounding.
            assert!((ds.observations[(d.n + i) * d.o + j] - *x as f32).abs() < 1e-5);
        }
    }
}

#[test]
fn truncated_file_is_rejected_with_the_file_name() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cut.safetensors");
    small("hopper-3x1", 1, 0).save(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 10]).unwrap();
    let e = err(&p);
    assert!(e.contains("cut.safetensors") && e.contains("not a valid safetensors file"), "{e}");
    std::fs::write(&p, b"garbage").unwrap();
    assert!(err(&p).contains("not a valid safetensors file"));
}

#[test]
fn wrong_version_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("v2.safetensors");
    write_raw(&p, &small("hopper-3x1", 1, 0), |m| m["format_version"] = 2.into(), |_| {});
    let e = err(&p);
    assert!(e.contains("metadata.format_version is 2; this macflow reads version 1"), "{e}");
}

#[test]
fn missing_metadata_field_and_unknown_field_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.safetensors");
    let ds = small("hopper-3x1", 1, 0);
    write_raw(&p, &ds, |m| drop(m.as_object_mut().unwrap().remove("seed")), |_| {});
    assert!(err(&p).contains("missing field `seed`"), "{}", err(&p));
    write_raw(&p, &ds, |m| m["sede"] = 1.into(), |_| {});
    assert!(err(&p).contains("unknown field `sede`"), "{}", err(&p));
}

#[test]
fn shape_mismatch_names_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.safetensors");
    let ds = small("hopper-3x1", 1, 0);
    write_raw(&p, &ds, |m| m["state_dim"] = 12.into(), |_| {});
    let e = err(&p);
    assert!(
        e.contains("tensor 'states' has shape") && e.contains("expected [") && e.contains(", 12]"),
        "{e}"
    );
    write_raw(&p, &ds, |_| {}, |t| t.retain(|x| x.0 != "rewards"));
    assert!(err(&p).contains("tensor 'rewards' is missing"));
    write_raw(&p, &ds, |_| {}, |t| t[3].1 = Dtype::I8);
    assert!(err(&p).contains("tensor 'terminals' has dtype I8"), "{}", err(&p));
}

#[test]
fn non_finite_values_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("nan.safetensors");
    let ds = small("hopper-3x1", 1, 0);
    write_raw(&p, &ds, |_| {}, |t| t[2].3[4..8].copy_from_slice(&f32::NAN.to_le_bytes()));
    let e = err(&p);
    assert!(e.contains("tensor 'rewards' has a non-finite value NaN at flat index 1"), "{e}");
    let mut bad = ds.clone();
    bad.observations[0] = f32::INFINITY;
    let e = format!("{:#}", bad.save(&p).unwrap_err());
    assert!(e.contains("refusing to write") && e.contains("'observations'"), "{e}");
}

#[test]
fn dataset_for_another_env_or_agent_count_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("hop.safetensors");
    small("hopper-3x1", 1, 0).save(&p).unwrap();
    let cheetah = make_env("halfcheetah-6x1", &EnvOptions::default()).unwrap();
    let e = format!("{:#}", Dataset::load_for(&p, cheetah.spec()).unwrap_err());
    assert!(e.contains("hop.safetensors") && e.contains("env_id is 'hopper-3x1'"), "{e}");
    // Same id, but the file claims a different agent count than its tensors hold.
    write_raw(
        &p,
        &small("hopper-3x1", 1, 0),
        |m| {
            m["obs_dims"] = serde_json::json!([8, 9]);
        },
        |_| {},
    );
    let e = err(&p);
    assert!(e.contains("tensor 'observations' has shape"), "{e}");
}

#[test]
fn failed_save_leaves_the_old_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("keep.safetensors");
    let ds = small("hopper-3x1", 1, 0);
    ds.save(&p).unwrap();
    let before = std::fs::read(&p).unwrap();
    let mut bad = ds.clone();
    bad.rewards[0] = f32::NAN;
    assert!(bad.save(&p).is_err());
    assert_eq!(std::fs::read(&p).unwrap(), before);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

/// Steps a random policy `steps` times into `rec`, resetting at episode ends.
fn record_steps(
    env: &mut dyn macflow::env::MultiAgentEnv,
    rec: &mut macflow::data::collect::Recorder,
    steps: usize,
    seed: u64,
) {
    use macflow::env::BehaviourPolicy;
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let spec = env.spec().clone();
    let mut obs = env.reset(seed);
    for _ in 0..steps {
        let legal: Vec<Option<Vec<bool>>> = (0..spec.n_agents()).map(|i| env.legal_actions(i)).collect();
        let state = env.state();
        let joint = RandomPolicy.act(&*env, &mut rng);
        let step = env.step(&joint).unwrap();
        let next_legal: Vec<Option<Vec<bool>>> = (0..spec.n_agents()).map(|i| env.legal_actions(i)).collect();
        rec.push(&obs, &state, &legal, &joint, &step, &next_legal).unwrap();
        obs = if step.terminated || step.truncated { env.reset(seed + 1) } else { step.obs };
    }
}

#[test]
fn the_journal_gives_back_every_whole_row_after_a_crash() {
    use macflow::data::collect::Recorder;
    use std::io::Write;
    for id in ["hopper-3x1", "mpe-spread-discrete"] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rollouts.journal");
        let mut env = make_env(id, &EnvOptions::default()).unwrap();
        let spec = env.spec().clone();
        // What a process records before it is killed: 7 steps, nothing finished.
        let mut first = Recorder::journaled(&spec, &path).unwrap();
        record_steps(env.as_mut(), &mut first, 7, 1);
        let expected = {
            let mut plain = Recorder::new(&spec);
            record_steps(env.as_mut(), &mut plain, 7, 1);
            plain.finish("p".into(), 0, 1).unwrap()
        };
        drop(first);
        // The kill tore the next row: half of it reached the file.
        let row = std::fs::metadata(&path).unwrap().len() / 7;
        std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap()
            .write_all(&vec![7u8; row as usize / 2])
            .unwrap();

        let mut resumed = Recorder::journaled(&spec, &path).unwrap();
        assert_eq!(resumed.len(), 7, "{id}: every whole row, not the torn one");
        record_steps(env.as_mut(), &mut resumed, 3, 2);
        let ds = resumed.finish("p".into(), 0, 1).unwrap();
        assert_eq!(ds.meta.transitions, 10);
        let (o, t) = (expected.observations.len(), expected.terminals.len());
        assert_eq!(ds.observations[..o], expected.observations[..], "{id}");
        assert_eq!(ds.actions[..expected.actions.len()], expected.actions[..], "{id}");
        assert_eq!(ds.rewards[..expected.rewards.len()], expected.rewards[..], "{id}");
        assert_eq!(ds.states[..expected.states.len()], expected.states[..], "{id}");
        assert_eq!(
            ds.legal_actions.as_ref().map(|l| l[..expected.legal_actions.as_ref().unwrap().len()].to_vec()),
            expected.legal_actions,
            "{id}"
        );
        // The episode the crash cut off ends truncated at row 7, in the file too.
        assert_eq!(ds.truncations[t - 1], 1, "{id}");
        assert_eq!(ds.terminals[..t], expected.terminals[..], "{id}");
        let again = Recorder::journaled(&spec, &path).unwrap();
        assert_eq!(again.len(), 10);
        let cut = again.finish("p".into(), 0, 1).unwrap();
        assert_eq!(cut.truncations[t - 1], 1, "{id}: the cut was written to the journal");
    }
}
