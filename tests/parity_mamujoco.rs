//! MA-MuJoCo parity: trajectories recorded from Gymnasium-Robotics 1.4.2 `mamujoco_v1`
//! (Gymnasium 1.4.0 v5 envs, MuJoCo 3.17.0) by `scripts/fixtures/record_mamujoco.py`,
//! replayed through `macflow::env::replay` and matched to 1e-6 relative.
mod common;

use common::{assert_close, assert_close_nested};
use macflow::env::{EnvOptions, replay::replay};
use serde_json::{Value, json};

fn check(env_id: &str) {
    let path = format!("{}/tests/fixtures/mamujoco_{env_id}.json", env!("CARGO_MANIFEST_DIR"));
    let fixture: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let episodes = fixture["episodes"].as_array().unwrap();
    assert!(!episodes.is_empty());
    for (e, ep) in episodes.iter().enumerate() {
        let k = ep["agent_obsk"].as_u64().unwrap() as usize;
        let input = json!({"qpos": ep["qpos"], "qvel": ep["qvel"], "actions": ep["actions"]});
        let out = replay(env_id, &EnvOptions { agent_obsk: k }, &input).unwrap();
        let what = format!("{env_id} episode {e} (k={k})");
        assert_close_nested(&out.initial.obs, &ep["initial_obs"], &format!("{what} initial obs"));
        assert_close(&out.initial.state, &ep["initial_state"], &format!("{what} initial state"));
        let expected = ep["steps"].as_array().unwrap();
        assert_eq!(out.steps.len(), expected.len(), "{what}: number of steps before done");
        for (t, (got, want)) in out.steps.iter().zip(expected).enumerate() {
            let w = format!("{what} step {t}");
            assert_close_nested(&got.obs, &want["obs"], &format!("{w} obs"));
            assert_close(&got.state, &want["state"], &format!("{w} state"));
            assert_close(&got.rewards, &want["rewards"], &format!("{w} rewards"));
            assert_eq!(got.terminated, want["terminated"].as_bool().unwrap(), "{w} terminated");
            assert_eq!(got.truncated, want["truncated"].as_bool().unwrap(), "{w} truncated");
        }
    }
}

#[test]
fn halfcheetah_6x1_matches_gymnasium_robotics() {
    check("halfcheetah-6x1");
}

#[test]
fn hopper_3x1_matches_gymnasium_robotics() {
    check("hopper-3x1");
}

#[test]
fn ant_2x4_matches_gymnasium_robotics() {
    check("ant-2x4");
}
