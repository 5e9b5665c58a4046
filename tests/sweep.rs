//! Resumable training runs and the sweeps built on them, with real processes.
mod common;

use std::path::Path;
use std::process::{Command, Stdio};

fn macflow(args: &[&str], cwd: &Path) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_macflow")).args(args).current_dir(cwd).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The tensors of two safetensors files (names, shapes and values; not the metadata, which
/// holds per-process parameter ids).
fn tensors(path: &Path) -> Vec<(String, Vec<usize>, Vec<u8>)> {
    let bytes = read(path);
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<_> =
        file.tensors().into_iter().map(|(name, t)| (name, t.shape().to_vec(), t.data().to_vec())).collect();
    out.sort();
    out
}

/// The training options of the resume test, writing to `out`.
fn train_args(out: &str) -> Vec<String> {
    let args = "train --algo macflow --env hopper-3x1 --dataset d.safetensors --steps 600 --eval-every 100 \
                --eval-episodes 1 --log-every 10 --hidden 16,16 --batch-size 8 --resume --out";
    args.split_whitespace().map(String::from).chain([out.to_string()]).collect()
}

#[test]
fn a_killed_training_run_resumes_to_the_uninterrupted_result() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) =
        macflow(&["collect", "--env", "hopper-3x1", "--episodes", "3", "--out", "d.safetensors"], dir.path());
    assert!(ok, "{err}");
    let whole = train_args("whole");
    let (ok, _, err) = macflow(&whole.iter().map(String::as_str).collect::<Vec<_>>(), dir.path());
    assert!(ok, "{err}");
    assert!(!dir.path().join("whole/resume").exists() && !dir.path().join("whole/train_state.json").exists());

    // Kill -9 once the first resume point is committed, then resume with the same command.
    let cut = train_args("cut");
    let mut child = Command::new(env!("CARGO_BIN_EXE_macflow"))
        .args(&cut)
        .current_dir(dir.path())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let state = dir.path().join("cut/train_state.json");
    let t0 = std::time::Instant::now();
    while !state.exists() {
        assert!(child.try_wait().unwrap().is_none(), "the run ended before its first resume point");
        assert!(t0.elapsed().as_secs() < 300, "no resume point after 300 s");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!dir.path().join("cut/report.json").exists(), "killed before the end");
    // Other options on the killed run's directory are refused, and change nothing.
    let mut other = cut.clone();
    other[8] = "700".into(); // the value of --steps
    let (ok, _, err) = macflow(&other.iter().map(String::as_str).collect::<Vec<_>>(), dir.path());
    assert!(!ok && err.contains("other options"), "{err}");
    let (ok, _, err) = macflow(&cut.iter().map(String::as_str).collect::<Vec<_>>(), dir.path());
    assert!(ok, "{err}");
    for f in ["evals.csv", "metrics.csv"] {
        assert!(
            read(&dir.path().join("whole").join(f)) == read(&dir.path().join("cut").join(f)),
            "{f} differs"
        );
    }
    let net = |run: &str| tensors(&dir.path().join(run).join("checkpoint.safetensors"));
    assert!(!net("whole").is_empty() && net("whole") == net("cut"), "the final networks differ");
    // A finished run is not run again.
    let (ok, _, err) = macflow(&cut.iter().map(String::as_str).collect::<Vec<_>>(), dir.path());
    assert!(!ok && err.contains("finished"), "{err}");
}
