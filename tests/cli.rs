//! The `macflow` executable end to end: what a user types, what they get back.
use std::process::Command;

fn macflow(args: &[&str], cwd: &std::path::Path) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_macflow")).args(args).current_dir(cwd).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn collect_then_info() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, out, err) = macflow(
        &["collect", "--env", "hopper-3x1", "--episodes", "2", "--seed", "4", "--out", "d.safetensors"],
        dir.path(),
    );
    assert!(ok, "{err}");
    assert!(out.contains("episodes          2") && out.contains("return            mean"), "{out}");
    let (ok, info, _) = macflow(&["dataset", "info", "d.safetensors"], dir.path());
    assert!(ok);
    assert!(info.contains("hopper-3x1") && info.contains("seed              4"), "{info}");
}

#[test]
fn collect_refuses_to_overwrite_and_bad_env_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("d.safetensors"), b"precious").unwrap();
    let (ok, _, err) = macflow(&["collect", "--env", "hopper-3x1", "--out", "d.safetensors"], dir.path());
    assert!(!ok && err.contains("d.safetensors already exists; pass --force"), "{err}");
    assert_eq!(std::fs::read(dir.path().join("d.safetensors")).unwrap(), b"precious");
    let (ok, _, err) = macflow(&["collect", "--env", "hopper-9x9", "--out", "x.safetensors"], dir.path());
    assert!(!ok && err.contains("unknown Hopper partition '9x9'"), "{err}");
    let (ok, _, err) = macflow(
        &["collect", "--env", "hopper-3x1", "--policy", "expert", "--out", "x.safetensors"],
        dir.path(),
    );
    assert!(!ok && err.contains("unknown behaviour policy 'expert' for env 'hopper-3x1'"), "{err}");
    assert!(!dir.path().join("x.safetensors").exists());
}

#[test]
fn replay_prints_the_reference_trajectory() {
    let dir = tempfile::tempdir().unwrap();
    let fixture: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/mamujoco_hopper-3x1.json"
        ))
        .unwrap(),
    )
    .unwrap();
    let ep = &fixture["episodes"][0];
    // Ask for more steps than the episode lasts: the replay stops at termination.
    let mut actions = ep["actions"].as_array().unwrap().clone();
    actions.extend(actions.clone());
    let input = serde_json::json!({"qpos": ep["qpos"], "qvel": ep["qvel"], "actions": actions});
    std::fs::write(dir.path().join("in.json"), input.to_string()).unwrap();
    let (ok, out, err) = macflow(&["env", "replay", "--env", "hopper-3x1", "--input", "in.json"], dir.path());
    assert!(ok, "{err}");
    let got: serde_json::Value = serde_json::from_str(&out).unwrap();
    let steps = got["steps"].as_array().unwrap();
    let want = ep["steps"].as_array().unwrap();
    assert_eq!(steps.len(), want.len());
    assert!(steps.last().unwrap()["terminated"].as_bool().unwrap());
    assert_eq!(steps[3]["rewards"], want[3]["rewards"]);
    assert_eq!(steps[3]["obs"], want[3]["obs"]);

    std::fs::write(dir.path().join("bad.json"), r#"{"qpos": [0, 1], "qvel": [], "actions": []}"#).unwrap();
    let (ok, _, err) = macflow(&["env", "replay", "--env", "hopper-3x1", "--input", "bad.json"], dir.path());
    assert!(
        !ok && err.contains("bad.json") && err.contains("qpos/qvel have lengths 2/0, expected 6/6"),
        "{err}"
    );
    std::fs::write(
        dir.path().join("nan.json"),
        r#"{"qpos": [0,1.25,0,0,0,0], "qvel": [0,0,0,0,0,0], "actions": [[[0.1],[0.2]]]}"#,
    )
    .unwrap();
    let (ok, _, err) = macflow(&["env", "replay", "--env", "hopper-3x1", "--input", "nan.json"], dir.path());
    assert!(!ok && err.contains("actions[0] has 2 agent actions, hopper-3x1 expects 3"), "{err}");
}

#[test]
fn bench_env_writes_its_report() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) =
        macflow(&["bench", "env", "--steps", "200", "--rounds", "1", "--report", "b.json"], dir.path());
    assert!(ok, "{err}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("b.json")).unwrap()).unwrap();
    let f = |k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k}: {}", r[k]));
    // The report's arguments and the env's own frame skip (Gymnasium's HalfCheetah: 5).
    assert_eq!(
        (r["env"].as_str(), r["steps_per_round"].as_u64(), r["rounds"].as_u64()),
        (Some("halfcheetah-6x1"), Some(200), Some(1))
    );
    assert_eq!(r["frame_skip"].as_u64(), Some(5));
    // Its derived figures follow from its measured ones.
    let raw = 1e6 / (f("mj_step_us") * 5.0);
    assert!(
        (f("raw_limit_steps_per_s") - raw).abs() <= 1e-6 * raw,
        "raw limit {} vs {raw}",
        f("raw_limit_steps_per_s")
    );
    let fraction = f("env_steps_per_s") / f("raw_limit_steps_per_s");
    assert!((f("fraction_of_raw") - fraction).abs() <= 1e-9 * fraction.max(1.0));
}

#[test]
fn bench_inference_reports_one_step_flow_bc_and_diffusion_bc() {
    let dir = tempfile::tempdir().unwrap();
    let args =
        ["bench", "inference", "--env", "hopper-3x1", "--hidden", "16", "--calls", "3", "--report", "i.json"];
    let (ok, _, err) = macflow(&args, dir.path());
    assert!(ok, "{err}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("i.json")).unwrap()).unwrap();
    let f = |k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k}: {}", r[k]));
    assert_eq!((r["flow_steps"].as_u64(), r["diffusion_steps"].as_u64()), (Some(10), Some(200)));
    assert_eq!(r["hidden"], serde_json::json!([16]));
    let ratio = f("ddpm200_us_p50") / f("one_step_us_p50");
    assert!((f("ddpm200_over_one_step") - ratio).abs() <= 1e-9 * ratio, "the ratio is of the two p50s");
    assert!(f("one_step_us_p50") <= f("one_step_us_p99"), "p50 above p99");
}

#[test]
fn replay_mpe_spread_from_a_world_state() {
    let dir = tempfile::tempdir().unwrap();
    let fixture: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/mpe_spread.json"))
            .unwrap(),
    )
    .unwrap();
    for ep in fixture["episodes"].as_array().unwrap() {
        let id = if ep["continuous"].as_bool().unwrap() { "mpe-spread" } else { "mpe-spread-discrete" };
        let mut input = ep["initial"].clone();
        input["actions"] = ep["actions"].clone();
        std::fs::write(dir.path().join("in.json"), input.to_string()).unwrap();
        let (ok, out, err) = macflow(&["env", "replay", "--env", id, "--input", "in.json"], dir.path());
        assert!(ok, "{err}");
        let got: serde_json::Value = serde_json::from_str(&out).unwrap();
        let steps = got["steps"].as_array().unwrap();
        assert_eq!(steps.len(), 25);
        assert!(steps[24]["truncated"].as_bool().unwrap());
        // Exact JSON float round trips make the replay bit-identical to mpe2's recording.
        assert_eq!(got["steps"], ep["steps"], "{id}");
    }
}

#[test]
fn train_eval_and_collect_with_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) =
        macflow(&["collect", "--env", "hopper-3x1", "--episodes", "3", "--out", "d.safetensors"], dir.path());
    assert!(ok, "{err}");
    let train = [
        "train",
        "--env",
        "hopper-3x1",
        "--dataset",
        "d.safetensors",
        "--steps",
        "20",
        "--eval-every",
        "10",
        "--eval-episodes",
        "1",
        "--log-every",
        "5",
        "--hidden",
        "16,16",
        "--out",
        "run",
    ];
    let (ok, out, err) = macflow(&train, dir.path());
    assert!(ok, "{err}");
    assert!(out.contains("macflow on hopper-3x1: 20 steps"), "{out}");
    for f in ["metrics.csv", "evals.csv", "learning_curve.png", "checkpoint.safetensors", "report.json"] {
        assert!(dir.path().join("run").join(f).is_file(), "{f} missing");
    }
    let metrics = std::fs::read_to_string(dir.path().join("run/metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 5, "{metrics}");
    assert!(metrics.starts_with("step,") && metrics.contains("w2_upper_bound"));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("run/report.json")).unwrap()).unwrap();
    assert_eq!(report["evals"].as_array().unwrap().len(), 2);
    // A second run into the same directory is refused and leaves the first intact.
    let before = std::fs::read(dir.path().join("run/report.json")).unwrap();
    let (ok, _, err) = macflow(&train, dir.path());
    assert!(!ok && err.contains("already holds a run"), "{err}");
    assert_eq!(std::fs::read(dir.path().join("run/report.json")).unwrap(), before);
    // A dataset of another env is refused before training starts.
    let mut other = train.to_vec();
    other[2] = "halfcheetah-6x1";
    let last = other.len() - 1;
    other[last] = "run2";
    let (ok, _, err) = macflow(&other, dir.path());
    assert!(!ok && err.contains("does not fit halfcheetah-6x1") && err.contains("d.safetensors"), "{err}");
    assert!(!dir.path().join("run2").exists());
    // A run directory another process holds (a sweep's cell, a run in another terminal) is
    // refused with one error naming it and the holder, and nothing is written into it.
    let held = macflow::fsutil::lock_dir(&dir.path().join("run3"), "test").unwrap();
    let mut third = train.to_vec();
    third[last] = "run3";
    third.insert(1, "--resume");
    let (ok, _, err) = macflow(&third, dir.path());
    let holder = format!("pid {}", std::process::id());
    assert!(
        !ok && err.contains("run3 is in use by another macflow process") && err.contains(&holder),
        "{err}"
    );
    let names: Vec<_> =
        std::fs::read_dir(dir.path().join("run3")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names, [".lock"], "nothing but the claim");
    drop(held);

    let (ok, out, err) = macflow(
        &["eval", "--checkpoint", "run/checkpoint.safetensors", "--env", "hopper-3x1", "--episodes", "2"],
        dir.path(),
    );
    assert!(ok, "{err}");
    let r: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(r["episodes"], 2);
    let (ok, _, err) =
        macflow(&["eval", "--checkpoint", "run/checkpoint.safetensors", "--env", "ant-2x4"], dir.path());
    assert!(!ok && err.contains("trained on 'hopper-3x1'"), "{err}");

    let (ok, out, err) = macflow(
        &[
            "collect",
            "--env",
            "hopper-3x1",
            "--policy",
            "run/checkpoint.safetensors",
            "--episodes",
            "2",
            "--out",
            "p.safetensors",
        ],
        dir.path(),
    );
    assert!(ok, "{err}");
    assert!(out.contains("behaviour policy  checkpoint run/checkpoint.safetensors (macflow)"), "{out}");
}

/// MPE Spread's boxes are `[0, 1]`, so its MAC-Flow learner trains in `[-1, 1]` units and
/// its checkpoint records that spec: `eval` and `collect --policy` still take it for the env.
#[test]
fn a_checkpoint_of_an_env_with_other_boxes_evaluates_and_collects() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) =
        macflow(&["collect", "--env", "mpe-spread", "--episodes", "2", "--out", "d.safetensors"], dir.path());
    assert!(ok, "{err}");
    let (ok, _, err) = macflow(
        &[
            "train",
            "--env",
            "mpe-spread",
            "--dataset",
            "d.safetensors",
            "--steps",
            "4",
            "--eval-every",
            "4",
            "--eval-episodes",
            "1",
            "--hidden",
            "8,8",
            "--out",
            "run",
        ],
        dir.path(),
    );
    assert!(ok, "{err}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("run/report.json")).unwrap()).unwrap();
    let (ok, out, err) = macflow(
        &["eval", "--checkpoint", "run/checkpoint.safetensors", "--env", "mpe-spread", "--episodes", "1"],
        dir.path(),
    );
    assert!(ok, "{err}");
    let r: serde_json::Value = serde_json::from_str(&out).unwrap();
    // The run's seed (0, both defaults) gives the episode of the run's own last evaluation.
    assert_eq!(r["mean_return"], report["final_eval"]["mean_return"], "{out}");
    let (ok, _, err) = macflow(
        &[
            "collect",
            "--env",
            "mpe-spread",
            "--policy",
            "run/checkpoint.safetensors",
            "--episodes",
            "1",
            "--out",
            "p.safetensors",
        ],
        dir.path(),
    );
    assert!(ok, "{err}");
}

#[test]
fn experiments_payoff_and_landmark_write_their_reports_and_unknown_names_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) =
        macflow(&["experiment", "payoff", "--steps", "3", "--hidden", "8", "--report", "p.json"], dir.path());
    assert!(ok, "{err}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("p.json")).unwrap()).unwrap();
    let keys: Vec<&String> = r["by_zeta"].as_object().unwrap().keys().collect();
    assert_eq!(keys, ["0", "0.25", "0.5", "0.75", "1"]);
    for k in ["w2", "w2_coupling_bound", "w2_best_product", "distill_loss", "returns"] {
        assert!(!r["by_zeta"]["0.5"][k].is_null(), "{k} missing");
    }
    assert!(r["outcome"]["w2_within_coupling_bound"].as_bool().unwrap());
    assert_eq!(r["options"]["steps"], 3);
    let (ok, _, err) = macflow(
        &[
            "experiment",
            "landmark",
            "--agents",
            "3",
            "--steps",
            "4",
            "--checkpoint-every",
            "2",
            "--hidden",
            "8",
            "--report",
            "l.json",
        ],
        dir.path(),
    );
    assert!(ok, "{err}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("l.json")).unwrap()).unwrap();
    let checkpoints = r["by_agents"]["3"]["checkpoints"].as_array().unwrap();
    let steps: Vec<u64> = checkpoints.iter().map(|c| c["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [2, 4]);
    for k in ["gap", "distill_loss", "l_q", "bound"] {
        assert!(checkpoints[1][k].as_f64().unwrap().is_finite(), "{k}");
    }
    assert_eq!(r["options"]["dataset_episodes"], 50, "appendix H.1's dataset size is the default");
    let (ok, _, err) = macflow(&["experiment", "xor", "--agents", "3", "--report", "x.json"], dir.path());
    assert!(!ok && err.contains("options of the landmark experiment"), "{err}");
    let (ok, _, err) = macflow(&["experiment", "nope", "--report", "n.json"], dir.path());
    assert!(!ok && err.contains("possible values: pure-coordination, xor, payoff, landmark"), "{err}");
    assert!(!dir.path().join("n.json").exists());
}

#[test]
fn a_bare_macflow_prints_help_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, out, err) = macflow(&[], dir.path());
    assert!(ok, "{err}");
    for sub in ["collect", "dataset", "train", "run", "profile", "bench"] {
        assert!(out.contains(sub), "help lists {sub}: {out}");
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "nothing written");
}

#[test]
fn an_unknown_kernels_value_is_refused_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["collect", "--env", "hopper-3x1", "--episodes", "1", "--out", "d.safetensors"])
        .env("MACFLOW_KERNELS", "avx3")
        .current_dir(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains(r#"MACFLOW_KERNELS="avx3": expected "avx2" or "native""#),
        "{err}"
    );
    assert!(!dir.path().join("d.safetensors").exists());
}
