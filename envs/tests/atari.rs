//! The Atari preprocessing on top of the emulator the conformance test checks: image observations, frame
//! stacking, episodic life, reward clipping with whole-game unclipped scores reported, seeding.
#![cfg(feature = "atari")]

use envs::{Env, Space, VecEnv};

fn reset(env: &mut dyn Env, seed: u64) -> Vec<f32> {
    let mut observation = vec![0.0; env.spec().observation_space.flat_dim()];
    env.reset(Some(seed), &mut observation).unwrap();
    observation
}

const FRAME: usize = 84 * 84;

#[test]
fn pong_observes_four_stacked_84x84_grayscale_frames() {
    let mut env = envs::make("ALE/Pong-v5").unwrap();
    assert_eq!(env.spec().observation_space, Space::Image { channels: 4, height: 84, width: 84 });
    assert_eq!(env.spec().action_space, Space::Discrete { n: 6 });
    let first = reset(env.as_mut(), 1);
    assert!(first.iter().all(|&v| v.fract() == 0.0 && (0.0..=255.0).contains(&v)));
    // At a reset all four frames are the first one.
    for c in 1..4 {
        assert_eq!(first[..FRAME], first[c * FRAME..(c + 1) * FRAME]);
    }
    assert_eq!(first, reset(env.as_mut(), 1), "same seed, same start");
    // A step shifts the stack by one frame.
    let mut next = vec![0.0; first.len()];
    let mut info = vec![0.0; 1];
    let mut previous = first.clone();
    for t in 0..40 {
        env.step(&[(t % 6) as f32], &mut next, &mut info).unwrap();
        assert_eq!(next[..3 * FRAME], previous[FRAME..], "step {t}");
        previous.copy_from_slice(&next);
    }
    assert_ne!(next[3 * FRAME..], first[..FRAME], "the picture moves");
}

#[test]
fn same_seed_same_game_even_with_sticky_actions() {
    let play = |seed: u64| {
        let mut env = envs::make("ALE/Breakout-v5").unwrap();
        let mut observation = reset(env.as_mut(), seed);
        let mut info = vec![0.0; 1];
        let mut trace = Vec::new();
        for t in 0..300 {
            let step = env.step(&[(t * 7 % 4) as f32], &mut observation, &mut info).unwrap();
            trace.push((step.reward, step.terminated, observation.iter().sum::<f32>()));
            if step.done() {
                env.reset(None, &mut observation).unwrap();
            }
        }
        trace
    };
    assert_eq!(play(3), play(3));
    assert_ne!(play(3), play(4));
}

#[test]
fn breakout_ends_training_episodes_per_life_and_reports_whole_games() {
    let mut vec_env = VecEnv::new("ALE/Breakout-v5", 1, 5, 1).unwrap();
    vec_env.reset().unwrap();
    let mut terminations = 0;
    let mut clipped_sum = 0.0;
    let mut games = Vec::new();
    for t in 0..20_000 {
        let step = vec_env.step(&[(t % 4) as f32]).unwrap();
        assert!([-1.0, 0.0, 1.0].contains(&step.rewards[0]), "clipped reward");
        clipped_sum += f64::from(step.rewards[0]);
        terminations += usize::from(step.terminated[0]);
        games.extend(step.episodes.iter().map(|e| e.episode_return));
        if games.len() == 2 {
            break;
        }
    }
    assert_eq!(games.len(), 2, "two games within 20k steps of play");
    // Breakout has 5 lives: each game ends 5 training episodes.
    assert_eq!(terminations, 10);
    // Breakout's bricks are worth 1 to 7 points; the clipped rewards count each brick as 1.
    let score: f64 = games.iter().sum();
    assert!(score >= clipped_sum, "{score} vs {clipped_sum}");
}

#[test]
fn space_invaders_scores_are_unclipped() {
    let mut vec_env = VecEnv::new("ALE/SpaceInvaders-v5", 1, 2, 1).unwrap();
    vec_env.reset().unwrap();
    let mut clipped_sum = 0.0;
    for t in 0..20_000 {
        let step = vec_env.step(&[(t % 6) as f32]).unwrap();
        clipped_sum += f64::from(step.rewards[0]);
        if let Some(game) = step.episodes.first() {
            // Invaders are worth 5-30 points, so the game's score is several times the clipped sum.
            assert!(game.episode_return >= 4.0 * clipped_sum, "{game:?} vs {clipped_sum}");
            assert!(game.episode_return > 0.0);
            return;
        }
    }
    panic!("no game ended within 20k steps");
}

#[test]
fn unknown_games_list_the_available_ones() {
    let message = format!("{:#}", envs::make("ALE/Pongg-v5").err().unwrap());
    assert!(
        message.contains("unknown Atari game `Pongg`") && message.contains("ALE/Pong-v5"),
        "{message}"
    );
    let message = format!("{:#}", envs::make("ALE/Pong-v4").err().unwrap());
    assert!(message.contains("ALE/<Game>-v5"), "{message}");
}
