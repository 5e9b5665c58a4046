//! MAC-Flow's hyperparameters: every field with its default (the paper's appendix G.4) and
//! the variants its ablations and the authors' released code switch to.
use crate::algo::EvalNoise;
use crate::algo::nets::Sharing;
use crate::nn::{AdamSettings, Matmul};
use anyhow::{Result, ensure};
use serde::{Deserialize, Serialize};

/// Where the flow BC of Stage I lives.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FlowKind {
    /// `v(t, o, x)` over the joint observation and joint action (the paper).
    #[default]
    Joint,
    /// One flow per agent on its own observation (ablation, appendix H.1).
    Individual,
}

/// How the value is factorized.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CriticKind {
    /// Individual critics Q_θi(o_i, a_i), Q_tot their mean (IGM with the mean mixer).
    #[default]
    Igm,
    /// One centralized critic Q(o, a) on the joint observation and action (ablation).
    Centralized,
}

/// Where the next actions of the TD target come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TdActions {
    /// Sampled from the joint flow by Euler integration (Algorithm 1, the paper).
    #[default]
    JointFlow,
    /// From the one-step policies (the authors' released code; one rollout cheaper).
    OneStep,
}

/// Which critic the Q term of the actor loss (eq. 9) evaluates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorQ {
    /// The critic after this update's critic step: Algorithm 1 read in order.
    #[default]
    Updated,
    /// The critic as it was when the update began, as in the authors' released code, which
    /// (like FQL) sums the flow BC, critic and actor losses of one parameter snapshot into
    /// one loss. The critic step and the flow BC + actor steps then share no parameters,
    /// and they run concurrently, one branch per core of the compute pool.
    Snapshot,
}

/// How the distillation term of eq. (9) is reduced over agents and action dimensions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistillReduction {
    /// Summed over agents and action dimensions, averaged over rows (eq. 9 as written).
    #[default]
    Sum,
    /// Averaged over rows, agents and action dimensions (the authors' released code's
    /// `jnp.mean`); for discrete actions, the cross-entropy averaged over agents. With
    /// N agents of A dimensions this is the `Sum` loss with α divided by N·A.
    Mean,
}

/// Every hyperparameter of MAC-Flow with the paper's defaults (appendix G.4, table of
/// hyperparameters).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MacFlowConfig {
    /// Hidden sizes of every network.
    pub hidden: Vec<usize>,
    /// LayerNorm in the flow and the one-step policies (off: FQL's default).
    pub actor_layer_norm: bool,
    /// LayerNorm in every critic (on: appendix G.4).
    pub critic_layer_norm: bool,
    /// Adam for the flow, the critics and the one-step policies (lr 3e-4, ε 1e-5).
    pub adam: AdamSettings,
    /// Discount γ of the TD target.
    pub discount: f64,
    /// Polyak coefficient of the target critics.
    pub tau: f64,
    /// BC distillation coefficient α of eq. (9).
    pub alpha: f64,
    /// Euler steps M of Algorithm 2.
    pub flow_steps: usize,
    /// Normalize the Q term by 1/mean|Q| (stop-gradient).
    pub normalize_q: bool,
    /// Joint flow (the paper) or per-agent flows (ablation, appendix H.1).
    pub flow: FlowKind,
    /// IGM critics with the mean mixer (the paper) or one centralized critic (ablation).
    pub critic: CriticKind,
    /// Where the TD target's next actions come from.
    pub td_actions: TdActions,
    /// Which critic the actor's Q term evaluates, and so the update's schedule.
    pub actor_q: ActorQ,
    /// Ablation switch: `false` drops the Q term of eq. (9) (pure distillation).
    pub q_max: bool,
    /// Ablation switch: `false` skips Stage II; the joint flow itself acts (centralized).
    pub distill: bool,
    /// The distillation term's reduction (`sum`: eq. 9; `mean`: the released code's).
    pub distill_reduction: DistillReduction,
    /// Offline batches as windows of this many consecutive transitions (the released code:
    /// 20); `None` samples i.i.d. rows (the paper).
    pub batch_window: Option<usize>,
    /// Matrix products of the Dense layers in training: `f32`, or `bf16` on the CPU's bf16
    /// engine, AMX or AVX-512 BF16 (f32 accumulation and f32 weights; f32 where it has
    /// neither).
    pub matmul: Matmul,
    /// The critics' products, if they differ from `matmul` (e.g. `f32` critics with `bf16`
    /// policies).
    pub critic_matmul: Option<Matmul>,
    /// One network shared by all agents with a one-hot id (default), or one per agent.
    pub sharing: Sharing,
    /// Discrete deployment: 0 takes the argmax, > 0 samples softmax(logits / T).
    pub temperature: f64,
    /// The noise inputs at evaluation: `fresh` at every step, `fixed` (one draw reused),
    /// or `zero`.
    pub eval_noise: EvalNoise,
}

impl Default for MacFlowConfig {
    fn default() -> Self {
        MacFlowConfig {
            hidden: vec![512, 512, 512, 512],
            actor_layer_norm: false,
            critic_layer_norm: true,
            adam: AdamSettings::default(),
            discount: 0.995,
            tau: 0.005,
            alpha: 3.0,
            flow_steps: 10,
            normalize_q: true,
            flow: FlowKind::Joint,
            critic: CriticKind::Igm,
            td_actions: TdActions::JointFlow,
            actor_q: ActorQ::Updated,
            q_max: true,
            distill: true,
            distill_reduction: DistillReduction::Sum,
            batch_window: None,
            matmul: Matmul::F32,
            critic_matmul: None,
            sharing: Sharing::Shared,
            temperature: 0.0,
            eval_noise: EvalNoise::Fresh,
        }
    }
}

impl MacFlowConfig {
    /// The authors' released code's choices (`agents/macflow.py`, `continuous_main.py`) where
    /// they differ from the paper's text: a shared per-agent flow with an agent id and `t`
    /// per agent, TD actions from the one-step policies, every loss on the pre-update
    /// snapshot, the distillation term averaged with α = 1 (MA-MuJoCo and MPE), Adam ε
    /// 1e-8, windows of 20 consecutive transitions, and one noise draw for evaluation.
    /// Kept as the paper's: the TD mask is the current row's terminal flag and windows mix
    /// no transitions across episode ends (docs/results.md lists the differences).
    pub fn released() -> Self {
        MacFlowConfig {
            flow: FlowKind::Individual,
            td_actions: TdActions::OneStep,
            actor_q: ActorQ::Snapshot,
            distill_reduction: DistillReduction::Mean,
            alpha: 1.0,
            adam: AdamSettings { eps: 1e-8, ..AdamSettings::default() },
            batch_window: Some(20),
            eval_noise: EvalNoise::Fixed,
            ..Self::default()
        }
    }

    /// The critics' matrix products.
    pub fn critic_matmul(&self) -> Matmul {
        self.critic_matmul.unwrap_or(self.matmul)
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            !self.hidden.is_empty() && self.hidden.iter().all(|&h| h > 0),
            "hidden sizes must be positive"
        );
        ensure!((0.0..=1.0).contains(&self.discount), "discount must be in [0, 1], got {}", self.discount);
        ensure!((0.0..=1.0).contains(&self.tau), "tau must be in [0, 1], got {}", self.tau);
        ensure!(self.alpha >= 0.0 && self.alpha.is_finite(), "alpha must be >= 0, got {}", self.alpha);
        ensure!(self.flow_steps >= 1, "flow_steps must be at least 1");
        ensure!(self.temperature >= 0.0, "temperature must be >= 0");
        ensure!(self.batch_window.is_none_or(|w| w >= 1), "batch_window must be at least 1");
        ensure!(
            self.distill || self.td_actions == TdActions::JointFlow,
            "td_actions = one_step needs distill = true"
        );
        Ok(())
    }
}
