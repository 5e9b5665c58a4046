//! The paper's didactic games (Section "Didactic Example" and the appendix toy studies)
//! and the scripted behaviour policies that write their offline datasets.
//!
//! * [`landmark`]: `landmark-<N>`, N agents covering N fixed landmarks in the plane, with
//!   the reward defined through the optimal (minimum total distance) assignment.
//! * [`matrix`]: `pure-coordination` and `payoff`, the two-agent binary game with team
//!   reward `(0,0) = 0`, `(0,1) = (1,0) = 1`, `(1,1) = 2`; the two ids differ only in
//!   their datasets (biased off-diagonal vs. the ζ-mixture).
//! * [`xor`]: `xor`, two agents with 1-d continuous actions and the non-separable reward
//!   `-a0 * a1`, maximal at the anti-aligned corners.
pub mod landmark;
pub mod matrix;
pub mod xor;

pub use landmark::{
    LANDMARK_EPISODE_STEPS, LANDMARK_MAX_AGENTS, LANDMARK_MIN_AGENTS, LANDMARK_STEP_SIZE, LandmarkCovering,
    LandmarkExpert, optimal_assignment,
};
pub use matrix::{BiasedCoordination, MatrixGame, ZetaMixture, expected_payoff, payoff};
pub use xor::{Xor, XorModes, xor_mode_masses, xor_reward};

use super::{BehaviourPolicy, MultiAgentEnv, RandomPolicy};
use anyhow::{Result, bail};

/// The fixed didactic ids (landmark takes any agent count: `landmark-<N>`).
pub const DIDACTIC_IDS: &[&str] = &["landmark-3", "pure-coordination", "payoff", "xor"];

/// Parses `landmark-<N>` into N; `None` when `id` is not a landmark id at all, an
/// error when it is one with a bad count.
pub fn parse_landmark_id(id: &str) -> Result<Option<usize>> {
    let Some(rest) = id.strip_prefix("landmark-") else {
        return Ok(None);
    };
    let n: usize =
        rest.parse().ok().filter(|n: &usize| n.to_string() == rest).ok_or_else(|| {
            anyhow::anyhow!("'{id}': expected landmark-<N> with N a plain decimal agent count")
        })?;
    if !(LANDMARK_MIN_AGENTS..=LANDMARK_MAX_AGENTS).contains(&n) {
        bail!(
            "'{id}': landmark covering takes {LANDMARK_MIN_AGENTS} to {LANDMARK_MAX_AGENTS} agents, got {n}"
        );
    }
    Ok(Some(n))
}

/// Builds a didactic env from its id; `Ok(None)` when the id is not a didactic one.
pub fn make(id: &str) -> Result<Option<Box<dyn MultiAgentEnv>>> {
    if let Some(n) = parse_landmark_id(id)? {
        return Ok(Some(Box::new(LandmarkCovering::new(n, 0)?)));
    }
    Ok(match id {
        "pure-coordination" => Some(Box::new(MatrixGame::pure_coordination())),
        "payoff" => Some(Box::new(MatrixGame::payoff_game())),
        "xor" => Some(Box::new(Xor::new())),
        _ => None,
    })
}

/// The behaviour policies of a didactic env by name; `Ok(None)` when `env_id` is not a
/// didactic id. Names: `random` for all; `expert` (landmark), `biased`
/// (pure-coordination), `zeta=<value in [0,1]>` (payoff), `modes` (xor).
pub fn behaviour_policy(env_id: &str, name: &str) -> Result<Option<Box<dyn BehaviourPolicy>>> {
    let landmark = parse_landmark_id(env_id)?.is_some();
    let valid: &[&str] = if landmark {
        &["random", "expert"]
    } else {
        match env_id {
            "pure-coordination" => &["random", "biased"],
            "payoff" => &["random", "zeta=<value in [0,1]>"],
            "xor" => &["random", "modes"],
            _ => return Ok(None),
        }
    };
    let policy: Box<dyn BehaviourPolicy> = match (env_id, name) {
        (_, "random") => Box::new(RandomPolicy),
        (_, "expert") if landmark => Box::new(LandmarkExpert::default()),
        ("pure-coordination", "biased") => Box::new(BiasedCoordination::default()),
        ("payoff", n) if n.starts_with("zeta=") => {
            let v = &n["zeta=".len()..];
            let zeta: f64 =
                v.parse().map_err(|_| anyhow::anyhow!("'{name}': zeta value '{v}' is not a number"))?;
            Box::new(ZetaMixture::new(zeta)?)
        }
        ("xor", "modes") => Box::new(XorModes::default()),
        _ => bail!("unknown behaviour policy '{name}' for env '{env_id}'; valid names: {}", valid.join(", ")),
    };
    Ok(Some(policy))
}

/// Standard-normal draw scaled by `sigma` (shared by the noisy generators).
pub(crate) fn gaussian(rng: &mut rand_chacha::ChaCha8Rng, sigma: f64) -> f64 {
    use rand::Rng;
    let z: f64 = rng.sample(rand_distr::StandardNormal);
    sigma * z
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn landmark_ids_parse() {
        assert_eq!(parse_landmark_id("landmark-3").unwrap(), Some(3));
        assert_eq!(parse_landmark_id("landmark-40").unwrap(), Some(40));
        assert_eq!(parse_landmark_id("xor").unwrap(), None);
        assert!(parse_landmark_id("landmark-2").is_err());
        assert!(parse_landmark_id("landmark-41").is_err());
        assert!(parse_landmark_id("landmark-x").is_err());
        assert!(parse_landmark_id("landmark-").is_err());
        assert!(parse_landmark_id("landmark-03").is_err());
        assert!(parse_landmark_id("landmark-+3").is_err());
    }

    #[test]
    fn make_builds_each_id() {
        for id in DIDACTIC_IDS.iter().copied().chain(["landmark-40"]) {
            let env = make(id).unwrap().unwrap();
            assert_eq!(env.spec().id, id);
        }
        assert!(make("halfcheetah-6x1").unwrap().is_none());
    }

    #[test]
    fn behaviour_policy_names() {
        for (env, name) in [
            ("landmark-5", "expert"),
            ("landmark-5", "random"),
            ("pure-coordination", "biased"),
            ("payoff", "zeta=0.25"),
            ("xor", "modes"),
            ("xor", "random"),
        ] {
            assert!(behaviour_policy(env, name).unwrap().is_some(), "{env} {name}");
        }
        assert!(behaviour_policy("halfcheetah-6x1", "random").unwrap().is_none());
        let err = behaviour_policy("xor", "expert").err().unwrap().to_string();
        assert!(err.contains("random, modes"), "{err}");
        assert!(behaviour_policy("payoff", "zeta=1.5").is_err());
        assert!(behaviour_policy("payoff", "zeta=abc").is_err());
        assert!(behaviour_policy("pure-coordination", "zeta=0.5").is_err());
        let d = behaviour_policy("payoff", "zeta=0.25").unwrap().unwrap().describe();
        assert!(d.contains("0.25"), "{d}");
    }
}

/// Episode bookkeeping shared by the one-step games (matrix game, XOR): `reset` starts
/// the episode, its single step ends it, and stepping outside an episode is an error.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct OneStepEpisode {
    started: bool,
    done: bool,
}

impl OneStepEpisode {
    pub(crate) fn begin(&mut self) {
        self.started = true;
        self.done = false;
    }

    pub(crate) fn check(&self, env: &str) -> Result<(), super::EnvError> {
        if !self.started {
            return Err(super::EnvError::NotReset { env: env.to_string() });
        }
        if self.done {
            return Err(super::EnvError::InvalidState {
                env: env.to_string(),
                reason: "the one-step episode is over; call reset()".into(),
            });
        }
        Ok(())
    }

    pub(crate) fn finish(&mut self) {
        self.done = true;
    }
}
