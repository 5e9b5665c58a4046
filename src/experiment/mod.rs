//! The paper's didactic results as experiments with asserted outcomes
//! (`macflow experiment <name>`); each also runs as a test at small size.
pub mod pure_coordination;
pub mod xor;

use crate::nn::DeviceKind;
use serde::Serialize;

/// Size knobs shared by the experiments (the tests use small ones).
#[derive(Clone, Debug, Serialize)]
pub struct ExperimentOptions {
    pub steps: usize,
    pub hidden: Vec<usize>,
    pub batch_size: usize,
    pub dataset_episodes: usize,
    /// Noise draws used to estimate each policy's action distribution.
    pub samples: usize,
    pub seed: u64,
    #[serde(skip)]
    pub device: DeviceKind,
}

impl Default for ExperimentOptions {
    fn default() -> Self {
        ExperimentOptions {
            steps: 3000,
            hidden: vec![256, 256],
            batch_size: 64,
            dataset_episodes: 5000,
            samples: 4000,
            seed: 0,
            device: DeviceKind::Flex,
        }
    }
}

/// The frequency table `[[p00, p01], [p10, p11]]` of joint binary actions.
pub fn table(pairs: impl Iterator<Item = (usize, usize)>) -> [[f64; 2]; 2] {
    let mut t = [[0.0; 2]; 2];
    let mut n = 0.0f64;
    for (a, b) in pairs {
        t[a][b] += 1.0;
        n += 1.0;
    }
    for row in &mut t {
        for p in row.iter_mut() {
            *p /= n.max(1.0);
        }
    }
    t
}

/// Index of the largest of `row`.
pub fn argmax(row: &[f32]) -> usize {
    (0..row.len()).max_by(|&i, &j| row[i].total_cmp(&row[j])).unwrap_or(0)
}
