//! Helpers shared by the integration tests.
#![allow(dead_code)]
use serde_json::Value;

/// Relative tolerance of the parity tests, with an absolute floor for values near 0.
pub const RTOL: f64 = 1e-6;
pub const ATOL: f64 = 1e-9;

pub fn assert_close(got: &[f64], want: &Value, what: &str) {
    let want: Vec<f64> = want
        .as_array()
        .unwrap_or_else(|| panic!("{what}: not a list"))
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!((g - w).abs() <= ATOL + RTOL * w.abs(), "{what}[{i}]: got {g}, want {w}");
    }
}

pub fn assert_close_nested(got: &[Vec<f64>], want: &Value, what: &str) {
    let want = want.as_array().unwrap_or_else(|| panic!("{what}: not a list"));
    assert_eq!(got.len(), want.len(), "{what}: agent count");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert_close(g, w, &format!("{what}[agent {i}]"));
    }
}

/// Pids of live processes whose command line holds every one of `needles`.
pub fn pids(needles: &[&str]) -> Vec<i32> {
    let mut out = vec![];
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else { continue };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        let stat = std::fs::read_to_string(e.path().join("stat")).unwrap_or_default();
        let zombie = stat.rsplit(')').next().is_some_and(|s| s.trim_start().starts_with('Z'));
        if !zombie && needles.iter().all(|n| cmd.contains(n)) {
            out.push(pid);
        }
    }
    out
}
