//! `macflow dataset make` at toy size through real processes: the pipeline end to end
//! (Medium-Replay is exactly the behaviour run's episodes up to the Medium checkpoint,
//! Medium-Expert is Medium's rows then Expert's, the index matches the files, a second
//! call does nothing), resumption after kill -9 gives the files an uninterrupted call
//! writes, and the recipe's and `concat`'s errors.
mod common;
use common::pids;
use macflow::data::Dataset;
use macflow::datasets::{Index, SelectBy, pick_expert, pick_medium};
use macflow::eval::EvalLog;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Each pipeline launches five processes on a 2-core machine: one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// A Hopper recipe in `dir` (run with `--tiny`), writing under `dir`.
fn recipe(dir: &Path) -> PathBuf {
    recipe_as(dir, "hopper.toml", "data", "")
}

/// The same recipe as `dir/<file>`, with its datasets in `dir/<data>` and `keys` added.
fn recipe_as(dir: &Path, file: &str, data: &str, keys: &str) -> PathBuf {
    let text = format!(
        r#"scenario = "hopper"
env = "hopper-3x1"
seed = 5
data_dir = "{data}"
run_dir = "{runs}"
kinds = ["random", "expert", "medium", "medium-replay", "medium-expert"]
{keys}
[behaviour]
algo = "matd3"
[behaviour.phases]
online_steps = 100000
eval_every = 10000
"#,
        data = dir.join(data).display(),
        runs = dir.join("runs").display(),
    );
    let path = dir.join(file);
    std::fs::write(&path, text).unwrap();
    path
}

fn make(recipe: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["dataset", "make", "--tiny"])
        .arg(recipe)
        .args(extra)
        .output()
        .unwrap()
}

fn make_ok(recipe: &Path) -> String {
    let out = make(recipe, &[]);
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "macflow dataset make failed:\n{text}");
    text
}

fn out_dir(dir: &Path) -> PathBuf {
    dir.join("data").join("hopper-tiny")
}

fn behaviour(dir: &Path) -> PathBuf {
    dir.join("runs").join("hopper-tiny").join("behaviour")
}

#[test]
fn the_pipeline_makes_every_kind_by_the_recipe() {
    let _g = serial();
    // `macflow dataset make` runs on the AVX2 kernels (MACFLOW_KERNELS=avx2), and this
    // test evaluates its checkpoints again in-process, so it runs itself in a child with
    // the same kernels (they read the variable once per process).
    if std::env::var_os(macflow::nn::KERNELS_VAR).is_none() {
        let out = Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "the_pipeline_makes_every_kind_by_the_recipe",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env(macflow::nn::KERNELS_VAR, "avx2")
            .output()
            .unwrap();
        let text =
            format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert!(out.status.success() && text.contains("1 passed"), "{text}");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let recipe = recipe(dir.path());
    make_ok(&recipe);
    let out = out_dir(dir.path());
    let index = Index::load(&out).unwrap().expect("datasets.json");
    let load = |k: &str| Dataset::load(&out.join(format!("{k}.safetensors"))).unwrap();
    for kind in ["random", "expert", "medium", "medium-replay", "medium-expert"] {
        let e = &index.kinds[kind];
        assert_eq!(e.sha256, macflow::datasets::sha256_file(&e.file).unwrap(), "{kind}");
        let ds = load(kind);
        assert_eq!(ds.meta.transitions, e.transitions, "{kind}");
        assert_eq!(ds.meta.provenance.as_ref().unwrap()["kind"], kind, "{kind}: provenance");
    }
    for kind in ["random", "expert", "medium"] {
        assert!(index.kinds[kind].transitions >= 2000, "{kind}: at least the tiny recipe's 2000");
    }

    // Expert and Medium are the pool checkpoints the rules pick from the run's evals.csv.
    let run = behaviour(dir.path());
    let rows = EvalLog::read(&EvalLog::path(&run)).unwrap();
    let expert = pick_expert(&rows).unwrap();
    let medium = pick_medium(&rows, expert, index.random_return.unwrap(), 0.4);
    let ck = |k: &str| index.kinds[k].checkpoint.clone().unwrap();
    assert_eq!(ck("expert").eval, *expert);
    assert_eq!(ck("medium").eval, *medium);
    assert_eq!(ck("expert").path, macflow::runtime::learner_node::pool_checkpoint(&run, expert.updates));
    assert!(rows.windows(2).all(|w| w[1].updates == w[0].updates + 500), "an evaluation every 500 updates");

    // The normalization references: the random policy and the Expert checkpoint, each
    // evaluated over the recipe's reference episodes (3 at tiny size) on episodes of their own.
    let refs = index.references.clone().expect("references once the Expert exists");
    let seed = macflow::seeds::seed_of(5, macflow::seeds::Stream::Evaluation, 1);
    assert_eq!((refs.episodes, refs.seed), (3, seed));
    assert_eq!(refs.expert_checkpoint_sha256, ck("expert").sha256);
    let mut env = macflow::env::make_env("hopper-3x1", &Default::default()).unwrap();
    let random =
        macflow::eval::evaluate_policy(&mut macflow::env::RandomPolicy, env.as_mut(), 3, seed).unwrap();
    let expert_eval = macflow::train::eval_checkpoint(
        &ck("expert").path,
        "hopper-3x1",
        3,
        seed,
        macflow::nn::DeviceKind::Flex,
        1,
    )
    .unwrap();
    assert_eq!((refs.random, refs.expert), (random.mean_return, expert_eval.mean_return));

    // Medium-Replay: exactly the behaviour run's rollouts of the episodes that ended
    // within the env steps the Medium checkpoint had seen.
    let rollouts = Dataset::load(&run.join("rollouts.safetensors")).unwrap();
    let replay = load("medium-replay");
    let t = replay.meta.transitions;
    let ends: Vec<usize> = (0..rollouts.meta.transitions)
        .filter(|&i| rollouts.terminals[i] == 1 || rollouts.truncations[i] == 1)
        .collect();
    let want = ends.iter().rfind(|&&e| e < medium.env_steps as usize).unwrap() + 1;
    assert_eq!(t, want, "whole episodes up to env step {}", medium.env_steps);
    let (n, o) = (3, rollouts.dims().o);
    assert_eq!(replay.observations, rollouts.observations[..t * n * o]);
    assert_eq!(replay.actions, rollouts.actions[..t * n]);
    assert_eq!(replay.rewards, rollouts.rewards[..t * n]);

    // Medium-Expert: Medium's rows, then Expert's.
    let (m, e, me) = (load("medium"), load("expert"), load("medium-expert"));
    assert_eq!(me.meta.transitions, m.meta.transitions + e.meta.transitions);
    assert_eq!(me.observations, [m.observations.clone(), e.observations.clone()].concat());
    assert_eq!(me.actions, [m.actions.clone(), e.actions.clone()].concat());
    assert_eq!(me.terminals, [m.terminals.clone(), e.terminals.clone()].concat());
    assert_eq!(me.meta.episodes, m.meta.episodes + e.meta.episodes);

    // A second call finds everything made and does nothing.
    let before: Vec<_> = ["expert", "medium-expert"]
        .iter()
        .map(|k| std::fs::metadata(out.join(format!("{k}.safetensors"))).unwrap().modified().unwrap())
        .collect();
    let text = make_ok(&recipe);
    assert!(text.contains("made []") && !text.contains("references"), "nothing evaluated again: {text}");
    let after: Vec<_> = ["expert", "medium-expert"]
        .iter()
        .map(|k| std::fs::metadata(out.join(format!("{k}.safetensors"))).unwrap().modified().unwrap())
        .collect();
    assert_eq!(before, after);

    // Picking on the evaluations as the checkpoints collect (with their noise) is another
    // recipe: the folder made by this one refuses it, and another folder gets it from the
    // same behaviour run.
    let by_collection = recipe_as(dir.path(), "collection.toml", "data", r#"select_by = "collection""#);
    let out2 = make(&by_collection, &[]);
    let err = String::from_utf8_lossy(&out2.stderr);
    assert!(
        !out2.status.success()
            && err.contains("made by another recipe (keys that differ in")
            && err.contains(".toml: select_by)"),
        "{err}"
    );
    let by_collection = recipe_as(dir.path(), "collection.toml", "data2", r#"select_by = "collection""#);
    make_ok(&by_collection);
    let out2 = dir.path().join("data2").join("hopper-tiny");
    let index2 = Index::load(&out2).unwrap().expect("datasets.json");
    let sel = index2.selection.clone().expect("the selection's evaluations");
    let seed = macflow::seeds::seed_of(5, macflow::seeds::Stream::Evaluation, 3);
    assert_eq!((sel.by, sel.episodes, sel.seed), (SelectBy::Collection, 2, seed));
    assert_eq!(
        sel.rows.iter().map(|r| r.updates).collect::<Vec<_>>(),
        rows.iter().map(|r| r.updates).collect::<Vec<_>>()
    );
    // Each row is its checkpoint acting with noise 0.1 on the selection's episodes.
    let spec = env.spec().clone();
    let mut noisy = |updates: u64| {
        let path = macflow::runtime::learner_node::pool_checkpoint(&run, updates);
        let overrides = serde_json::json!({ "exploration_noise": 0.1 });
        let mut policy = macflow::train::CheckpointPolicy::load_with(
            &path,
            &spec,
            macflow::nn::DeviceKind::Flex,
            Some(&overrides),
        )
        .unwrap();
        macflow::eval::evaluate_policy(&mut policy, env.as_mut(), 2, seed).unwrap().mean_return
    };
    let last = sel.rows.last().unwrap();
    assert_eq!(last.mean_return, noisy(last.updates));
    let greedy = macflow::train::eval_checkpoint(
        &macflow::runtime::learner_node::pool_checkpoint(&run, last.updates),
        "hopper-3x1",
        2,
        seed,
        macflow::nn::DeviceKind::Flex,
        1,
    )
    .unwrap();
    assert_ne!(last.mean_return, greedy.mean_return, "the same episodes without noise return otherwise");
    let expert2 = pick_expert(&sel.rows).unwrap();
    let medium2 = pick_medium(&sel.rows, expert2, sel.random_return, 0.4);
    assert_eq!(index2.kinds["expert"].checkpoint.as_ref().unwrap().eval, *expert2);
    assert_eq!(index2.kinds["medium"].checkpoint.as_ref().unwrap().eval, *medium2);
    assert_eq!(index2.random_return, Some(sel.random_return));
}

#[test]
fn a_call_killed_in_behaviour_training_resumes_to_the_uninterrupted_files() {
    let _g = serial();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    make_ok(&recipe(a.path()));

    // The same recipe elsewhere, killed with SIGKILL once the behaviour run has an online
    // checkpoint (waiting is not a timing assertion: the kill lands wherever it lands).
    let recipe_b = recipe(b.path());
    let mut child = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["dataset", "make", "--tiny"])
        .arg(&recipe_b)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let state = behaviour(b.path()).join("learner_state.json");
    let deadline = Instant::now() + Duration::from_secs(600);
    while !std::fs::read_to_string(&state)
        .is_ok_and(|t| t.contains("\"online_updates\": ") && !t.contains("\"online_updates\": 0,"))
    {
        assert!(Instant::now() < deadline, "the behaviour run never checkpointed online");
        assert!(child.try_wait().unwrap().is_none(), "make finished before the kill");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    // Its processes notice their parent's death and stop; wait for them.
    let run = behaviour(b.path()).display().to_string();
    let deadline = Instant::now() + Duration::from_secs(60);
    while !pids(&[&run]).is_empty() {
        assert!(Instant::now() < deadline, "the run's processes outlived the killed call");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!macflow::runtime::supervisor::is_complete(&behaviour(b.path())));
    make_ok(&recipe_b);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(behaviour(b.path()).join("report.json")).unwrap())
            .unwrap();
    assert_eq!(report["resumed"], true, "{report}");

    // The same evaluations, policy pool and datasets as the uninterrupted call's (files
    // differ only where they name their own folder, run id or burn's parameter ids).
    let evals = |d: &Path| std::fs::read_to_string(EvalLog::path(&behaviour(d))).unwrap();
    assert_eq!(evals(a.path()), evals(b.path()), "evals.csv");
    let pool = |d: &Path| {
        let mut files: Vec<PathBuf> =
            std::fs::read_dir(behaviour(d).join("policies")).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        files
    };
    let (pa, pb) = (pool(a.path()), pool(b.path()));
    assert_eq!(
        pa.iter().map(|p| p.file_name()).collect::<Vec<_>>(),
        pb.iter().map(|p| p.file_name()).collect::<Vec<_>>()
    );
    for (x, y) in pa.iter().zip(&pb) {
        assert_eq!(tensors(x), tensors(y), "{}", x.display());
    }
    let (ia, ib) = (
        Index::load(&out_dir(a.path())).unwrap().unwrap(),
        Index::load(&out_dir(b.path())).unwrap().unwrap(),
    );
    assert_eq!(ia.kinds.len(), 5);
    for (kind, e) in &ia.kinds {
        let f = |i: &Index| i.kinds[kind].file.clone();
        let (x, y) = (Dataset::load(&f(&ia)).unwrap(), Dataset::load(&f(&ib)).unwrap());
        assert_eq!(x.observations, y.observations, "{kind}");
        assert_eq!(x.actions, y.actions, "{kind}");
        assert_eq!(x.rewards, y.rewards, "{kind}");
        assert_eq!(x.states, y.states, "{kind}");
        assert_eq!((x.terminals, x.truncations), (y.terminals, y.truncations), "{kind}");
        assert_eq!(
            e.checkpoint.as_ref().map(|c| &c.eval),
            ib.kinds[kind].checkpoint.as_ref().map(|c| &c.eval),
            "{kind}"
        );
    }
}

/// A safetensors file's tensors by name (dtype, shape, bytes), without its header metadata.
fn tensors(path: &Path) -> std::collections::BTreeMap<String, (String, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(k, v)| (k, (format!("{:?}", v.dtype()), v.shape().to_vec(), v.data().to_vec())))
        .collect()
}

#[test]
fn bad_recipes_and_concatenations_are_one_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(recipe(dir.path())).unwrap();
    let cases = [
        (base.replace("seed = 5", "seed = 5\ncolour = 1"), "unknown field `colour`"),
        (base.replace("hopper-3x1", "hopper-9x9"), "env"),
        (base.replace("seed = 5", "seed = 5\nmedium_fraction = 1.5"), "medium_fraction must be in (0, 1)"),
        (base.replace("\"random\", ", "\"randomish\", "), "unknown kind 'randomish'"),
        (base.replace("eval_every = 10000", "eval_every = 10000\nlockstep = false"), "lockstep must be true"),
        (base.replace("eval_every = 10000", "eval_every = 10000\noffline_steps = 5"), "offline_steps"),
        (base.replace("seed = 5", "seed = 5\nkernels = \"avx3\""), "unknown variant `avx3`"),
        (
            format!("{base}[published]\nmedium = \"abc\"\n"),
            "published.medium: a data sha256 is 64 lowercase hex",
        ),
        (
            format!("{base}[published]\nrandomish = \"{}\"\n", "0".repeat(64)),
            "published.randomish: not one of the recipe's kinds",
        ),
    ];
    for (text, want) in cases {
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, &text).unwrap();
        let out = make(&path, &[]);
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(!out.status.success(), "{want}: accepted");
        assert!(err.contains("bad.toml") && err.contains(want), "{want}: {err}");
        assert!(!dir.path().join("data").exists(), "{want}: a refused recipe writes nothing");
    }

    // A recipe made on kernels this process does not run is refused before anything is
    // written: on them it would make other datasets.
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, base.replace("seed = 5", "seed = 5\nkernels = \"avx512\"")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["dataset", "make", "--tiny"])
        .arg(&path)
        .env(macflow::nn::KERNELS_VAR, "avx2")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "kernels: accepted");
    assert!(
        err.contains(
            "bad.toml: kernels = \"avx512\", but this process runs the avx2 kernels (MACFLOW_KERNELS=avx2)"
        ),
        "{err}"
    );
    assert!(!dir.path().join("data").exists(), "kernels: a refused recipe writes nothing");

    // concat of two envs' datasets names the field; nothing is written.
    let collect = |env: &str, name: &str| {
        let path = dir.path().join(name);
        let st = Command::new(env!("CARGO_BIN_EXE_macflow"))
            .args(["collect", "--env", env, "--episodes", "1", "--out"])
            .arg(&path)
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(st.success());
        path
    };
    let (h, c) = (collect("hopper-3x1", "h.safetensors"), collect("halfcheetah-6x1", "c.safetensors"));
    let out = dir.path().join("hc.safetensors");
    let o = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["dataset", "concat"])
        .arg(&h)
        .arg(&c)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("metadata.env_id"), "{err}");
    assert!(!out.exists());
    let o = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(["dataset", "concat"])
        .arg(&h)
        .arg(&h)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        Dataset::load(&out).unwrap().meta.transitions,
        2 * Dataset::load(&h).unwrap().meta.transitions
    );
}

/// A recipe's `published` digests: a kind whose data differ stops the making as soon as it
/// is made or found, naming the key and both digests and keeping the file;
/// `--allow-unpublished` goes on and says so; the published making's data pass. Changing the
/// digests is no change of recipe (the folder is not refused).
#[test]
fn a_kind_whose_data_differ_from_the_published_digest_stops_the_making() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let recipe = |data: &str, published: &str| {
        let text = format!(
            r#"scenario = "spread"
env = "mpe-spread"
data_dir = "{data}"
run_dir = "{runs}"
kinds = ["random"]
transitions = 250
[behaviour]
algo = "matd3"
[behaviour.phases]
eval_every = 1000
{published}"#,
            data = dir.path().join(data).display(),
            runs = dir.path().join("runs").display(),
        );
        let path = dir.path().join("spread.toml");
        std::fs::write(&path, text).unwrap();
        path
    };
    let run = |path: &Path, extra: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_macflow"))
            .args(["dataset", "make"])
            .arg(path)
            .args(extra)
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).to_string(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let file = dir.path().join("data/spread/random.safetensors");
    let (ok, _, err) = run(&recipe("data", ""), &[]);
    assert!(ok, "{err}");
    let digest = Dataset::data_sha256(&file).unwrap();
    let other = "0".repeat(64);
    let index_before = std::fs::read(dir.path().join("data/spread/datasets.json")).unwrap();

    let (ok, _, err) = run(&recipe("data", &format!("[published]\nrandom = \"{other}\"\n")), &[]);
    assert!(!ok, "other data accepted");
    assert!(
        err.contains("spread.toml: published.random") && err.contains(&digest) && err.contains(&other),
        "{err}"
    );
    assert_eq!(std::fs::read(dir.path().join("data/spread/datasets.json")).unwrap(), index_before);
    assert_eq!(Dataset::data_sha256(&file).unwrap(), digest, "the file is kept");

    let (ok, out, err) =
        run(&recipe("data", &format!("[published]\nrandom = \"{other}\"\n")), &["--allow-unpublished"]);
    assert!(ok && out.contains("other data than the published making's: [\"random\"]"), "{out}{err}");
    let (ok, out, err) = run(&recipe("data", &format!("[published]\nrandom = \"{digest}\"\n")), &[]);
    assert!(ok && out.contains("the published making's data: [\"random\"]"), "{out}{err}");

    // Checked as soon as it is made: a fresh folder stops after its first kind, keeping it.
    let (ok, _, err) = run(&recipe("fresh", &format!("[published]\nrandom = \"{other}\"\n")), &[]);
    assert!(!ok && err.contains("published.random"), "{err}");
    assert_eq!(Dataset::data_sha256(&dir.path().join("fresh/spread/random.safetensors")).unwrap(), digest);
}

#[test]
fn every_shipped_recipe_is_valid() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/datasets");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let path = e.unwrap().path();
        let r =
            macflow::datasets::Recipe::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
        assert_eq!(path.file_stem().unwrap().to_str(), Some(r.scenario.as_str()), "{}", path.display());
        n += 1;
    }
    assert_eq!(n, 4, "hopper-3x1, halfcheetah-6x1, ant-2x4, mpe-spread");
}
