//! Batch-1 forward latency: burn-flex, burn-ndarray and the lean path, same weights.
use crate::nn::{DeviceKind, InferenceMlp, MatVec, MlpConfig};
use anyhow::Result;
use burn::tensor::{Tensor, TensorData};
use serde::Serialize;
use std::time::Instant;

/// Percentiles of one implementation's per-call latency, in microseconds.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Latency {
    /// Median over rounds of each round's median.
    pub p50_us: f64,
    /// Median over rounds of each round's 99th percentile.
    pub p99_us: f64,
}

/// Results of [`bench_forward`].
#[derive(Clone, Debug, Serialize)]
pub struct ForwardBench {
    /// The network measured.
    pub config: MlpConfig,
    /// burn-flex (tensor from the input slice, forward, data back).
    pub burn_flex: Latency,
    /// burn-ndarray, same protocol.
    pub burn_ndarray: Latency,
    /// [`InferenceMlp`] with the hand-written loop (the default kernel).
    pub lean_loop: Latency,
    /// [`InferenceMlp`] with the gemm crate.
    pub lean_gemm: Latency,
}

/// Times batch-1 forwards of `config` (same seed-0 weights everywhere): `rounds` rounds,
/// each timing `calls` consecutive calls of every implementation in turn (interleaved, so
/// drifting machine load hits them alike), after one warm-up round.
pub fn bench_forward(config: &MlpConfig, rounds: usize, calls: usize) -> Result<ForwardBench> {
    let flex_dev = DeviceKind::Flex.device();
    let nd_dev = DeviceKind::Ndarray.device();
    let flex = config.init(0, &flex_dev)?;
    let nd = config.init(0, &nd_dev)?;
    let mut lean_loop = InferenceMlp::from_mlp(&flex).with_kernel(MatVec::Loop);
    let mut lean_gemm = InferenceMlp::from_mlp(&flex).with_kernel(MatVec::Gemm);
    let input: Vec<f32> = (0..config.input).map(|i| (i as f32 * 0.37).sin()).collect();
    let n_in = config.input;
    let mut sink = 0.0f32;
    let burn_call = |mlp: &crate::nn::Mlp, dev: &burn::tensor::Device, sink: &mut f32| {
        let x = Tensor::<2>::from_data(TensorData::new(input.clone(), [1, n_in]), dev);
        let y: Vec<f32> = mlp.forward(x).into_data().try_to_vec::<f32>().expect("f32 output");
        *sink += y[0];
    };
    let mut samples: [Vec<Vec<f64>>; 4] = Default::default();
    for round in 0..=rounds {
        let mut times: [Vec<f64>; 4] = Default::default();
        for _ in 0..calls.max(1) {
            let t = Instant::now();
            burn_call(&flex, &flex_dev, &mut sink);
            times[0].push(t.elapsed().as_secs_f64() * 1e6);
        }
        for _ in 0..calls.max(1) {
            let t = Instant::now();
            burn_call(&nd, &nd_dev, &mut sink);
            times[1].push(t.elapsed().as_secs_f64() * 1e6);
        }
        for _ in 0..calls.max(1) {
            let t = Instant::now();
            sink += lean_loop.forward(&input)[0];
            times[2].push(t.elapsed().as_secs_f64() * 1e6);
        }
        for _ in 0..calls.max(1) {
            let t = Instant::now();
            sink += lean_gemm.forward(&input)[0];
            times[3].push(t.elapsed().as_secs_f64() * 1e6);
        }
        if round > 0 {
            for (s, t) in samples.iter_mut().zip(times) {
                s.push(t);
            }
        }
    }
    std::hint::black_box(sink);
    let [f, n, l, g] = samples.map(summarize);
    Ok(ForwardBench { config: config.clone(), burn_flex: f, burn_ndarray: n, lean_loop: l, lean_gemm: g })
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn summarize(rounds: Vec<Vec<f64>>) -> Latency {
    let mut p50s = Vec::new();
    let mut p99s = Vec::new();
    for mut r in rounds {
        r.sort_by(f64::total_cmp);
        p50s.push(percentile(&r, 0.5));
        p99s.push(percentile(&r, 0.99));
    }
    p50s.sort_by(f64::total_cmp);
    p99s.sort_by(f64::total_cmp);
    Latency { p50_us: percentile(&p50s, 0.5), p99_us: percentile(&p99s, 0.5) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_runs_at_tiny_size() {
        let b = bench_forward(&MlpConfig::new(4, &[8, 8], 2, true), 3, 5).unwrap();
        for l in [b.burn_flex, b.burn_ndarray, b.lean_loop, b.lean_gemm] {
            assert!(l.p50_us > 0.0 && l.p50_us.is_finite() && l.p99_us >= l.p50_us, "{l:?}");
        }
    }

    /// The 512x4 numbers for the report: `cargo test --release nn::bench -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn bench_deployment_net() {
        let b = bench_forward(&MlpConfig::new(20, &[512; 4], 1, true), 21, 200).unwrap();
        println!("{}", serde_json::to_string_pretty(&b).unwrap());
    }
}
