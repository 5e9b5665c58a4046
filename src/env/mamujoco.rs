//! MA-MuJoCo with the semantics of Gymnasium-Robotics 1.4.2 `mamujoco_v1` over
//! Gymnasium 1.4.0 `HalfCheetah-v5`, `Hopper-v5`, `Ant-v5` (MuJoCo 3.17.0, the
//! standard MJCF models from the Gymnasium wheel).
//!
//! The robot is a graph of joints (`Node`s joined by hyper-edges); each agent owns
//! a partition of the joints and acts on their actuators. Agent observations follow
//! `obsk.build_obs`: for depth `d = 0..=k` the joints at graph distance `d` (sorted by
//! label) contribute the categories of `local_categories[d]`, then the global
//! root joints contribute `qpos` and `qvel`. The global state is the single-agent v5
//! observation. Rewards are shared; termination is the v5 health check and episodes
//! are truncated after 1000 steps. `tests/parity_mamujoco.rs` replays trajectories
//! recorded from the Python packages and matches them to 1e-6 relative.
use super::{Action, ActionSpace, AgentSpec, EnvError, EnvSpec, MultiAgentEnv, Step, validate_actions};
use anyhow::{Context, Result, bail};
use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use std::collections::BTreeSet;

pub const MAX_EPISODE_STEPS: usize = 1000;

/// A `qpos`/`qvel` address in Python's convention: negative counts from the end.
type Addr = isize;

/// Which robot, with its v5 constants.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Robot {
    HalfCheetah,
    Hopper,
    Ant,
}

impl Robot {
    fn xml(self) -> &'static str {
        match self {
            Robot::HalfCheetah => {
                include_str!(concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/third_party/gymnasium/assets/half_cheetah.xml"
                ))
            }
            Robot::Hopper => {
                include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/third_party/gymnasium/assets/hopper.xml"))
            }
            Robot::Ant => {
                include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/third_party/gymnasium/assets/ant.xml"))
            }
        }
    }
    pub fn frame_skip(self) -> usize {
        match self {
            Robot::Hopper => 4,
            Robot::HalfCheetah | Robot::Ant => 5,
        }
    }
    fn reset_noise_scale(self) -> f64 {
        match self {
            Robot::Hopper => 5e-3,
            Robot::HalfCheetah | Robot::Ant => 0.1,
        }
    }
    fn ctrl_cost_weight(self) -> f64 {
        match self {
            Robot::HalfCheetah => 0.1,
            Robot::Hopper => 1e-3,
            Robot::Ant => 0.5,
        }
    }
    /// Local observation categories per depth (`_generate_local_categories`).
    fn categories(self, depth: usize) -> &'static [Category] {
        match (self, depth) {
            (Robot::Ant, 0) => &[Category::Qpos, Category::Qvel, Category::CfrcExt],
            (_, 0) => &[Category::Qpos, Category::Qvel],
            _ => &[Category::Qpos],
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Category {
    Qpos,
    Qvel,
    CfrcExt,
}

/// How a node reads a category (the `extra_obs` overrides of `obsk.py`).
#[derive(Clone, Copy, Debug)]
enum Read {
    /// `data.<cat>[addr]`.
    At(Addr),
    /// `clip(data.<cat>[addr], -c, c)`.
    ClippedAt(Addr, f64),
    /// `data.<cat>[a..b]`.
    Range(usize, usize),
    /// Observes nothing (Gymnasium excludes the root x position).
    Nothing,
}

/// One joint of the robot graph.
#[derive(Clone, Debug)]
struct Node {
    label: &'static str,
    qpos: Read,
    qvel: Read,
    act: Option<usize>,
    /// Bodies whose `cfrc_ext` (clipped to [-1, 1]) the node observes.
    bodies: &'static [usize],
}

fn joint(label: &'static str, addr: Addr, act: usize) -> Node {
    Node { label, qpos: Read::At(addr), qvel: Read::At(addr), act: Some(act), bodies: &[] }
}

/// The robot graph of `get_parts_and_edges`: nodes, hyper-edges (as node index
/// lists), global nodes, and the agent partitions (node indices in action order).
struct Graph {
    nodes: Vec<Node>,
    edges: Vec<Vec<usize>>,
    globals: Vec<Node>,
    parts: Vec<Vec<usize>>,
}

fn graph(robot: Robot, conf: &str) -> Result<Graph> {
    let g = match robot {
        Robot::HalfCheetah => {
            // bthigh bshin bfoot fthigh fshin ffoot
            let nodes = vec![
                joint("bthigh", -6, 0),
                joint("bshin", -5, 1),
                joint("bfoot", -4, 2),
                joint("fthigh", -3, 3),
                joint("fshin", -2, 4),
                joint("ffoot", -1, 5),
            ];
            let edges = vec![vec![2, 1], vec![1, 0], vec![0, 3], vec![3, 4], vec![4, 5]];
            let globals = vec![
                Node { label: "root_x", qpos: Read::Nothing, qvel: Read::At(0), act: None, bodies: &[] },
                Node { label: "root_z", qpos: Read::At(1), qvel: Read::At(1), act: None, bodies: &[] },
                Node { label: "root_y", qpos: Read::At(2), qvel: Read::At(2), act: None, bodies: &[] },
            ];
            let parts = match conf {
                "6x1" => (0..6).map(|i| vec![i]).collect(),
                "2x3" => vec![vec![0, 1, 2], vec![3, 4, 5]],
                _ => bail!("unknown HalfCheetah partition '{conf}' (known: 6x1, 2x3)"),
            };
            Graph { nodes, edges, globals, parts }
        }
        Robot::Hopper => {
            let clipped = |label, addr, act| Node {
                label,
                qpos: Read::At(addr),
                qvel: Read::ClippedAt(addr, 10.0),
                act: Some(act),
                bodies: &[],
            };
            let nodes = vec![
                clipped("thigh_joint", -3, 0),
                clipped("leg_joint", -2, 1),
                clipped("foot_joint", -1, 2),
            ];
            let edges = vec![vec![2, 1], vec![1, 0]];
            let globals = vec![
                Node {
                    label: "root_x",
                    qpos: Read::Nothing,
                    qvel: Read::ClippedAt(0, 10.0),
                    act: None,
                    bodies: &[],
                },
                Node {
                    label: "root_z",
                    qpos: Read::At(1),
                    qvel: Read::ClippedAt(1, 10.0),
                    act: None,
                    bodies: &[],
                },
                Node {
                    label: "root_y",
                    qpos: Read::At(2),
                    qvel: Read::ClippedAt(2, 10.0),
                    act: None,
                    bodies: &[],
                },
            ];
            let parts = match conf {
                "3x1" => (0..3).map(|i| vec![i]).collect(),
                _ => bail!("unknown Hopper partition '{conf}' (known: 3x1)"),
            };
            Graph { nodes, edges, globals, parts }
        }
        Robot::Ant => {
            // Body ids of ant.xml: 1 torso, then per leg: leg, aux, ankle.
            let leg = |label, addr, act, bodies| Node {
                label,
                qpos: Read::At(addr),
                qvel: Read::At(addr),
                act: Some(act),
                bodies,
            };
            let nodes = vec![
                leg("hip1", -8, 2, &[1, 2]),
                leg("ankle1", -7, 3, &[2, 3, 4]),
                leg("hip2", -6, 4, &[1, 5]),
                leg("ankle2", -5, 5, &[5, 6, 7]),
                leg("hip3", -4, 6, &[1, 8]),
                leg("ankle3", -3, 7, &[8, 9, 10]),
                leg("hip4", -2, 0, &[1, 11]),
                leg("ankle4", -1, 1, &[11, 12, 13]),
            ];
            let edges = vec![vec![7, 6], vec![1, 0], vec![3, 2], vec![5, 4], vec![6, 0, 2, 4]];
            let globals = vec![Node {
                label: "root",
                qpos: Read::Range(2, 7),
                qvel: Read::Range(0, 6),
                act: None,
                bodies: &[],
            }];
            let parts = match conf {
                "2x4" => vec![vec![0, 1, 2, 3], vec![4, 5, 6, 7]],
                "2x4d" => vec![vec![0, 1, 6, 7], vec![2, 3, 4, 5]],
                "4x2" => vec![vec![0, 1], vec![2, 3], vec![4, 5], vec![6, 7]],
                _ => bail!("unknown Ant partition '{conf}' (known: 2x4, 2x4d, 4x2)"),
            };
            Graph { nodes, edges, globals, parts }
        }
    };
    Ok(g)
}

/// `get_joints_at_kdist`: the nodes at each graph distance `0..=k` from a partition,
/// each level sorted by label.
fn joints_at_kdist(g: &Graph, part: &[usize], k: usize) -> Vec<Vec<usize>> {
    let by_label = |mut v: Vec<usize>| {
        v.sort_by_key(|&i| g.nodes[i].label);
        v
    };
    let mut explored: BTreeSet<usize> = part.iter().copied().collect();
    let mut frontier = explored.clone();
    let mut levels = vec![by_label(part.to_vec())];
    for _ in 0..k {
        let mut next = BTreeSet::new();
        for &n in &frontier {
            for e in g.edges.iter().filter(|e| e.contains(&n)) {
                next.extend(e.iter().copied().filter(|&m| m != n));
            }
        }
        let new: BTreeSet<usize> = next.difference(&explored).copied().collect();
        explored.extend(new.iter().copied());
        levels.push(by_label(new.iter().copied().collect()));
        frontier = new;
    }
    levels
}

/// One reading of the agent observation: which data array, where, and how.
#[derive(Clone, Copy, Debug)]
enum Source {
    Qpos(Read),
    Qvel(Read),
    /// `clip(cfrc_ext[body], -1, 1)` (six values).
    Cfrc(usize),
}

fn read_len(r: Read) -> usize {
    match r {
        Read::At(_) | Read::ClippedAt(..) => 1,
        Read::Range(a, b) => b - a,
        Read::Nothing => 0,
    }
}

/// The observation program of one agent (`build_obs`), resolved once at construction.
fn observation_program(robot: Robot, g: &Graph, part: &[usize], k: usize) -> Vec<Source> {
    let mut program = Vec::new();
    let mut seen_bodies = BTreeSet::new();
    for (depth, level) in joints_at_kdist(g, part, k).iter().enumerate() {
        for &n in level {
            let node = &g.nodes[n];
            for cat in robot.categories(depth) {
                match cat {
                    Category::Qpos => program.push(Source::Qpos(node.qpos)),
                    Category::Qvel => program.push(Source::Qvel(node.qvel)),
                    Category::CfrcExt => {
                        for &b in node.bodies {
                            if seen_bodies.insert(b) {
                                program.push(Source::Cfrc(b));
                            }
                        }
                    }
                }
            }
        }
    }
    for node in &g.globals {
        program.push(Source::Qpos(node.qpos));
    }
    for node in &g.globals {
        program.push(Source::Qvel(node.qvel));
    }
    program
}

fn program_len(program: &[Source]) -> usize {
    program
        .iter()
        .map(|s| match s {
            Source::Qpos(r) | Source::Qvel(r) => read_len(*r),
            Source::Cfrc(_) => 6,
        })
        .sum()
}

/// A factorized MuJoCo robot.
pub struct MaMuJoCo {
    robot: Robot,
    spec: EnvSpec,
    data: MjData<Box<MjModel>>,
    programs: Vec<Vec<Source>>,
    /// Per agent, the global actuator index of each local action.
    act_map: Vec<Vec<usize>>,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    dt: f64,
    elapsed: usize,
    ctrl: Vec<f64>,
}

impl MaMuJoCo {
    /// `id` is one of `halfcheetah-6x1`, `halfcheetah-2x3`, `hopper-3x1`, `ant-2x4`,
    /// `ant-2x4d`, `ant-4x2`; `agent_obsk` is the observation depth k.
    pub fn new(id: &str, agent_obsk: usize) -> Result<Self> {
        let (name, conf) =
            id.split_once('-').with_context(|| format!("'{id}' is not <robot>-<partition>"))?;
        let robot = match name {
            "halfcheetah" => Robot::HalfCheetah,
            "hopper" => Robot::Hopper,
            "ant" => Robot::Ant,
            _ => bail!("unknown MA-MuJoCo robot '{name}' in '{id}' (known: halfcheetah, hopper, ant)"),
        };
        let g = graph(robot, conf)?;
        install_warning_handler();
        let model = MjModel::from_xml_string(robot.xml())
            .map_err(|e| anyhow::anyhow!("MuJoCo could not load the {name} model: {e}"))?;
        let (nq, nv) = (model.ffi().nq as usize, model.ffi().nv as usize);
        let dt = model.opt().timestep * robot.frame_skip() as f64;
        let init_qpos = model.qpos0().to_vec();
        let data = MjData::new(Box::new(model));
        let init_qvel = data.qvel().to_vec();
        let resolve = |r: Read| match r {
            Read::At(a) => Read::At(if a < 0 { a + nq as isize } else { a }),
            Read::ClippedAt(a, c) => Read::ClippedAt(if a < 0 { a + nq as isize } else { a }, c),
            other => other,
        };
        let resolve_v = |r: Read| match r {
            Read::At(a) => Read::At(if a < 0 { a + nv as isize } else { a }),
            Read::ClippedAt(a, c) => Read::ClippedAt(if a < 0 { a + nv as isize } else { a }, c),
            other => other,
        };
        let programs: Vec<Vec<Source>> = g
            .parts
            .iter()
            .map(|p| {
                observation_program(robot, &g, p, agent_obsk)
                    .into_iter()
                    .map(|s| match s {
                        Source::Qpos(r) => Source::Qpos(resolve(r)),
                        Source::Qvel(r) => Source::Qvel(resolve_v(r)),
                        c => c,
                    })
                    .collect()
            })
            .collect();
        let act_map: Vec<Vec<usize>> = g
            .parts
            .iter()
            .map(|p| p.iter().map(|&n| g.nodes[n].act.expect("partition nodes act")).collect())
            .collect();
        let agents = programs
            .iter()
            .zip(&act_map)
            .map(|(prog, acts)| AgentSpec {
                obs_dim: program_len(prog),
                action: ActionSpace::Continuous { dim: acts.len(), low: -1.0, high: 1.0 },
            })
            .collect();
        let partition = g
            .parts
            .iter()
            .map(|p| p.iter().map(|&n| g.nodes[n].label).collect::<Vec<_>>().join(","))
            .collect();
        let state_dim = match robot {
            Robot::HalfCheetah | Robot::Hopper => nq - 1 + nv,
            Robot::Ant => nq - 2 + nv + 6 * (data.model().ffi().nbody as usize - 1),
        };
        let nu = data.model().ffi().nu as usize;
        let spec = EnvSpec {
            id: id.to_string(),
            partition,
            agents,
            state_dim,
            max_episode_steps: MAX_EPISODE_STEPS,
        };
        let mut env = MaMuJoCo {
            robot,
            spec,
            data,
            programs,
            act_map,
            init_qpos,
            init_qvel,
            dt,
            elapsed: 0,
            ctrl: vec![0.0; nu],
        };
        let (q, v) = (env.init_qpos.clone(), env.init_qvel.clone());
        env.set_state(&q, &v)?;
        Ok(env)
    }

    pub fn robot(&self) -> Robot {
        self.robot
    }

    /// Gymnasium's `reset` + `set_state`: reset the data, set `qpos`/`qvel`, run
    /// `mj_forward`; the episode restarts at step 0.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), EnvError> {
        let (nq, nv) = (self.init_qpos.len(), self.init_qvel.len());
        let bad = |reason: String| EnvError::InvalidState { env: self.spec.id.clone(), reason };
        if qpos.len() != nq || qvel.len() != nv {
            return Err(bad(format!(
                "qpos/qvel have lengths {}/{}, expected {nq}/{nv}",
                qpos.len(),
                qvel.len()
            )));
        }
        if let Some(i) = qpos.iter().chain(qvel).position(|x| !x.is_finite()) {
            return Err(bad(format!("element {i} of qpos++qvel is not finite")));
        }
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.elapsed = 0;
        Ok(())
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// The global MuJoCo control vector for a (valid) joint action.
    pub fn joint_to_ctrl(&self, actions: &[Action]) -> Vec<f64> {
        let mut ctrl = vec![0.0; self.ctrl.len()];
        for (acts, action) in self.act_map.iter().zip(actions) {
            if let Action::Continuous(a) = action {
                for (&global, &value) in acts.iter().zip(a) {
                    ctrl[global] = value;
                }
            }
        }
        ctrl
    }

    /// The raw physics of one env step and nothing else: set `ctrl`, `frame_skip`
    /// calls of `mj_step`. The env benchmark's reference.
    pub fn raw_physics_step(&mut self, ctrl: &[f64]) {
        self.data.ctrl_mut().copy_from_slice(ctrl);
        for _ in 0..self.robot.frame_skip() {
            self.data.step();
        }
    }

    fn read(values: &[f64], r: Read, out: &mut Vec<f64>) {
        match r {
            Read::At(a) => out.push(values[a as usize]),
            Read::ClippedAt(a, c) => out.push(values[a as usize].clamp(-c, c)),
            Read::Range(a, b) => out.extend_from_slice(&values[a..b]),
            Read::Nothing => {}
        }
    }

    fn agent_obs(&self, agent: usize) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.spec.agents[agent].obs_dim);
        let (qpos, qvel, cfrc) = (self.data.qpos(), self.data.qvel(), self.data.cfrc_ext());
        for s in &self.programs[agent] {
            match *s {
                Source::Qpos(r) => Self::read(qpos, r, &mut out),
                Source::Qvel(r) => Self::read(qvel, r, &mut out),
                Source::Cfrc(b) => out.extend(cfrc[b].iter().map(|x| x.clamp(-1.0, 1.0))),
            }
        }
        out
    }

    fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        match self.robot {
            Robot::HalfCheetah => true,
            Robot::Hopper => {
                let (z, angle) = (qpos[1], qpos[2]);
                let state_ok = qpos[2..].iter().chain(qvel).all(|&s| -100.0 < s && s < 100.0);
                state_ok && 0.7 < z && z < f64::INFINITY && -0.2 < angle && angle < 0.2
            }
            Robot::Ant => {
                let finite = qpos.iter().chain(qvel).all(|s| s.is_finite());
                finite && (0.2..=1.0).contains(&qpos[2])
            }
        }
    }

    /// Torso position the forward reward is measured on (v5: `qpos[0]`, Ant: body 1 `xpos[:2]`).
    fn position(&self) -> [f64; 2] {
        match self.robot {
            Robot::Ant => {
                let p = self.data.xpos()[1];
                [p[0], p[1]]
            }
            _ => [self.data.qpos()[0], 0.0],
        }
    }
}

impl MultiAgentEnv for MaMuJoCo {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Vec<Vec<f64>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let s = self.robot.reset_noise_scale();
        let qpos: Vec<f64> = self.init_qpos.iter().map(|q| q + rng.random_range(-s..s)).collect();
        let qvel: Vec<f64> = match self.robot {
            Robot::Hopper => self.init_qvel.iter().map(|v| v + rng.random_range(-s..s)).collect(),
            _ => self.init_qvel.iter().map(|v| v + s * rng.sample::<f64, _>(StandardNormal)).collect(),
        };
        self.set_state(&qpos, &qvel).expect("reset noise keeps the state finite");
        self.observations()
    }

    fn step(&mut self, actions: &[Action]) -> Result<Step, EnvError> {
        validate_actions(&self.spec, actions, |_| None)?;
        for (acts, action) in self.act_map.iter().zip(actions) {
            let Action::Continuous(a) = action else { unreachable!("validated as continuous") };
            for (&global, &value) in acts.iter().zip(a) {
                self.ctrl[global] = value;
            }
        }
        let before = self.position();
        self.data.ctrl_mut().copy_from_slice(&self.ctrl);
        for _ in 0..self.robot.frame_skip() {
            self.data.step();
        }
        // Gymnasium calls this after every step so that cfrc_ext is current.
        self.data.rne_post_constraint();
        let after = self.position();
        let x_velocity = (after[0] - before[0]) / self.dt;
        let ctrl_cost = self.robot.ctrl_cost_weight() * self.ctrl.iter().map(|a| a * a).sum::<f64>();
        let healthy = self.is_healthy();
        let reward = match self.robot {
            Robot::HalfCheetah => x_velocity - ctrl_cost,
            Robot::Hopper => x_velocity + if healthy { 1.0 } else { 0.0 } - ctrl_cost,
            Robot::Ant => {
                let contact_cost = 5e-4
                    * self.data.cfrc_ext().iter().flatten().map(|f| f.clamp(-1.0, 1.0).powi(2)).sum::<f64>();
                x_velocity + if healthy { 1.0 } else { 0.0 } - ctrl_cost - contact_cost
            }
        };
        self.elapsed += 1;
        Ok(Step {
            obs: self.observations(),
            rewards: vec![reward; self.spec.n_agents()],
            terminated: !healthy,
            truncated: self.elapsed >= MAX_EPISODE_STEPS,
        })
    }

    /// The single-agent v5 observation.
    fn state(&self) -> Vec<f64> {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let mut s = Vec::with_capacity(self.spec.state_dim);
        match self.robot {
            Robot::HalfCheetah => {
                s.extend_from_slice(&qpos[1..]);
                s.extend_from_slice(qvel);
            }
            Robot::Hopper => {
                s.extend_from_slice(&qpos[1..]);
                s.extend(qvel.iter().map(|v| v.clamp(-10.0, 10.0)));
            }
            Robot::Ant => {
                s.extend_from_slice(&qpos[2..]);
                s.extend_from_slice(qvel);
                s.extend(self.data.cfrc_ext()[1..].iter().flatten().map(|f| f.clamp(-1.0, 1.0)));
            }
        }
        s
    }

    fn observations(&self) -> Vec<Vec<f64>> {
        (0..self.spec.n_agents()).map(|i| self.agent_obs(i)).collect()
    }
}

/// MuJoCo prints every warning itself. Gymnasium's half_cheetah.xml sets
/// `settotalmass`, which MuJoCo 3.17 compiles as before but warns about as deprecated each
/// time. Stripping the attribute and calling `mj_setTotalmass` + `mj_setConst` instead gives
/// bit-identical masses, inertias and trajectories, but other `mjModel.stat` values
/// (`meaninertia` scales the constraint solver's tolerance), so the model is compiled as
/// Gymnasium compiles it and that one message is dropped. Every other warning is printed
/// once per process.
fn install_warning_handler() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        unsafe extern "C" fn once_per_message(msg: *const std::os::raw::c_char) {
            static SEEN: std::sync::Mutex<BTreeSet<String>> = std::sync::Mutex::new(BTreeSet::new());
            // SAFETY: MuJoCo passes a NUL-terminated message.
            let text = unsafe { std::ffi::CStr::from_ptr(msg) }.to_string_lossy().into_owned();
            if prints(&text) && SEEN.lock().map(|mut s| s.insert(text.clone())).unwrap_or(true) {
                eprintln!("MuJoCo warning: {text}");
            }
        }
        // SAFETY: set once, before any model is compiled in this process; MuJoCo reads
        // the pointer when it warns.
        unsafe { mujoco_rs::mujoco_c::mju_user_warning = Some(once_per_message) };
    });
}

/// Whether a MuJoCo warning is shown (see [`install_warning_handler`]).
fn prints(warning: &str) -> bool {
    !warning.starts_with("compiler attribute 'settotalmass' is deprecated")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_known_settotalmass_deprecation_is_silenced() {
        assert!(!prints(
            "compiler attribute 'settotalmass' is deprecated and will be removed in a future release: scale \
             the masses and densities in the model, or call mj_setTotalmass and mj_setConst on the compiled model"
        ));
        assert!(prints(
            "Nan, Inf or huge value in QACC at DOF 0. The simulation is unstable. Time = 0.1000."
        ));
    }

    #[test]
    fn observation_sizes_match_mamujoco_v1() {
        for (id, k, obs, state) in [
            ("halfcheetah-6x1", 1, vec![9, 9, 8, 9, 9, 8], 17),
            ("hopper-3x1", 1, vec![8, 9, 8], 11),
            ("ant-2x4", 1, vec![63, 63], 105),
            ("halfcheetah-6x1", 0, vec![7; 6], 17),
        ] {
            let env = MaMuJoCo::new(id, k).unwrap();
            let sizes: Vec<usize> = env.spec().agents.iter().map(|a| a.obs_dim).collect();
            assert_eq!(sizes, obs, "{id} k={k}");
            assert_eq!(env.spec().state_dim, state, "{id}");
            assert_eq!(env.state().len(), state);
            let o = env.observations();
            assert_eq!(o.iter().map(|x| x.len()).collect::<Vec<_>>(), obs);
        }
    }

    #[test]
    fn partitions_and_action_routing() {
        let env = MaMuJoCo::new("ant-2x4", 1).unwrap();
        assert_eq!(env.spec().partition, vec!["hip1,ankle1,hip2,ankle2", "hip3,ankle3,hip4,ankle4"]);
        assert_eq!(env.act_map, vec![vec![2, 3, 4, 5], vec![6, 7, 0, 1]]);
        let hc = MaMuJoCo::new("halfcheetah-6x1", 1).unwrap();
        assert_eq!(hc.act_map, (0..6).map(|i| vec![i]).collect::<Vec<_>>());
    }

    #[test]
    fn bad_ids_are_errors() {
        assert!(MaMuJoCo::new("hopper-2x1", 1).err().unwrap().to_string().contains("known: 3x1"));
        assert!(
            MaMuJoCo::new("walker-2x3", 1).err().unwrap().to_string().contains("unknown MA-MuJoCo robot")
        );
    }

    #[test]
    fn invalid_actions_are_rejected_not_clipped() {
        let mut env = MaMuJoCo::new("hopper-3x1", 1).unwrap();
        env.reset(0);
        let ok = || vec![Action::Continuous(vec![0.0]); 3];
        let mut a = ok();
        a.pop();
        assert!(matches!(env.step(&a), Err(EnvError::AgentCount { expected: 3, got: 2, .. })));
        let mut a = ok();
        a[1] = Action::Continuous(vec![0.0, 0.0]);
        assert!(matches!(env.step(&a), Err(EnvError::ActionLength { agent: 1, expected: 1, got: 2, .. })));
        let mut a = ok();
        a[2] = Action::Continuous(vec![f64::NAN]);
        assert!(env.step(&a).unwrap_err().to_string().contains("agent 2 action[0] = NaN is not finite"));
        let mut a = ok();
        a[0] = Action::Continuous(vec![1.5]);
        assert!(matches!(env.step(&a), Err(EnvError::OutOfRange { agent: 0, .. })));
        a[0] = Action::Discrete(0);
        assert!(matches!(env.step(&a), Err(EnvError::NotContinuous { agent: 0, .. })));
        assert!(env.step(&ok()).is_ok());
    }

    #[test]
    fn halfcheetah_truncates_at_1000_steps_and_reset_restarts() {
        let mut env = MaMuJoCo::new("halfcheetah-6x1", 1).unwrap();
        env.reset(3);
        let a = vec![Action::Continuous(vec![0.1]); 6];
        for t in 1..=MAX_EPISODE_STEPS {
            let s = env.step(&a).unwrap();
            assert!(!s.terminated);
            assert_eq!(s.truncated, t == MAX_EPISODE_STEPS, "step {t}");
        }
        env.reset(3);
        assert!(!env.step(&a).unwrap().truncated);
    }

    #[test]
    fn reset_is_seeded_and_noisy() {
        let mut env = MaMuJoCo::new("ant-2x4", 1).unwrap();
        let a = env.reset(7);
        let b = env.reset(7);
        let c = env.reset(8);
        assert_eq!(a, b);
        assert_ne!(a, c);
        let dev: f64 =
            env.qpos().iter().zip(&env.init_qpos).map(|(q, q0)| (q - q0).abs()).fold(0.0, f64::max);
        assert!(dev > 0.0 && dev <= 0.1, "qpos noise {dev}");
    }

    #[test]
    fn set_state_validates() {
        let mut env = MaMuJoCo::new("hopper-3x1", 1).unwrap();
        let e = env.set_state(&[0.0; 3], &[0.0; 6]).unwrap_err().to_string();
        assert!(e.contains("lengths 3/6, expected 6/6"), "{e}");
        let mut q = env.qpos().to_vec();
        q[2] = f64::INFINITY;
        let v = env.qvel().to_vec();
        assert!(env.set_state(&q, &v).unwrap_err().to_string().contains("element 2"));
    }
}
