//! Replays Gymnasium's own traces (recorded by `scripts/record_fixtures.py`) and requires agreement at
//! every step: observation and reward within 1e-5 (relative or absolute, whichever is looser), terminated
//! and truncated exactly, and the episode ending on the recorded step.

mod common;

use envs::{Env, PhysicalState};
use serde::Deserialize;
use std::path::PathBuf;

const TOLERANCE: f64 = 1e-5;

#[derive(Deserialize)]
struct Fixture {
    env_id: String,
    gymnasium_version: String,
    episodes: Vec<Episode>,
}

#[derive(Deserialize)]
struct Episode {
    seed: u64,
    policy: String,
    init_state: Vec<f64>,
    initial_observation: Vec<f32>,
    actions: Vec<Vec<f32>>,
    steps: Vec<Expected>,
}

#[derive(Deserialize)]
struct Expected {
    observation: Vec<f32>,
    reward: f64,
    terminated: bool,
    truncated: bool,
}

fn assert_observation(context: &str, actual: &[f32], expected: &[f32]) {
    common::assert_observation(context, actual, expected, TOLERANCE);
}

/// Replays every episode of one fixture; returns how many steps were compared.
fn replay(env_id: &str) -> usize {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/classic")
        .join(format!("{env_id}.json"));
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (regenerate with scripts/fixtures)", path.display()));
    let fixture: Fixture = serde_json::from_str(&text).expect("fixture is valid JSON");
    assert_eq!(fixture.env_id, env_id);
    assert!(fixture.episodes.len() >= 3, "at least 3 starts per env");

    let mut env = envs::make(env_id).unwrap();
    let spec = env.spec().clone();
    let mut observation = vec![0.0; spec.observation_space.flat_dim()];
    let mut info = vec![0.0; spec.info_names.len()];
    let mut compared = 0;
    for episode in &fixture.episodes {
        let name = format!(
            "{env_id} (gymnasium {}) seed {} policy {}",
            fixture.gymnasium_version, episode.seed, episode.policy
        );
        env.reset(Some(episode.seed), &mut observation).unwrap();
        let state = PhysicalState::Vector(episode.init_state.clone());
        env.set_state(&state, &mut observation).unwrap();
        assert_observation(&format!("{name}, start"), &observation, &episode.initial_observation);
        assert_eq!(episode.actions.len(), episode.steps.len());
        for (t, (action, expected)) in episode.actions.iter().zip(&episode.steps).enumerate() {
            let context = format!("{name}, step {}", t + 1);
            let step = env.step(action, &mut observation, &mut info).unwrap();
            let recorded = common::Recorded {
                observation: &expected.observation,
                reward: expected.reward,
                terminated: expected.terminated,
                truncated: expected.truncated,
            };
            common::assert_step(&context, step, &observation, recorded, TOLERANCE);
            let last = t + 1 == episode.steps.len();
            assert_eq!(
                step.done(),
                last,
                "{context}: the episode must end exactly where Gymnasium's did"
            );
            compared += 1;
        }
    }
    compared
}

#[test]
fn cartpole_matches_gymnasium() {
    assert!(replay("CartPole-v1") > 1000);
}

#[test]
fn pendulum_matches_gymnasium() {
    assert_eq!(replay("Pendulum-v1"), 600);
}

#[test]
fn mountain_car_matches_gymnasium() {
    assert!(replay("MountainCar-v0") > 600);
}

#[test]
fn mountain_car_continuous_matches_gymnasium() {
    assert!(replay("MountainCarContinuous-v0") > 1000);
}

#[test]
fn acrobot_matches_gymnasium() {
    assert!(replay("Acrobot-v1") > 1000);
}
