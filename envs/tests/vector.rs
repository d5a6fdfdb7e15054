//! The vector env: seeding, auto-reset with true final observations, episode statistics, and identical
//! results with and without worker threads.

use envs::{Env, VecEnv};

/// Runs `steps` vector steps with a fixed action pattern and records everything the vector env reports.
fn rollout(name: &str, nr_envs: usize, threads: usize, steps: usize) -> Vec<String> {
    let mut vec_env = VecEnv::new(name, nr_envs, 7, threads).unwrap();
    let action_dim = vec_env.spec().action_space.flat_dim();
    let discrete = vec_env.spec().action_space.kind() == envs::SpaceKind::Discrete;
    let mut log = vec![format!("{:?}", vec_env.reset().unwrap())];
    for t in 0..steps {
        let actions: Vec<f32> =
            (0..nr_envs * action_dim)
                .map(|i| {
                    if discrete {
                        ((t + i) % 2) as f32
                    } else {
                        ((t * 7 + i) % 5) as f32 * 0.5 - 1.0
                    }
                })
                .collect();
        let step = vec_env.step(&actions).unwrap();
        log.push(format!(
            "{:?} {:?} {:?} {:?} {:?} {:?}",
            step.observations,
            step.next_observations,
            step.rewards,
            step.terminated,
            step.truncated,
            step.episodes
        ));
    }
    log
}

#[test]
fn worker_threads_do_not_change_results() {
    for name in ["cartpole", "pendulum", "acrobot"] {
        let sequential = rollout(name, 5, 1, 600);
        assert_eq!(sequential, rollout(name, 5, 2, 600), "{name} with 2 threads");
        assert_eq!(sequential, rollout(name, 5, 4, 600), "{name} with 4 threads");
    }
}

#[test]
fn copy_i_is_seeded_with_seed_plus_i() {
    let mut vec_env = VecEnv::new("pendulum", 3, 40, 1).unwrap();
    let observations = vec_env.reset().unwrap().to_vec();
    for i in 0..3 {
        let mut single = envs::make("pendulum").unwrap();
        let mut first = vec![0.0; 3];
        single.reset(Some(40 + i as u64), &mut first).unwrap();
        assert_eq!(&observations[i * 3..i * 3 + 3], &first[..], "copy {i}");
    }
    assert_ne!(observations[0..3], observations[3..6], "copies must differ");
}

#[test]
fn finished_copies_report_their_next_observation_and_reset() {
    // Pendulum truncates every episode at 200 steps: compare against a single env stepped by hand.
    let mut vec_env = VecEnv::new("pendulum", 2, 3, 1).unwrap();
    vec_env.reset().unwrap();
    let mut reference = envs::make("pendulum").unwrap();
    let mut obs = vec![0.0; 3];
    let mut info = [];
    reference.reset(Some(3), &mut obs).unwrap();
    let mut expected_return = 0.0;
    for t in 1..=200 {
        let step = vec_env.step(&[0.5, -0.5]).unwrap();
        let reference_step = reference.step(&[0.5], &mut obs, &mut info).unwrap();
        expected_return += reference_step.reward;
        assert_eq!(step.next_observations[0..3], obs[..], "step {t}: true next observation");
        assert_eq!(step.rewards[0], reference_step.reward as f32);
        if t < 200 {
            assert!(step.episodes.is_empty() && !step.truncated[0]);
            assert_eq!(step.observations[0..3], obs[..]);
        } else {
            assert!(step.truncated[0] && step.truncated[1] && !step.terminated[0]);
            assert_eq!(step.episodes.len(), 2);
            assert_eq!(step.episodes[0].env_index, 0);
            assert_eq!(step.episodes[0].episode_length, 200);
            assert!((step.episodes[0].episode_return - expected_return).abs() < 1e-9);
            // The copy was reset: the next observation starts a new episode from the continued stream.
            assert_ne!(step.observations[0..3], step.next_observations[0..3]);
            let mut reset_obs = vec![0.0; 3];
            reference.reset(None, &mut reset_obs).unwrap();
            assert_eq!(step.observations[0..3], reset_obs[..]);
        }
    }
    let step = vec_env.step(&[0.5, -0.5]).unwrap();
    assert!(step.episodes.is_empty(), "episode counters restart after the reset");
}

#[test]
fn terminating_episodes_are_counted_with_their_length() {
    // CartPole with a constant push falls within a few dozen steps.
    let mut vec_env = VecEnv::new("CartPole-v1", 1, 0, 1).unwrap();
    vec_env.reset().unwrap();
    let mut steps = 0;
    loop {
        steps += 1;
        let step = vec_env.step(&[1.0]).unwrap();
        if let Some(episode) = step.episodes.first() {
            assert!(step.terminated[0] && !step.truncated[0]);
            assert_eq!(episode.episode_length, steps);
            assert_eq!(episode.episode_return, steps as f64, "reward 1 per step");
            break;
        }
        assert!(steps < 100, "a constant push must topple the pole");
    }
}

#[test]
fn bad_actions_are_errors_that_name_the_problem() {
    let mut vec_env = VecEnv::new("cartpole", 2, 0, 1).unwrap();
    vec_env.reset().unwrap();
    let short = vec_env.step(&[1.0]).unwrap_err().to_string();
    assert!(short.contains("expected 2 actions"), "{short}");
    let invalid = format!("{:#}", vec_env.step(&[1.0, 2.0]).unwrap_err());
    assert!(invalid.contains("env copy 1") && invalid.contains("Discrete(2)"), "{invalid}");
    let mut pendulum = VecEnv::new("pendulum", 1, 0, 1).unwrap();
    pendulum.reset().unwrap();
    let nan = format!("{:#}", pendulum.step(&[f32::NAN]).unwrap_err());
    assert!(nan.contains("NaN"), "{nan}");
}
