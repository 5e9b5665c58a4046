//! The generative and BC learners (MAC-Flow, MA-FQL, Flow BC, Diffusion BC, BC) model
//! continuous actions in `[-1, 1]`: flows and denoisers are clipped there. An env whose
//! boxes lie elsewhere (MPE Spread's `[0, 1]`) gets them through [`UnitBox`]: the learner
//! is built for the env with every box made `[-1, 1]`, each batch's actions are mapped
//! into those units before its update (`u = (a − mid) / half`, per agent and entry), and
//! its actions are mapped back (`a = mid + half · u`) when it acts. The deployed actors
//! ([`super::deploy::AgentPolicy`]) map their outputs onto the box the same way, so the
//! runtime needs nothing else. [`super::make`] wraps only where a box differs from
//! `[-1, 1]`; there the maps would be the identity.
use super::nets::ActionBox;
use super::{Algorithm, EvalNoise, Metrics, deploy};
use crate::data::batch::Batch;
use crate::env::{Action, ActionSpace, EnvSpec};
use anyhow::Result;
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// `spec` with every continuous box made `[-1, 1]`, or `None` where they all are already
/// (or the actions are discrete).
pub fn unit_spec(spec: &EnvSpec) -> Option<EnvSpec> {
    let off_unit = |a: &ActionSpace| matches!(a, ActionSpace::Continuous { low, high, .. } if (*low, *high) != (-1.0, 1.0));
    if spec.is_discrete() || !spec.agents.iter().any(|a| off_unit(&a.action)) {
        return None;
    }
    let mut unit = spec.clone();
    for agent in &mut unit.agents {
        if let ActionSpace::Continuous { low, high, .. } = &mut agent.action {
            (*low, *high) = (-1.0, 1.0);
        }
    }
    Some(unit)
}

/// A learner in `[-1, 1]` units on an env with other boxes.
pub struct UnitBox {
    inner: Box<dyn Algorithm>,
    /// The env's own spec (the inner learner has [`unit_spec`]'s).
    spec: EnvSpec,
    boxes: ActionBox,
}

impl UnitBox {
    /// `inner` must have been built for [`unit_spec`]`(spec)`.
    pub fn new(inner: Box<dyn Algorithm>, spec: &EnvSpec) -> Result<Self> {
        let boxes = ActionBox::of(spec, inner.name())?;
        Ok(UnitBox { inner, spec: spec.clone(), boxes })
    }

    /// An action in `[-1, 1]` units of agent `agent` in the env's.
    fn to_env(&self, agent: usize, action: Action) -> Action {
        let a = self.spec.max_action_width();
        match action {
            Action::Continuous(u) => Action::Continuous(
                u.iter().enumerate().map(|(j, &x)| self.boxes.to_env(agent, a, j, x as f32) as f64).collect(),
            ),
            discrete => discrete,
        }
    }
}

impl Algorithm for UnitBox {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn update(&mut self, batch: &Batch, rng: &mut ChaCha8Rng) -> Result<Metrics> {
        let unit = Batch {
            actions: self.boxes.normalize(&batch.actions),
            next_actions: batch.next_actions.as_ref().map(|a| self.boxes.normalize(a)),
            ..batch.clone()
        };
        self.inner.update(&unit, rng)
    }

    fn act(&self, agent: usize, obs: &[f32], noise: &[f32], legal: Option<&[bool]>) -> Result<Action> {
        Ok(self.to_env(agent, self.inner.act(agent, obs, noise, legal)?))
    }

    fn act_all(
        &self,
        obs: &[Vec<f64>],
        legal: &[Option<Vec<bool>>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Action>> {
        let unit = self.inner.act_all(obs, legal, rng)?;
        Ok(unit.into_iter().enumerate().map(|(i, a)| self.to_env(i, a)).collect())
    }

    fn noise_dim(&self, agent: usize) -> usize {
        self.inner.noise_dim(agent)
    }

    fn save(&self, path: &Path) -> Result<()> {
        self.inner.save(path)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        self.inner.load(path)
    }

    fn optimizers(&self) -> Vec<&crate::nn::Adam> {
        self.inner.optimizers()
    }

    fn optimizers_mut(&mut self) -> Vec<&mut crate::nn::Adam> {
        self.inner.optimizers_mut()
    }

    fn resume_at(&mut self, updates: u64) {
        self.inner.resume_at(updates)
    }

    fn set_exploration(&mut self, on: bool) {
        self.inner.set_exploration(on)
    }

    fn eval_noise(&self) -> EvalNoise {
        self.inner.eval_noise()
    }

    fn batch_window(&self) -> Option<usize> {
        self.inner.batch_window()
    }

    fn needs_next_actions(&self) -> bool {
        self.inner.needs_next_actions()
    }

    fn deployed_weights(&self) -> Result<deploy::DeployedWeights> {
        self.inner.deployed_weights()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::deploy::AgentPolicy;
    use crate::algo::make;
    use crate::algo::nets::normal;
    use crate::data::Dims;
    use crate::env::{EnvOptions, make_env};
    use rand::SeedableRng;

    /// A batch on `spec` whose every row is the joint observation `obs` and whose every
    /// action entry is `action` (terminal rows, no reward).
    fn constant_batch(spec: &EnvSpec, obs: &[Vec<f64>], action: f32) -> Batch {
        let (b, n, o, a) = (64, spec.n_agents(), spec.max_obs_dim(), spec.max_action_width());
        let row: Vec<f32> =
            obs.iter().flat_map(|oi| (0..o).map(|d| oi.get(d).map_or(0.0, |&x| x as f32))).collect();
        Batch {
            size: b,
            dims: Dims { t: 0, n, o, a, s: spec.state_dim, k: 0 },
            obs: row.repeat(b),
            actions: vec![action; b * n * a],
            rewards: vec![0.0; b * n],
            next_obs: vec![0.0; b * n * o],
            terminal: vec![1.0; b],
            next_actions: None,
            legal: None,
            next_legal: None,
        }
    }

    #[test]
    fn learners_in_unit_units_act_and_deploy_in_the_envs_box() {
        let hopper = make_env("hopper-3x1", &EnvOptions::default()).unwrap();
        assert!(unit_spec(hopper.spec()).is_none(), "[-1, 1] boxes are not wrapped");
        let mut env = make_env("mpe-spread", &EnvOptions::default()).unwrap();
        let spec = env.spec().clone();
        let unit = unit_spec(&spec).unwrap();
        assert!(
            unit.agents
                .iter()
                .all(|a| matches!(a.action, ActionSpace::Continuous { low: -1.0, high: 1.0, .. }))
        );
        let obs = env.reset(5);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        // Every data action is 0.8 in [0, 1]: 0.6 in the learner's units. BC learns that
        // and acts 0.8; without the map into the learner's units it would act 0.9.
        let batch = constant_batch(&spec, &obs, 0.8);
        for (name, updates, tolerance) in [("bc", 1000, 0.02), ("macflow", 20, 1.0)] {
            let mut algo = make(
                name,
                &spec,
                crate::nn::DeviceKind::Flex,
                0,
                Some(&serde_json::json!({"hidden": [32, 32]})),
            )
            .unwrap();
            for _ in 0..updates {
                algo.update(&batch, &mut rng).unwrap();
            }
            let w = algo.deployed_weights().unwrap();
            for (agent, obs_i) in obs.iter().enumerate() {
                let o: Vec<f32> = obs_i.iter().map(|&x| x as f32).collect();
                let mut policy = AgentPolicy::new(&w.spec, &spec, agent).unwrap();
                let got = policy.act(&w.flat, &o, None, &mut ChaCha8Rng::seed_from_u64(11)).unwrap();
                let noise = normal(&mut ChaCha8Rng::seed_from_u64(11), algo.noise_dim(agent));
                let (Action::Continuous(deployed), Action::Continuous(acted)) =
                    (got, algo.act(agent, &o, &noise, None).unwrap())
                else {
                    unreachable!("continuous")
                };
                for (d, x) in deployed.iter().zip(&acted) {
                    assert!((0.0..=1.0).contains(x), "{name}: {acted:?} outside [0, 1]");
                    assert!(
                        (d - x).abs() < 1e-5,
                        "{name}, agent {agent}: deployed {deployed:?}, acted {acted:?}"
                    );
                    assert!((x - 0.8).abs() < tolerance, "{name}, agent {agent}: {acted:?}");
                }
            }
        }
    }
}
