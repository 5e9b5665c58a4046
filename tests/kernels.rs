//! With `MACFLOW_KERNELS=avx2` a run computes the same bits on every x86-64 CPU with AVX2
//! and FMA, AVX-512 ones included.
//!
//! gemm and burn-flex's macerator pick their kernels' vector width at run time, sums of 8
//! and of 16 lanes round differently, and gemm split long sums at a depth taken from the
//! CPU's L1 cache; so a training run on one CPU left another's after one update. This
//! trains MATD3 (the datasets' behaviour learner: its shared nets sum over 768 rows, past
//! gemm's 512) and MAC-Flow for a few updates at the recipes' sizes and compares a digest
//! of the resulting actions with the one recorded on 2026-12-21 on an AMD Zen 5 with
//! AVX-512; the same pin there remade the Hopper 3x1 datasets a Zen 3 (AVX2 only) had
//! made, bit for bit (docs/benchmarks.md, "Kernels"). A CPU, a dependency update or a
//! build setting that changes the order of a sum fails it. Each digest is computed in a
//! child process (this test binary, running `digests`), because the kernels read the
//! variable once per process.
#![cfg(target_arch = "x86_64")]

use macflow::algo::make;
use macflow::data::batch::DatasetSampler;
use macflow::data::collect::collect;
use macflow::env::{Action, EnvOptions, RandomPolicy, make_env};
use macflow::nn::DeviceKind;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use sha2::{Digest, Sha256};

/// sha256 over the little-endian bits of every action, after `updates` updates of `algo`
/// from seed 0 on random Hopper 3x1 data.
fn digest(algo: &str, cfg: serde_json::Value, batch: usize, updates: usize) -> String {
    let mut env = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
    let data = collect(env.as_mut(), &mut RandomPolicy, 40, 0, 1, |_, _| {}).unwrap();
    let sampler = DatasetSampler::new(&data).unwrap();
    let mut learner = make(algo, env.spec(), DeviceKind::Flex, 0, Some(&cfg)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for _ in 0..updates {
        learner.update(&sampler.sample(batch, &mut rng), &mut rng).unwrap();
    }
    let mut hash = Sha256::new();
    for reset in 0..4 {
        let obs = env.reset(reset);
        for (agent, o) in obs.iter().enumerate() {
            let o: Vec<f32> = o.iter().map(|&x| x as f32).collect();
            let noise: Vec<f32> = (0..learner.noise_dim(agent)).map(|j| (j as f32 * 0.37).sin()).collect();
            match learner.act(agent, &o, &noise, None).unwrap() {
                Action::Continuous(a) => a.iter().for_each(|v| hash.update(v.to_le_bytes())),
                Action::Discrete(_) => unreachable!("Hopper's actions are continuous"),
            }
        }
    }
    format!("{:x}", hash.finalize())
}

/// Prints the digests; run by the tests below in a child process with the variable set.
#[test]
#[ignore = "run by the tests below, in a child process"]
fn digests() {
    let matd3 = digest("matd3", json!({"hidden": [256, 256]}), 256, 20);
    let macflow = digest("macflow", json!({"hidden": [256, 256]}), 64, 5);
    println!("digests: {matd3} {macflow} kernels: {}", macflow::nn::kernels());
}

fn digests_with(kernels: &str) -> (String, String, String) {
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "digests", "--nocapture", "--test-threads", "1"])
        .env(macflow::nn::KERNELS_VAR, kernels)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    // The harness prints "test digests ... " on the same line.
    let line =
        stdout.lines().find_map(|l| l.split_once("digests: ").map(|(_, r)| r)).expect("the digests line");
    let w: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(w.len(), 4, "{line}");
    (w[0].to_string(), w[1].to_string(), w[3].to_string())
}

const RECORDED: [&str; 2] = [
    "d9c7e3db36361a05508741e476660159310102c8ca7d04d48ab575004d6f1130",
    "3070f18b828bfd9118a0c4187c42b1e3327eb7ab9d242fdf3de488317b30909b",
];

#[test]
fn pinned_kernels_give_the_recorded_bits_on_every_avx2_cpu() {
    if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
        eprintln!("skipped: this CPU has no AVX2 and FMA, so it runs other kernels");
        return;
    }
    let (matd3, macflow, kernels) = digests_with("avx2");
    assert_eq!(kernels, "avx2");
    assert_eq!(
        [matd3.as_str(), macflow.as_str()],
        RECORDED,
        "this CPU's kernels add in another order than the recorded run's"
    );
}

#[test]
fn native_kernels_on_avx512_add_in_another_order() {
    if !is_x86_feature_detected!("avx512f") {
        eprintln!("skipped: without AVX-512 the native kernels are the AVX2 ones");
        return;
    }
    let (matd3, macflow, kernels) = digests_with("native");
    assert_eq!(kernels, "avx512");
    // Without the pin the same code gives other bits: what the pin is for.
    assert_ne!([matd3.as_str(), macflow.as_str()], RECORDED);
}
