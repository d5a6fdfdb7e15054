//! Replays Gymnasium's MuJoCo traces and dm_control's DeepMind Control Suite traces (recorded by
//! `scripts/record_fixtures.py` with the `mujoco==3.17.0` bindings, the binary rlx-rs links) and requires
//! agreement at every step: observation, reward and every `info` value we report within 1e-6 (relative, or
//! absolute below 1), terminated and truncated exactly.

mod common;

use envs::{Env, PhysicalState};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::io::Read;
use std::path::PathBuf;

const TOLERANCE: f64 = 1e-6;

#[derive(Deserialize)]
struct Fixture {
    env_id: String,
    episodes: Vec<Episode>,
}

#[derive(Deserialize)]
struct Episode {
    seed: u64,
    policy: String,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    /// The DeepMind Control task state (the reacher's target); absent from Gymnasium traces.
    #[serde(default)]
    task: Vec<f64>,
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
    info: BTreeMap<String, f64>,
}

fn close(actual: f64, expected: f64) -> bool {
    common::close(actual, expected, TOLERANCE)
}

fn assert_observation(context: &str, actual: &[f32], expected: &[f32]) {
    common::assert_observation(context, actual, expected, TOLERANCE);
}

/// Replays `tests/fixtures/<family>/<file>.json.gz`, the trace of `env_id`.
fn replay(family: &str, env_id: &str) {
    let file = env_id.strip_prefix("dmc/").unwrap_or(env_id);
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(family)
        .join(format!("{file}.json.gz"));
    let file = std::fs::File::open(&path).unwrap_or_else(|e| {
        panic!("{}: {e} (regenerate with scripts/fixtures {family})", path.display())
    });
    let mut text = String::new();
    flate2::read::GzDecoder::new(file).read_to_string(&mut text).unwrap();
    let fixture: Fixture = serde_json::from_str(&text).unwrap();
    assert_eq!(fixture.env_id, env_id);

    let mut env = envs::make(env_id).unwrap_or_else(|e| panic!("{e:#}"));
    let spec = env.spec().clone();
    let mut observation = vec![0.0; spec.observation_space.flat_dim()];
    let mut info = vec![0.0; spec.info_names.len()];
    let mut compared = 0;
    for episode in &fixture.episodes {
        let name = format!("{env_id} seed {} ({})", episode.seed, episode.policy);
        env.reset(Some(episode.seed), &mut observation).unwrap();
        let state = PhysicalState::QposQvel {
            qpos: episode.qpos.clone(),
            qvel: episode.qvel.clone(),
            task: episode.task.clone(),
        };
        env.set_state(&state, &mut observation).unwrap();
        assert_observation(&format!("{name}, start"), &observation, &episode.initial_observation);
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
            for (key, value) in spec.info_names.iter().zip(&info) {
                let theirs = expected.info.get(key).unwrap_or_else(|| {
                    panic!(
                        "{context}: Gymnasium has no info `{key}` (it has {:?})",
                        expected.info.keys()
                    )
                });
                assert!(
                    close(*value, *theirs),
                    "{context}: info {key} is {value}, Gymnasium has {theirs}"
                );
            }
            compared += 1;
        }
    }
    assert!(fixture.episodes.len() >= 2 && compared >= 600, "{env_id}: {compared} steps compared");
}

macro_rules! conformance_tests {
    ($family:literal: $($test:ident: $id:literal,)*) => {
        $(
            #[test]
            fn $test() {
                replay($family, $id);
            }
        )*
    };
}

conformance_tests! {
    "mujoco":
    humanoid_v5: "Humanoid-v5",
    humanoid_v4: "Humanoid-v4",
    half_cheetah_v5: "HalfCheetah-v5",
    half_cheetah_v4: "HalfCheetah-v4",
    hopper_v5: "Hopper-v5",
    hopper_v4: "Hopper-v4",
    walker2d_v5: "Walker2d-v5",
    walker2d_v4: "Walker2d-v4",
    ant_v5: "Ant-v5",
    ant_v4: "Ant-v4",
    swimmer_v5: "Swimmer-v5",
    swimmer_v4: "Swimmer-v4",
    reacher_v5: "Reacher-v5",
    reacher_v4: "Reacher-v4",
    inverted_pendulum_v5: "InvertedPendulum-v5",
    inverted_pendulum_v4: "InvertedPendulum-v4",
    inverted_double_pendulum_v5: "InvertedDoublePendulum-v5",
    inverted_double_pendulum_v4: "InvertedDoublePendulum-v4",
    humanoid_standup_v5: "HumanoidStandup-v5",
    humanoid_standup_v4: "HumanoidStandup-v4",
    pusher_v5: "Pusher-v5",
}

conformance_tests! {
    "dmc":
    dmc_cartpole_balance: "dmc/cartpole-balance",
    dmc_cartpole_balance_sparse: "dmc/cartpole-balance_sparse",
    dmc_cartpole_swingup: "dmc/cartpole-swingup",
    dmc_cartpole_swingup_sparse: "dmc/cartpole-swingup_sparse",
    dmc_cheetah_run: "dmc/cheetah-run",
    dmc_walker_stand: "dmc/walker-stand",
    dmc_walker_walk: "dmc/walker-walk",
    dmc_walker_run: "dmc/walker-run",
    dmc_hopper_stand: "dmc/hopper-stand",
    dmc_hopper_hop: "dmc/hopper-hop",
    dmc_reacher_easy: "dmc/reacher-easy",
    dmc_reacher_hard: "dmc/reacher-hard",
    dmc_finger_spin: "dmc/finger-spin",
    dmc_ball_in_cup_catch: "dmc/ball_in_cup-catch",
    dmc_pendulum_swingup: "dmc/pendulum-swingup",
}
