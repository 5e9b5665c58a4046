//! Appendix H.7, the payoff game by interaction strength: the game of H.5 (two agents,
//! actions {0, 1}, team reward (0,0)=0, (0,1)=(1,0)=1, (1,1)=2) trained on the ζ-mixture
//! `D^ζ = ζ·{(0,0),(1,1)} + (1−ζ)·{(0,1),(1,0)}` for ζ in {0, 0.25, 0.5, 0.75, 1}. What the
//! paper claims (figure "Payoff game according to interaction strength"):
//! * (a) the joint flow reproduces the dataset's joint-action table at every ζ;
//! * (b) the joint flow's return stays at the dataset's (≈ 1 for every ζ), while the
//!   factorized one-step policies' return rises with ζ (more (1,1) samples make the
//!   coordinated optimum easier for the IGM-guided distillation to find);
//! * (c) the 2-Wasserstein distance between the joint and the factorized action
//!   distributions rises with ζ ("the structural mismatch that factorized policies cannot
//!   eliminate").
//!
//! [`PayoffOutcome`] checks each claim robustly (the two ends of the ζ range against each
//! other with a margin, not strict monotonicity over five noisy points) and records the
//! verdict rather than asserting it, so a run reports what it measured. Note the dataset
//! itself is symmetric in ζ ↔ 1−ζ as far as coupling goes: its mutual information is
//! `ln 2 − H(ζ)`, zero at ζ = 0.5 (the uniform product) and `ln 2` at both ends, so only
//! the value guidance (which favours (1,1)) can make the two ends differ; the report
//! carries the mutual information of every table to make that visible.
//!
//! Measurement: `samples` joint noise draws z; the joint flow's action is the per-agent
//! argmax of μ_φ(o, z), the factorized one the argmax of each μ_wi(o_i, z_i) with the same
//! z (independent z_i, so these are draws of the product π_w). The actions are discrete,
//! so W2 is computed exactly between the two empirical distributions on the 2×2 joint
//! action grid ([`w2_joint_binary`]) rather than by optimal transport between sample sets:
//! it has no sampling bias beyond the tables' own and costs nothing. Joint actions are
//! embedded as the concatenated one-hot vectors the flow and the one-step heads work in
//! (appendix E), so two joint actions are `sqrt(2·h)` apart when `h` agents differ. The
//! same pairs give Proposition 4.2's bound `sqrt(E_z ‖a_w(z) − a_φ(z)‖²)`, which the exact
//! W2 can never exceed.
use super::{ExperimentOptions, action_pair, dataset_table, table, train_macflow};
use crate::algo::macflow::{MacFlow, MacFlowConfig};
use crate::algo::nets::{normal, pad_observations};
use crate::data::batch::DatasetSampler;
use crate::data::collect::collect;
use crate::env::MultiAgentEnv;
use crate::env::didactic::matrix::{MatrixGame, ZetaMixture, expected_payoff};
use crate::seeds::{Fixed, fixed};
use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::BTreeMap;

/// The interaction strengths of appendix H.7.
pub const ZETAS: [f64; 5] = [0.0, 0.25, 0.5, 0.75, 1.0];

/// How much the measured quantity must differ between the ends of the ζ range to count
/// as rising (several times the sampling noise of a table entry at 4000 draws, ~0.008).
pub const RISE_MARGIN: f64 = 0.05;
/// Largest per-cell difference between the joint flow's and the dataset's tables (and
/// between their returns) that still counts as reproducing the data.
pub const REPRODUCE_TOLERANCE: f64 = 0.1;
/// Updates at the end of training whose distillation loss is averaged for the report.
const DISTILL_WINDOW: usize = 100;

#[derive(Clone, Debug, Serialize)]
pub struct Returns {
    pub dataset: f64,
    pub joint_flow: f64,
    pub macflow: f64,
}

/// Mutual information (nats) between the two agents' actions: 0 for a product table,
/// `ln 2 ≈ 0.693` for the fully coupled ζ = 0 and ζ = 1 datasets.
#[derive(Clone, Debug, Serialize)]
pub struct MutualInformation {
    pub dataset: f64,
    pub joint_flow: f64,
    pub macflow: f64,
}

/// Everything measured at one ζ.
#[derive(Clone, Debug, Serialize)]
pub struct ZetaResult {
    pub zeta: f64,
    /// Joint-action tables `[[p00, p01], [p10, p11]]`.
    pub dataset: [[f64; 2]; 2],
    pub joint_flow: [[f64; 2]; 2],
    /// The factorized one-step policies (MAC-Flow's deployed policies).
    pub macflow: [[f64; 2]; 2],
    /// Expected team reward of each table.
    pub returns: Returns,
    /// Exact W2 between the joint flow's and the factorized policies' empirical
    /// joint-action distributions (one-hot embedding).
    pub w2: f64,
    /// The smallest W2 from the joint flow's table that *any* product of two per-agent
    /// distributions reaches (grid search over both marginals, step 0.005): the mismatch
    /// no factorized policy can remove (≈ 0.911 for a fully coupled table, 0 for a product). Flipping agent 1's action maps the ζ table onto the
    /// 1−ζ one and products onto products, so this is symmetric in ζ ↔ 1−ζ up to how
    /// well the flow fits.
    pub w2_best_product: f64,
    /// Proposition 4.2's same-noise bound on `w2`: `sqrt(E_z ‖a_w(z) − a_φ(z)‖²)` over the
    /// deployed one-hot actions of the same draws.
    pub w2_coupling_bound: f64,
    /// The training distillation loss (the discrete form of eq. (9): cross-entropy against
    /// the flow's argmax), mean over the last updates, and its square root, which the
    /// training loop logs as `w2_upper_bound` (a bound in the continuous case only).
    pub distill_loss: f64,
    pub w2_upper_bound: f64,
    pub mutual_information: MutualInformation,
}

/// The paper's claims, each checked on this run (see the module docs).
#[derive(Clone, Debug, Serialize)]
pub struct PayoffOutcome {
    /// (a) At every ζ each cell of the joint flow's table is within
    /// [`REPRODUCE_TOLERANCE`] of the dataset's.
    pub joint_flow_reproduces_dataset: bool,
    /// (b) At every ζ the joint flow's return is within [`REPRODUCE_TOLERANCE`] of the
    /// dataset's.
    pub joint_flow_return_matches_dataset: bool,
    /// (b) Factorized return at the largest ζ above that at the smallest by [`RISE_MARGIN`].
    pub factorized_return_rises_with_zeta: bool,
    /// (c) W2 at the largest ζ above that at the smallest by [`RISE_MARGIN`].
    pub w2_rises_with_zeta: bool,
    /// What the measurements follow instead of ζ (see the module docs): W2 at the ζ whose
    /// dataset is closest to a product (least mutual information, ζ = 0.5) below W2 at
    /// both ends by [`RISE_MARGIN`]; `None` when that ζ is itself an end of the range.
    pub w2_lowest_where_the_data_factorizes: Option<bool>,
    /// Least-squares slope of W2 against ζ over all measured ζ (a trend figure, not a check).
    pub w2_slope: f64,
    /// Proposition 4.2 on the measured draws: `w2 ≤ w2_coupling_bound` at every ζ (holds
    /// by construction; a failure would mean a broken W2 estimator).
    pub w2_within_coupling_bound: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct PayoffReport {
    /// Keyed by ζ as written in [`ZETAS`] ("0", "0.25", ...).
    pub by_zeta: BTreeMap<String, ZetaResult>,
    pub outcome: PayoffOutcome,
    pub options: ExperimentOptions,
}

/// Exact 2-Wasserstein distance between two distributions on the joint actions of two
/// binary agents, `p[a0][a1]` and `q[a0][a1]`, with each joint action embedded as its two
/// concatenated one-hot vectors. Then `‖x − y‖² = 2·h(x, y)` with `h` the number of agents
/// whose actions differ, so `W2² = 2·W1_h`, and `h` is the shortest-path metric of the
/// 4-cycle 00 – 01 – 11 – 10 – 00. W1 under a graph metric is the cheapest flow on the
/// graph's edges that moves `p` onto `q`; on a cycle every such flow is the cumulative
/// imbalance `F_k = Σ_{j≤k} (p_j − q_j)` (in cycle order) minus one circulation `c`, so
/// `W1 = min_c Σ_k |F_k − c|`, attained at the median of the `F_k`.
pub fn w2_joint_binary(p: &[[f64; 2]; 2], q: &[[f64; 2]; 2]) -> f64 {
    let cycle = [(0, 0), (0, 1), (1, 1), (1, 0)];
    let mut acc = 0.0;
    let mut f: Vec<f64> = cycle
        .iter()
        .map(|&(a, b)| {
            acc += p[a][b] - q[a][b];
            acc
        })
        .collect();
    f.sort_by(f64::total_cmp);
    let c = f[1];
    let w1: f64 = f.iter().map(|x| (x - c).abs()).sum();
    (2.0 * w1).max(0.0).sqrt()
}

/// min over per-agent marginals (p0, p1) of W2(product, t), on a grid of step 1/200.
pub fn best_product_w2(t: &[[f64; 2]; 2]) -> f64 {
    const GRID: usize = 200;
    let mut best = f64::INFINITY;
    for i in 0..=GRID {
        for j in 0..=GRID {
            let (p0, p1) = (i as f64 / GRID as f64, j as f64 / GRID as f64);
            let product = [[(1.0 - p0) * (1.0 - p1), (1.0 - p0) * p1], [p0 * (1.0 - p1), p0 * p1]];
            best = best.min(w2_joint_binary(&product, t));
        }
    }
    best
}

/// Mutual information (nats) of a joint table.
pub fn mutual_information(t: &[[f64; 2]; 2]) -> f64 {
    let row = [t[0][0] + t[0][1], t[1][0] + t[1][1]];
    let col = [t[0][0] + t[1][0], t[0][1] + t[1][1]];
    let mut mi = 0.0;
    for a in 0..2 {
        for b in 0..2 {
            if t[a][b] > 0.0 {
                mi += t[a][b] * (t[a][b] / (row[a] * col[b])).ln();
            }
        }
    }
    mi.max(0.0)
}

/// ζ as a report key: "0", "0.25", "1".
fn key(zeta: f64) -> String {
    format!("{zeta}")
}

fn one_zeta(zeta: f64, opts: &ExperimentOptions) -> Result<ZetaResult> {
    let mut env = MatrixGame::payoff_game();
    let mut behaviour = ZetaMixture::new(zeta)?;
    let ds = collect(&mut env, &mut behaviour, opts.dataset_episodes, opts.seed, 1, |_, _| {})?;
    let sampler = DatasetSampler::new(&ds)?;
    let dataset = dataset_table(&ds, &sampler);
    let spec = env.spec().clone();
    let cfg = MacFlowConfig { hidden: opts.hidden.clone(), matmul: opts.matmul, ..MacFlowConfig::default() };
    let mut distill = Vec::with_capacity(opts.steps);
    let (algo, _) = train_macflow(cfg, opts, &spec, &sampler, |_, _, m| {
        distill.push(m["distill_loss"]);
        Ok(())
    })?;
    let tail = &distill[distill.len().saturating_sub(DISTILL_WINDOW)..];
    let distill_loss = tail.iter().sum::<f64>() / tail.len().max(1) as f64;
    let (flow_pairs, factorized_pairs, disagreements) = same_noise_draws(&algo, &env, opts)?;
    let joint_flow = table(flow_pairs.iter().copied());
    let macflow = table(factorized_pairs.iter().copied());
    Ok(ZetaResult {
        zeta,
        returns: Returns {
            dataset: expected_payoff(&dataset)?,
            joint_flow: expected_payoff(&joint_flow)?,
            macflow: expected_payoff(&macflow)?,
        },
        w2: w2_joint_binary(&joint_flow, &macflow),
        w2_best_product: best_product_w2(&joint_flow),
        // ‖one-hot difference‖² is 2 per disagreeing agent.
        w2_coupling_bound: (2.0 * disagreements).sqrt(),
        distill_loss,
        w2_upper_bound: distill_loss.max(0.0).sqrt(),
        mutual_information: MutualInformation {
            dataset: mutual_information(&dataset),
            joint_flow: mutual_information(&joint_flow),
            macflow: mutual_information(&macflow),
        },
        dataset,
        joint_flow,
        macflow,
    })
}

type Pairs = Vec<(usize, usize)>;

/// `opts.samples` joint actions of the flow and of the factorized policies from the same
/// noise draws, and the mean number of agents on which the two disagree.
fn same_noise_draws(
    algo: &MacFlow,
    env: &MatrixGame,
    opts: &ExperimentOptions,
) -> Result<(Pairs, Pairs, f64)> {
    let s = opts.samples;
    let obs = pad_observations(&env.observations(), 1).repeat(s);
    let mut rng = ChaCha8Rng::seed_from_u64(fixed(opts.seed, Fixed::ExperimentSampling));
    let z = normal(&mut rng, s * 2 * 2);
    let (flow, logits) = algo.joint_and_factorized(&obs, &z, s)?;
    let pairs = |v: &[f32]| -> Pairs { v.chunks(4).map(action_pair).collect() };
    let (f, w) = (pairs(&flow), pairs(&logits));
    let disagree =
        f.iter().zip(&w).map(|(x, y)| (x.0 != y.0) as usize + (x.1 != y.1) as usize).sum::<usize>();
    Ok((f, w, disagree as f64 / s.max(1) as f64))
}

/// Runs the experiment at the ζ values `zetas` (the paper's are [`ZETAS`]).
pub fn run_zetas(opts: &ExperimentOptions, zetas: &[f64]) -> Result<PayoffReport> {
    anyhow::ensure!(zetas.len() >= 2, "the payoff experiment compares at least two values of zeta");
    let results: Vec<ZetaResult> = zetas.iter().map(|&z| one_zeta(z, opts)).collect::<Result<_>>()?;
    let lo = results.iter().min_by(|a, b| a.zeta.total_cmp(&b.zeta)).expect("two or more");
    let hi = results.iter().max_by(|a, b| a.zeta.total_cmp(&b.zeta)).expect("two or more");
    let mean_z = results.iter().map(|r| r.zeta).sum::<f64>() / results.len() as f64;
    let mean_w = results.iter().map(|r| r.w2).sum::<f64>() / results.len() as f64;
    let cov: f64 = results.iter().map(|r| (r.zeta - mean_z) * (r.w2 - mean_w)).sum();
    let var: f64 = results.iter().map(|r| (r.zeta - mean_z).powi(2)).sum();
    let least_coupled = results
        .iter()
        .min_by(|a, b| a.mutual_information.dataset.total_cmp(&b.mutual_information.dataset))
        .expect("two or more");
    let interior = least_coupled.zeta != lo.zeta && least_coupled.zeta != hi.zeta;
    let outcome = PayoffOutcome {
        w2_lowest_where_the_data_factorizes: interior
            .then_some(lo.w2 > least_coupled.w2 + RISE_MARGIN && hi.w2 > least_coupled.w2 + RISE_MARGIN),
        joint_flow_reproduces_dataset: results.iter().all(|r| {
            r.joint_flow
                .iter()
                .flatten()
                .zip(r.dataset.iter().flatten())
                .all(|(a, b)| (a - b).abs() < REPRODUCE_TOLERANCE)
        }),
        joint_flow_return_matches_dataset: results
            .iter()
            .all(|r| (r.returns.joint_flow - r.returns.dataset).abs() < REPRODUCE_TOLERANCE),
        factorized_return_rises_with_zeta: hi.returns.macflow > lo.returns.macflow + RISE_MARGIN,
        w2_rises_with_zeta: hi.w2 > lo.w2 + RISE_MARGIN,
        w2_slope: if var > 0.0 { cov / var } else { 0.0 },
        w2_within_coupling_bound: results.iter().all(|r| r.w2 <= r.w2_coupling_bound + 1e-9),
    };
    Ok(PayoffReport {
        by_zeta: results.into_iter().map(|r| (key(r.zeta), r)).collect(),
        outcome,
        options: opts.clone(),
    })
}

pub fn run(opts: &ExperimentOptions) -> Result<PayoffReport> {
    run_zetas(opts, &ZETAS)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed form against exact optimal transport between equal-size atom sets
    /// (`lsap`, the assignment problem) for tables with masses in multiples of 1/20.
    #[test]
    fn w2_closed_form_matches_assignment() {
        let onehot_sq =
            |x: (usize, usize), y: (usize, usize)| 2.0 * ((x.0 != y.0) as u8 + (x.1 != y.1) as u8) as f64;
        let atoms = |c: [usize; 4]| -> Vec<(usize, usize)> {
            [(0, 0), (0, 1), (1, 0), (1, 1)]
                .iter()
                .zip(c)
                .flat_map(|(&p, k)| std::iter::repeat_n(p, k))
                .collect()
        };
        let cases = [
            ([10, 0, 0, 10], [0, 10, 10, 0]),
            ([5, 5, 5, 5], [10, 0, 0, 10]),
            ([1, 3, 7, 9], [9, 1, 2, 8]),
            ([0, 0, 0, 20], [20, 0, 0, 0]),
            ([4, 8, 8, 0], [4, 8, 8, 0]),
            ([2, 9, 0, 9], [6, 2, 11, 1]),
        ];
        for (p, q) in cases {
            let (xs, ys) = (atoms(p), atoms(q));
            let n = xs.len();
            let cost: Vec<f64> = xs.iter().flat_map(|&x| ys.iter().map(move |&y| onehot_sq(x, y))).collect();
            let (rows, cols) = lsap::solve(n, n, &cost, false).unwrap();
            let ot = rows.iter().zip(&cols).map(|(&r, &c)| cost[r * n + c]).sum::<f64>() / n as f64;
            let t = |c: [usize; 4]| {
                [[c[0] as f64 / 20.0, c[1] as f64 / 20.0], [c[2] as f64 / 20.0, c[3] as f64 / 20.0]]
            };
            let w2 = w2_joint_binary(&t(p), &t(q));
            assert!((w2 * w2 - ot).abs() < 1e-9, "{p:?} vs {q:?}: closed form {} vs OT {ot}", w2 * w2);
        }
    }

    #[test]
    fn best_product_is_zero_for_products_and_symmetric_in_zeta() {
        // A product table is its own best product.
        assert!(best_product_w2(&[[0.06, 0.14], [0.24, 0.56]]) < 1e-6);
        // ζ ↔ 1−ζ give the same irreducible mismatch; the uniform ζ = 0.5 table has none,
        // and the fully coupled ends the most (≈ 0.911: no product gets closer).
        let w = |z: f64| best_product_w2(&ZetaMixture::new(z).unwrap().table());
        assert!(w(0.5) < 1e-6);
        for (a, b) in [(0.0, 1.0), (0.25, 0.75)] {
            assert!((w(a) - w(b)).abs() < 1e-9, "zeta {a}: {} vs {b}: {}", w(a), w(b));
        }
        assert!(w(0.0) > 0.9 && w(0.25) > 0.1 && w(0.25) < w(0.0) - 0.1, "{} {}", w(0.0), w(0.25));
    }

    #[test]
    fn mutual_information_of_the_zeta_tables() {
        let ln2 = std::f64::consts::LN_2;
        for (zeta, want) in [(0.0, ln2), (0.5, 0.0), (1.0, ln2)] {
            let t = ZetaMixture::new(zeta).unwrap().table();
            assert!((mutual_information(&t) - want).abs() < 1e-12, "zeta {zeta}");
        }
    }
}
