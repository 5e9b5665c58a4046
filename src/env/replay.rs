//! `macflow env replay`: put an environment in a given state, step it through given
//! actions, and report what it returns. The parity tests replay trajectories recorded
//! from the reference Python packages through the same function.
//!
//! Input (JSON): MA-MuJoCo `{"qpos": [...], "qvel": [...], "actions": [[[..] per agent] per step]}`;
//! MPE Spread `{"agent_pos": [[x, y]..], "agent_vel": [..], "landmark_pos": [..], "actions": [..]}`
//! (an action is a list of numbers for continuous spaces, an integer for discrete ones).
//! Output: `{"initial": {"obs", "state"}, "steps": [{"obs", "state", "rewards", "terminated", "truncated"}]}`,
//! stopping after a step that terminates or truncates.
use super::{Action, ActionSpace, EnvOptions, MultiAgentEnv};
use anyhow::{Context, Result, bail};
use serde::Serialize;
use serde_json::Value;

#[derive(Debug, Serialize, PartialEq)]
pub struct StepRecord {
    pub obs: Vec<Vec<f64>>,
    pub state: Vec<f64>,
    pub rewards: Vec<f64>,
    pub terminated: bool,
    pub truncated: bool,
}

#[derive(Debug, Serialize, PartialEq)]
pub struct Initial {
    pub obs: Vec<Vec<f64>>,
    pub state: Vec<f64>,
}

#[derive(Debug, Serialize, PartialEq)]
pub struct ReplayOutput {
    pub initial: Initial,
    pub steps: Vec<StepRecord>,
}

fn field<'a>(input: &'a Value, name: &str) -> Result<&'a Value> {
    input.get(name).with_context(|| format!("input has no field \"{name}\""))
}

fn numbers(v: &Value, what: &str) -> Result<Vec<f64>> {
    let arr = v.as_array().with_context(|| format!("{what} must be a list of numbers"))?;
    arr.iter()
        .enumerate()
        .map(|(i, x)| x.as_f64().with_context(|| format!("{what}[{i}] is not a number")))
        .collect()
}

/// Parses one step's joint action against the env's action spaces.
pub fn parse_joint_action(v: &Value, env: &dyn MultiAgentEnv, what: &str) -> Result<Vec<Action>> {
    let per_agent =
        v.as_array().with_context(|| format!("{what} must be a list with one action per agent"))?;
    let spec = env.spec();
    if per_agent.len() != spec.n_agents() {
        bail!("{what} has {} agent actions, {} expects {}", per_agent.len(), spec.id, spec.n_agents());
    }
    per_agent
        .iter()
        .zip(&spec.agents)
        .enumerate()
        .map(|(i, (a, agent))| {
            Ok(match agent.action {
                ActionSpace::Continuous { .. } => Action::Continuous(numbers(a, &format!("{what}[{i}]"))?),
                ActionSpace::Discrete { .. } => Action::Discrete(
                    a.as_u64().with_context(|| format!("{what}[{i}] must be a non-negative integer"))?
                        as usize,
                ),
            })
        })
        .collect()
}

/// Builds `env_id`, sets the state given in `input`, and replays its actions.
pub fn replay(env_id: &str, opts: &EnvOptions, input: &Value) -> Result<ReplayOutput> {
    let mut env: Box<dyn MultiAgentEnv> = match env_id.split('-').next().unwrap_or("") {
        "halfcheetah" | "hopper" | "ant" => {
            let mut e = super::mamujoco::MaMuJoCo::new(env_id, opts.agent_obsk)?;
            let qpos = numbers(field(input, "qpos")?, "qpos")?;
            let qvel = numbers(field(input, "qvel")?, "qvel")?;
            e.set_state(&qpos, &qvel)?;
            Box::new(e)
        }
        "mpe" => {
            let mut e = match env_id {
                "mpe-spread" => super::mpe::Spread::new(true),
                "mpe-spread-discrete" => super::mpe::Spread::new(false),
                _ => bail!("unknown MPE id '{env_id}' (known: mpe-spread, mpe-spread-discrete)"),
            };
            let state = super::mpe::SpreadState {
                agent_pos: serde_json::from_value(field(input, "agent_pos")?.clone()).context("agent_pos")?,
                agent_vel: serde_json::from_value(field(input, "agent_vel")?.clone()).context("agent_vel")?,
                landmark_pos: serde_json::from_value(field(input, "landmark_pos")?.clone())
                    .context("landmark_pos")?,
            };
            e.set_state(&state)?;
            Box::new(e)
        }
        _ => bail!("replay supports MA-MuJoCo and MPE Spread ids, not '{env_id}'"),
    };
    run(env.as_mut(), field(input, "actions")?)
}

fn run(env: &mut dyn MultiAgentEnv, actions: &Value) -> Result<ReplayOutput> {
    let initial = Initial { obs: env.observations(), state: env.state() };
    let steps_in = actions.as_array().context("\"actions\" must be a list with one joint action per step")?;
    let mut steps = Vec::new();
    for (t, a) in steps_in.iter().enumerate() {
        let joint = parse_joint_action(a, env, &format!("actions[{t}]"))?;
        let s = env.step(&joint).with_context(|| format!("step {t}"))?;
        let done = s.terminated || s.truncated;
        steps.push(StepRecord {
            state: env.state(),
            obs: s.obs,
            rewards: s.rewards,
            terminated: s.terminated,
            truncated: s.truncated,
        });
        if done {
            break;
        }
    }
    Ok(ReplayOutput { initial, steps })
}
