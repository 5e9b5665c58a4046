//! The payoff (appendix H.4) and landmark (section 4.3, appendix H.1) experiments at small
//! size, with their outcomes asserted.
use macflow::experiment::ExperimentOptions;
use macflow::experiment::landmark::{self, LandmarkSettings};
use macflow::experiment::payoff;

#[test]
fn payoff_flow_reproduces_every_mixture_and_w2_tracks_the_coupling() {
    let opts = ExperimentOptions {
        steps: 600,
        hidden: vec![64, 64],
        dataset_episodes: 2000,
        samples: 2000,
        ..Default::default()
    };
    let r = payoff::run_zetas(&opts, &[0.0, 0.5, 1.0]).unwrap();
    assert_eq!(r.by_zeta.keys().collect::<Vec<_>>(), ["0", "0.5", "1"]);
    let o = &r.outcome;
    // (a), (b): the joint flow reproduces the dataset, and its return, at every ζ ...
    assert!(o.joint_flow_reproduces_dataset && o.joint_flow_return_matches_dataset, "{:#?}", r.by_zeta);
    // ... (b) the factorized policies' return rises with ζ (more (1,1) data for the critic) ...
    assert!(o.factorized_return_rises_with_zeta, "{:#?}", r.by_zeta);
    // ... and Proposition 3.1 holds on the measured draws.
    assert!(o.w2_within_coupling_bound, "{:#?}", r.by_zeta);
    // (c) as measured: W2 follows how far the dataset is from a product (its mutual
    // information, ln 2 at both ends, 0 at ζ = 0.5), not ζ itself; the paper's "W2 rises
    // with ζ" is reported in `w2_rises_with_zeta`, not asserted (see the README).
    let w2 = |k: &str| r.by_zeta[k].w2;
    assert_eq!(o.w2_lowest_where_the_data_factorizes, Some(true), "W2 {} {} {}", w2("0"), w2("0.5"), w2("1"));
    assert!(
        w2("0") > w2("0.5") + 0.2 && w2("1") > w2("0.5") + 0.2,
        "W2 {} {} {}",
        w2("0"),
        w2("0.5"),
        w2("1")
    );
}

#[test]
fn w2_closed_form_on_extreme_tables() {
    // Fully coupled vs its anti-coupled mirror: every sample moves one agent (‖Δ‖² = 2).
    let d = [[0.5, 0.0], [0.0, 0.5]];
    let o = [[0.0, 0.5], [0.5, 0.0]];
    assert!((payoff::w2_joint_binary(&d, &o) - 2f64.sqrt()).abs() < 1e-12);
    // (0,0) to (1,1): both agents move (‖Δ‖² = 4).
    assert!(
        (payoff::w2_joint_binary(&[[1.0, 0.0], [0.0, 0.0]], &[[0.0, 0.0], [0.0, 1.0]]) - 2.0).abs() < 1e-12
    );
    assert_eq!(payoff::w2_joint_binary(&d, &d), 0.0);
}

#[test]
fn landmark_value_gap_stays_below_the_lipschitz_bound() {
    let opts = ExperimentOptions {
        steps: 200,
        hidden: vec![64, 64],
        dataset_episodes: landmark::DATASET_EPISODES,
        ..Default::default()
    };
    let settings = LandmarkSettings {
        agents: vec![3, 5],
        checkpoint_every: 50,
        eval_states: 16,
        noise_draws: 8,
        rollout_episodes: 1,
    };
    let r = landmark::run_with(&opts, &settings).unwrap();
    assert_eq!(r.by_agents.keys().collect::<Vec<_>>(), ["3", "5"]);
    for (n, run) in &r.by_agents {
        let steps: Vec<usize> = run.checkpoints.iter().map(|c| c.step).collect();
        assert_eq!(steps, [50, 100, 150, 200], "N = {n}");
        for c in &run.checkpoints {
            assert!(c.gap.is_finite() && c.l_q > 0.0 && c.distill_loss > 0.0, "N = {n}: {c:?}");
            // The chain of Proposition 3.2 at every checkpoint: gap ≤ L_Q·W2 ≤ L_Q·sqrt(D).
            assert!(c.gap <= c.bound, "N = {n}: {c:?}");
            assert!(c.bound_w2 <= c.bound + 1e-9, "N = {n}: W2 above its coupling bound {c:?}");
        }
        let o = &run.outcome;
        assert!(o.gap_below_bound_at_every_checkpoint && o.l_q_dominates_secants, "N = {n}: {o:?}");
        // Not asserted: whether the distillation loss falls over training (it rises at the
        // full size as the flow learns the multi-modal expert; see the README).
        assert!(o.gap_w2_correlation.abs() <= 1.0 + 1e-9);
    }
    assert!(r.method["l_q"].contains("grad_a Q_tot"));
}
