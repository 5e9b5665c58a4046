//! The MLP every MAC-Flow network is made of (flow policy, critics, one-step policies).
//!
//! Architecture as in FQL/MAC-Flow's JAX `MLP` (`utils/networks.py`): for each hidden size
//! `Dense -> GELU -> LayerNorm (if enabled)`, then a final `Dense` without activation. Note
//! the order: the JAX code normalizes *after* the activation
//! (`x = self.activations(x); if self.layer_norm: x = nn.LayerNorm()(x)`), and so do we.
//!
//! Defaults follow the JAX/Flax code: GELU is `jax.nn.gelu`'s default tanh approximation
//! ([`GeluKind::Tanh`], evaluated by [`gelu`]), LayerNorm epsilon is Flax's 1e-6
//! (burn's own default is 1e-5), kernels are `variance_scaling(1, "fan_avg", "uniform")` and
//! biases zero.
use crate::nn::fused;
use crate::nn::gelu::{GeluKind, gelu};
use anyhow::{Result, ensure};
use burn::module::{Module, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Flax's `nn.LayerNorm` default epsilon, which the MAC-Flow code uses.
pub const FLAX_LAYER_NORM_EPS: f64 = 1e-6;

/// How the Dense layers multiply during training.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Matmul {
    /// f32 products (burn-flex's gemm, AVX-512 FMAs).
    #[default]
    F32,
    /// bf16 inputs with f32 accumulation on the CPU's bf16 engine, AMX tiles or AVX-512 BF16
    /// ([`crate::nn::bf16_dense`]); f32 where the CPU has neither.
    Bf16,
}

impl Matmul {
    /// The name configs and the CLI use.
    pub fn name(self) -> &'static str {
        match self {
            Matmul::F32 => "f32",
            Matmul::Bf16 => "bf16",
        }
    }

    /// Whether the layers really run in bf16 here: [`Matmul::Bf16`] on a CPU with a bf16 engine.
    pub fn runs_bf16(self) -> bool {
        self == Matmul::Bf16 && crate::nn::bf16_matmul::available()
    }
}

fn default_eps() -> f64 {
    FLAX_LAYER_NORM_EPS
}

/// Shape and options of an [`Mlp`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MlpConfig {
    /// Input features.
    pub input: usize,
    /// Hidden layer widths, e.g. `[512, 512, 512, 512]`.
    pub hidden: Vec<usize>,
    /// Output features.
    pub output: usize,
    /// LayerNorm after each hidden activation.
    pub layer_norm: bool,
    /// GELU form (default: tanh approximation, as in the JAX code).
    #[serde(default)]
    pub gelu: GeluKind,
    /// LayerNorm epsilon (default: Flax's 1e-6).
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    /// Matrix products of the Dense layers in training (default f32).
    #[serde(default)]
    pub matmul: Matmul,
}

impl MlpConfig {
    /// A config with the JAX defaults for GELU and LayerNorm epsilon.
    pub fn new(input: usize, hidden: &[usize], output: usize, layer_norm: bool) -> Self {
        Self {
            input,
            hidden: hidden.to_vec(),
            output,
            layer_norm,
            gelu: GeluKind::default(),
            layer_norm_eps: FLAX_LAYER_NORM_EPS,
            matmul: Matmul::default(),
        }
    }

    /// The same network with its Dense layers' products in `matmul`.
    pub fn with_matmul(self, matmul: Matmul) -> Self {
        Self { matmul, ..self }
    }

    /// `(fan_in, fan_out)` of each linear layer, input to output.
    pub fn layer_dims(&self) -> Vec<(usize, usize)> {
        let mut sizes = Vec::with_capacity(self.hidden.len() + 2);
        sizes.push(self.input);
        sizes.extend_from_slice(&self.hidden);
        sizes.push(self.output);
        sizes.windows(2).map(|w| (w[0], w[1])).collect()
    }

    /// Number of trainable scalars.
    pub fn num_params(&self) -> usize {
        let linear: usize = self.layer_dims().iter().map(|(i, o)| i * o + o).sum();
        let norm: usize = if self.layer_norm { self.hidden.iter().map(|h| 2 * h).sum() } else { 0 };
        linear + norm
    }

    fn validate(&self) -> Result<()> {
        ensure!(self.input > 0 && self.output > 0, "MLP input and output sizes must be positive: {self:?}");
        ensure!(self.hidden.iter().all(|&h| h > 0), "MLP hidden sizes must be positive: {self:?}");
        ensure!(
            self.layer_norm_eps > 0.0 && self.layer_norm_eps.is_finite(),
            "LayerNorm epsilon must be positive: {self:?}"
        );
        Ok(())
    }

    /// Builds the network on `device` with weights drawn from a ChaCha8 stream seeded by
    /// `seed` (so the same seed gives bit-identical weights on every backend and machine):
    /// kernels `U(-l, l)` with `l = sqrt(3 / ((fan_in + fan_out) / 2))`, biases zero,
    /// LayerNorm gamma one and beta zero.
    pub fn init(&self, seed: u64, device: &Device) -> Result<Mlp> {
        self.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let layers = self
            .layer_dims()
            .into_iter()
            .map(|(fan_in, fan_out)| {
                let w = variance_scaling_fan_avg_uniform(&mut rng, fan_in, fan_out, 1.0);
                Linear {
                    weight: Param::from_data(TensorData::new(w, [fan_in, fan_out]), device),
                    bias: Some(Param::from_data(TensorData::new(vec![0.0f32; fan_out], [fan_out]), device)),
                }
            })
            .collect();
        let norms = if self.layer_norm {
            self.hidden
                .iter()
                .map(|&h| LayerNormConfig::new(h).with_epsilon(self.layer_norm_eps).init(device))
                .collect()
        } else {
            Vec::new()
        };
        Ok(Mlp { layers, norms, config: self.clone() })
    }
}

/// `fan_in * fan_out` values (row-major `[fan_in, fan_out]`) from
/// `U(-limit, limit)`, `limit = sqrt(3 * scale / ((fan_in + fan_out) / 2))`: the
/// `jax.nn.initializers.variance_scaling(scale, "fan_avg", "uniform")` distribution.
pub fn variance_scaling_fan_avg_uniform(
    rng: &mut impl Rng,
    fan_in: usize,
    fan_out: usize,
    scale: f64,
) -> Vec<f32> {
    let limit = (3.0 * scale / ((fan_in + fan_out) as f64 / 2.0)).sqrt() as f32;
    (0..fan_in * fan_out).map(|_| rng.random_range(-limit..limit)).collect()
}

/// One linear layer's exported parameters (plus the LayerNorm that follows it, if any).
#[derive(Clone, Debug, PartialEq)]
pub struct LayerWeights {
    /// Input features.
    pub input: usize,
    /// Output features.
    pub output: usize,
    /// Kernel, row-major `[input, output]` (burn's and Flax's layout: `y = x W + b`).
    pub weight: Vec<f32>,
    /// Bias, `[output]`.
    pub bias: Vec<f32>,
    /// `(gamma, beta)` of the LayerNorm after this layer's activation (hidden layers only).
    pub norm: Option<(Vec<f32>, Vec<f32>)>,
}

/// The multi-layer perceptron; see the module docs for the architecture.
#[derive(Module, Debug)]
pub struct Mlp {
    /// `hidden.len() + 1` linear layers.
    pub layers: Vec<Linear>,
    /// One LayerNorm per hidden layer, or none.
    pub norms: Vec<LayerNorm>,
    /// The config the network was built from.
    #[module(skip)]
    pub config: MlpConfig,
}

impl Mlp {
    /// Forward pass over `[..., input]`, giving `[..., output]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let last = self.layers.len() - 1;
        let bf16 = self.config.matmul.runs_bf16();
        let mut x = x;
        for (i, layer) in self.layers.iter().enumerate() {
            x = match (&layer.bias, bf16) {
                (Some(bias), true) => crate::nn::bf16_dense::dense(x, layer.weight.val(), bias.val()),
                _ => layer.forward(x),
            };
            if i < last {
                // One fused op per hidden activation (`nn::fused`), same function as
                // `gelu` then burn's `LayerNorm`.
                if !fused::enabled() {
                    x = gelu(x, self.config.gelu);
                    if let Some(norm) = self.norms.get(i) {
                        x = norm.forward(x);
                    }
                    continue;
                }
                x = match self.norms.get(i) {
                    Some(norm) => {
                        let gamma = norm.gamma.val();
                        let beta = match &norm.beta {
                            Some(b) => b.val(),
                            None => gamma.zeros_like(),
                        };
                        fused::gelu_layer_norm(x, gamma, beta, self.config.layer_norm_eps, self.config.gelu)
                    }
                    None => fused::gelu(x, self.config.gelu),
                };
            }
        }
        x
    }

    /// The config the network was built from.
    pub fn config(&self) -> &MlpConfig {
        &self.config
    }

    /// Copies every parameter out as f32 vectors, input layer first.
    pub fn export_weights(&self) -> Vec<LayerWeights> {
        let to_vec = |t: Tensor<1>| -> Vec<f32> {
            t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 data")
        };
        self.layers
            .iter()
            .enumerate()
            .map(|(i, layer)| {
                let [input, output] = layer.weight.dims();
                let weight = to_vec(layer.weight.val().reshape([input * output]));
                let bias = layer.bias.as_ref().map(|b| to_vec(b.val())).unwrap_or_else(|| vec![0.0; output]);
                let norm = self.norms.get(i).map(|n| {
                    let gamma = to_vec(n.gamma.val());
                    let beta =
                        n.beta.as_ref().map(|b| to_vec(b.val())).unwrap_or_else(|| vec![0.0; gamma.len()]);
                    (gamma, beta)
                });
                LayerWeights { input, output, weight, bias, norm }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::DeviceKind;

    #[test]
    fn config_serde_defaults_and_dims() {
        let cfg: MlpConfig = serde_json::from_str(
            r#"{"input": 20, "hidden": [512, 512, 512, 512], "output": 6, "layer_norm": true}"#,
        )
        .unwrap();
        assert_eq!(cfg, MlpConfig::new(20, &[512; 4], 6, true));
        assert_eq!(cfg.gelu, GeluKind::Tanh);
        assert_eq!(cfg.layer_norm_eps, 1e-6);
        assert_eq!(cfg.layer_dims(), vec![(20, 512), (512, 512), (512, 512), (512, 512), (512, 6)]);
        let back: MlpConfig = serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
        let mlp = cfg.init(0, &DeviceKind::Flex.device()).unwrap();
        assert_eq!(mlp.num_params(), cfg.num_params());
        assert_eq!(cfg.num_params(), 20 * 512 + 512 + 3 * (512 * 512 + 512) + 512 * 6 + 6 + 4 * 1024);
        assert!(MlpConfig::new(0, &[4], 1, false).init(0, &DeviceKind::Flex.device()).is_err());
    }

    #[test]
    fn init_is_variance_scaling_fan_avg_uniform_with_zero_bias() {
        let cfg = MlpConfig::new(20, &[512, 256], 6, true);
        let mlp = cfg.init(7, &DeviceKind::Flex.device()).unwrap();
        for (lw, (fan_in, fan_out)) in mlp.export_weights().iter().zip(cfg.layer_dims()) {
            let limit = (3.0 / ((fan_in + fan_out) as f64 / 2.0)).sqrt();
            let n = lw.weight.len() as f64;
            assert_eq!(lw.weight.len(), fan_in * fan_out);
            let max = lw.weight.iter().fold(0.0f64, |m, &w| m.max((w as f64).abs()));
            assert!(max < limit, "{max} >= {limit}");
            // The largest of n uniform draws is within limit/n*10 of the bound.
            assert!(max > limit * (1.0 - 10.0 / n), "max {max} too far below {limit}");
            let mean = lw.weight.iter().map(|&w| w as f64).sum::<f64>() / n;
            let var = lw.weight.iter().map(|&w| (w as f64 - mean).powi(2)).sum::<f64>() / n;
            // Var U(-l, l) = l^2 / 3 = 1 / fan_avg. Std error of the sample variance is
            // sqrt(4/45) l^2 / sqrt(n) ~ 0.3 l^2 / sqrt(n); allow 5 of those.
            let want = limit * limit / 3.0;
            assert!((var - want).abs() < 1.5 * limit * limit / n.sqrt(), "var {var} want {want}");
            assert!(mean.abs() < 5.0 * (want / n).sqrt(), "mean {mean}");
            assert!(lw.bias.iter().all(|&b| b == 0.0));
        }
        let exported = mlp.export_weights();
        for lw in &exported[..2] {
            let (gamma, beta) = lw.norm.as_ref().unwrap();
            assert!(gamma.iter().all(|&g| g == 1.0) && beta.iter().all(|&b| b == 0.0));
        }
        assert!(exported[2].norm.is_none());
    }

    #[test]
    fn same_seed_same_weights_on_every_backend() {
        let cfg = MlpConfig::new(5, &[16, 16], 3, true);
        let a = cfg.init(42, &DeviceKind::Flex.device()).unwrap().export_weights();
        let b = cfg.init(42, &DeviceKind::Ndarray.device()).unwrap().export_weights();
        let c = cfg.init(43, &DeviceKind::Flex.device()).unwrap().export_weights();
        assert_eq!(a, b);
        assert_ne!(a[0].weight, c[0].weight);
    }

    #[test]
    fn forward_matches_a_hand_computation() {
        // Two inputs, one hidden layer of two units, one output: check the
        // Dense -> GELU -> LayerNorm -> Dense order numerically.
        for gelu in [GeluKind::Tanh, GeluKind::Erf] {
            let mut cfg = MlpConfig::new(2, &[2], 1, true);
            cfg.gelu = gelu;
            let device = DeviceKind::Flex.device();
            let mlp = cfg.init(3, &device).unwrap();
            let w = mlp.export_weights();
            let x = [0.7f64, -1.3];
            let h: Vec<f64> = (0..2)
                .map(|j| x[0] * w[0].weight[j] as f64 + x[1] * w[0].weight[2 + j] as f64)
                .map(|z| match gelu {
                    GeluKind::Tanh => {
                        0.5 * z
                            * (1.0
                                + ((2.0 / std::f64::consts::PI).sqrt() * (z + 0.044715 * z.powi(3))).tanh())
                    }
                    GeluKind::Erf => {
                        0.5 * z * (1.0 + crate::nn::elementwise::erf_series(z / std::f64::consts::SQRT_2))
                    }
                })
                .collect();
            let mean = (h[0] + h[1]) / 2.0;
            let var = ((h[0] - mean).powi(2) + (h[1] - mean).powi(2)) / 2.0;
            let n: Vec<f64> = h.iter().map(|v| (v - mean) / (var + 1e-6).sqrt()).collect();
            let want = n[0] * w[1].weight[0] as f64 + n[1] * w[1].weight[1] as f64;
            let got: Vec<f32> = mlp
                .forward(Tensor::<2>::from_data(TensorData::new(vec![0.7f32, -1.3], [1, 2]), &device))
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            assert!((got[0] as f64 - want).abs() < 1e-5, "{gelu:?}: {} vs {want}", got[0]);
        }
    }
}
