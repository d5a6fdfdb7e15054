//! DeepMind Control tasks beyond the dm_control traces: their random starts (which the traces skip,
//! starting from recorded states), spaces, time limit and errors.

use envs::{Env, PhysicalState};

fn dmc_ids() -> Vec<&'static str> {
    envs::registered().iter().filter(|r| r.family == "dm control").map(|r| r.id).collect()
}

fn start(name: &str, seed: u64) -> Vec<f32> {
    let mut env = envs::make(name).unwrap_or_else(|e| panic!("{e:#}"));
    let mut observation = vec![0.0; env.spec().observation_space.flat_dim()];
    env.reset(Some(seed), &mut observation).unwrap();
    observation
}

#[test]
fn the_issue_tasks_are_registered_under_dmc_ids() {
    let ids = dmc_ids();
    for wanted in [
        "cartpole-balance",
        "cartpole-swingup",
        "cheetah-run",
        "walker-stand",
        "walker-walk",
        "walker-run",
        "hopper-hop",
        "hopper-stand",
        "reacher-easy",
        "finger-spin",
        "ball_in_cup-catch",
        "pendulum-swingup",
    ] {
        assert!(ids.contains(&format!("dmc/{wanted}").as_str()), "{wanted}");
    }
    // Case, `-` and `_` do not matter, as for every other env.
    assert_eq!(envs::lookup("DMC/ball-in-cup-catch").unwrap().id, "dmc/ball_in_cup-catch");
}

#[test]
fn every_task_resets_reproducibly_acts_in_minus_one_to_one_and_truncates_at_1000() {
    for id in dmc_ids() {
        let first = start(id, 3);
        assert!(first.iter().all(|v| v.is_finite()), "{id}: {first:?}");
        assert_eq!(first, start(id, 3), "{id}: same seed, same start");
        assert_ne!(first, start(id, 4), "{id}: different seeds, different starts");

        let mut env = envs::make(id).unwrap();
        let spec = env.spec().clone();
        assert_eq!(spec.max_episode_steps, Some(1000), "{id}");
        let action_dim = spec.action_space.flat_dim();
        assert_eq!(
            spec.action_space.to_string(),
            envs::Space::uniform_box(action_dim, -1.0, 1.0).to_string(),
            "{id}"
        );
        let mut observation = vec![0.0; spec.observation_space.flat_dim()];
        let mut info = vec![0.0; spec.info_names.len()];
        env.reset(Some(1), &mut observation).unwrap();
        let action = vec![0.5; action_dim];
        for t in 1..=1000 {
            let step = env.step(&action, &mut observation, &mut info).unwrap();
            assert!((0.0..=1.0).contains(&step.reward), "{id} step {t}: {step:?}");
            assert!(!step.terminated, "{id}: suite tasks never terminate");
            assert_eq!(step.truncated, t == 1000, "{id} step {t}");
        }
    }
}

#[test]
fn cartpole_starts_hanging_down_for_swingup_and_near_upright_for_balance() {
    for seed in 0..20 {
        // Observation: cart x, pole cos, pole sin, cart velocity, pole velocity.
        let swingup = start("dmc/cartpole-swingup", seed);
        assert!(swingup[1] < -0.99 && swingup[0].abs() < 0.05, "{swingup:?}");
        let balance = start("dmc/cartpole-balance", seed);
        assert!(balance[1] > 0.999 && balance[0].abs() <= 0.1, "{balance:?}");
    }
}

#[test]
fn random_starts_cover_their_ranges() {
    // Pendulum: the angle is uniform in [-pi, pi), so the pole starts above and below the horizontal.
    let cosines: Vec<f32> = (0..40).map(|s| start("dmc/pendulum-swingup", s)[0]).collect();
    assert!(cosines.iter().any(|&c| c > 0.5) && cosines.iter().any(|&c| c < -0.5));
    // Ball-in-cup: the ball's slide joints (qpos[2], qpos[3]) start in x +-0.2, z 0.2-0.5.
    for seed in 0..20 {
        let obs = start("dmc/ball_in_cup-catch", seed);
        assert!(obs[2].abs() <= 0.2 && (0.2..=0.5).contains(&obs[3]), "{obs:?}");
    }
    // Walker: the torso's rotation (an unlimited hinge) is uniform, so some starts are upside down.
    let upright: Vec<f32> = (0..40).map(|s| start("dmc/walker-walk", s)[0]).collect();
    assert!(upright.iter().any(|&xx| xx < 0.0) && upright.iter().any(|&xx| xx > 0.0));
}

#[test]
fn task_state_is_checked() {
    let mut obs = vec![0.0; 6];
    let mut reacher = envs::make("dmc/reacher-easy").unwrap();
    reacher.reset(Some(0), &mut obs).unwrap();
    let state = |task: Vec<f64>| PhysicalState::QposQvel {
        qpos: vec![0.1, 0.2],
        qvel: vec![0.0, 0.0],
        task,
    };
    let message = format!("{:#}", reacher.set_state(&state(vec![0.1]), &mut obs).unwrap_err());
    assert!(message.contains("target's [x, y]"), "{message}");
    // The observation's target-minus-fingertip vector (obs[2..4]) moves with the target the state places.
    let mut other = obs.clone();
    reacher.set_state(&state(vec![0.1, 0.0]), &mut obs).unwrap();
    reacher.set_state(&state(vec![0.0, 0.1]), &mut other).unwrap();
    assert!((obs[2] - other[2] - 0.1).abs() < 1e-6 && (obs[3] - other[3] + 0.1).abs() < 1e-6);
    assert_eq!((obs[0], obs[1]), (0.1, 0.2), "qpos as given");

    // Tasks without task state, and Gymnasium's MuJoCo envs, refuse one.
    let mut cheetah = envs::make("dmc/cheetah-run").unwrap();
    let mut obs = vec![0.0; 17];
    let message = format!(
        "{:#}",
        cheetah
            .set_state(
                &PhysicalState::QposQvel {
                    qpos: vec![0.0; 9],
                    qvel: vec![0.0; 9],
                    task: vec![1.0],
                },
                &mut obs
            )
            .unwrap_err()
    );
    assert!(message.contains("no task state"), "{message}");
    let mut hopper = envs::make("hopper").unwrap();
    let mut obs = vec![0.0; 11];
    let message = hopper
        .set_state(
            &PhysicalState::QposQvel { qpos: vec![0.0; 6], qvel: vec![0.0; 6], task: vec![1.0] },
            &mut obs,
        )
        .unwrap_err()
        .to_string();
    assert!(message.contains("no task state"), "{message}");
}
