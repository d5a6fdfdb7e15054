//! MuJoCo envs beyond the Gymnasium traces: resets (which the traces skip, starting from given states),
//! seeding, threads, and errors.

use envs::{Env, PhysicalState, VecEnv};

fn reset_observation(name: &str, seed: u64) -> Vec<f32> {
    let mut env = envs::make(name).unwrap();
    let mut observation = vec![0.0; env.spec().observation_space.flat_dim()];
    env.reset(Some(seed), &mut observation).unwrap();
    observation
}

#[test]
fn every_mujoco_env_resets_reproducibly_near_its_default_pose() {
    for registration in envs::registered().iter().filter(|r| r.family == "mujoco") {
        let first = reset_observation(registration.id, 5);
        assert!(first.iter().all(|v| v.is_finite()), "{}", registration.id);
        assert_eq!(
            first,
            reset_observation(registration.id, 5),
            "{}: same seed, same start",
            registration.id
        );
        assert_ne!(
            first,
            reset_observation(registration.id, 6),
            "{}: reset noise",
            registration.id
        );
    }
}

#[test]
fn hopper_starts_within_its_reset_noise() {
    // obs[0] is the torso height qpos[1], whose default is 1.25; reset noise is U(-0.005, 0.005).
    for seed in 0..50 {
        let z = reset_observation("Hopper-v5", seed)[0];
        assert!((z - 1.25).abs() <= 0.005 + 1e-6, "seed {seed}: z = {z}");
    }
}

#[test]
fn reacher_targets_lie_in_the_disc_of_radius_0_2() {
    // obs[4..6] is the target position qpos[2:], drawn by rejection from the square.
    let mut radii = Vec::new();
    for seed in 0..200 {
        let obs = reset_observation("Reacher-v5", seed);
        radii.push((obs[4] * obs[4] + obs[5] * obs[5]).sqrt());
    }
    assert!(radii.iter().all(|&r| r < 0.2 + 1e-6), "{radii:?}");
    assert!(radii.iter().any(|&r| r > 0.15), "targets should spread over the disc");
}

#[test]
fn threads_do_not_change_mujoco_rollouts() {
    let rollout = |threads: usize| {
        let mut vec_env = VecEnv::new("hopper", 4, 11, threads).unwrap();
        let mut log = vec![vec_env.reset().unwrap().to_vec()];
        for t in 0..300 {
            let actions: Vec<f32> =
                (0..12).map(|i| ((t * 13 + i * 7) % 11) as f32 / 5.0 - 1.0).collect();
            let step = vec_env.step(&actions).unwrap();
            log.push(step.next_observations.clone());
            log.push(step.rewards.clone());
            log.push(step.episodes.iter().map(|e| e.episode_return as f32).collect());
        }
        log
    };
    assert_eq!(rollout(1), rollout(2));
}

#[test]
fn wrong_state_shapes_are_errors() {
    let mut env = envs::make("hopper").unwrap();
    let mut obs = vec![0.0; 11];
    env.reset(Some(0), &mut obs).unwrap();
    let short =
        PhysicalState::QposQvel { qpos: vec![0.0; 3], qvel: vec![0.0; 6], task: Vec::new() };
    let message = env.set_state(&short, &mut obs).unwrap_err().to_string();
    assert!(message.contains("6 qpos and 6 qvel values, got 3 and 6"), "{message}");
    let classic = PhysicalState::Vector(vec![0.0; 4]);
    let message = env.set_state(&classic, &mut obs).unwrap_err().to_string();
    assert!(message.contains("qpos"), "{message}");
}
