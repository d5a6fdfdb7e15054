//! Atari 2600 games on the Arcade Learning Environment (ALE 0.12.1, compiled from source with the `atari`
//! feature), with the standard preprocessing of Gymnasium's Atari wrappers, EnvPool and CleanRL:
//! - `ALE/<Game>-v5` semantics underneath: sticky actions (the previous action repeats with probability
//!   0.25, ALE's own seeded generator), the minimal action set, 108 000 frames at most per game;
//! - noop reset: 1-30 NOOP frames after each game's reset; fire reset for games whose action 1 is FIRE
//!   (steps with actions 1 and 2 of the minimal set, as Gymnasium's and SB3's `FireResetEnv`);
//! - frame skip 4: each step repeats the action for 4 frames and sums their reward; the observed frame is the
//!   pixel-wise max of the last two (Atari sprites flicker);
//! - 84x84 grayscale (ALE's luminance, then an area-average resize) and a stack of the last 4 frames;
//! - episodic life: losing a life ends the training episode (`terminated`) without resetting the game;
//! - rewards clipped to their sign for training, while the episodes reported to [`crate::VecEnv`] are whole
//!   games with their unclipped score (see [`Env::finished_episode`]).
//!
//! Observations are [`Space::Image`]: 4 x 84 x 84, channel-major (CHW, the oldest frame first), each value
//! a pixel intensity 0-255 (a `u8` carried in the `f32` buffer every env writes).

mod ale;

pub use ale::Emulator;

use crate::env::{Env, EnvSpec, Step};
use crate::spaces::Space;
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::path::PathBuf;

pub const FRAME_SKIP: usize = 4;
pub const FRAME_STACK: usize = 4;
pub const SIZE: usize = 84;
pub const NOOP_MAX: u32 = 30;
pub const STICKY_ACTION_PROBABILITY: f32 = 0.25;
pub const MAX_FRAMES_PER_GAME: i32 = 108_000;

const NOOP: i32 = 0;
const FIRE: i32 = 1;

/// The folder holding the ROMs: `$RLX_ALE_ROMS`, else `third_party/ale/roms` (where `scripts/setup` puts
/// the ones the `ale-py` sdist ships).
pub fn roms_dir() -> PathBuf {
    match std::env::var_os("RLX_ALE_ROMS") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../third_party/ale/roms"),
    }
}

/// The games whose ROMs are present, as `ALE/<Game>-v5` ids, sorted.
pub fn available_games() -> Vec<String> {
    let mut games: Vec<String> = std::fs::read_dir(roms_dir())
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.strip_suffix(".bin").map(|rom| format!("ALE/{}-v5", camel_case(rom)))
        })
        .collect();
    games.sort();
    games
}

/// `space_invaders` -> `SpaceInvaders`, as ale-py names its envs.
fn camel_case(rom: &str) -> String {
    rom.split('_')
        .map(|part| {
            let mut chars = part.chars();
            chars
                .next()
                .map(|c| c.to_ascii_uppercase().to_string() + chars.as_str())
                .unwrap_or_default()
        })
        .collect()
}

/// `SpaceInvaders` -> `space_invaders`.
fn snake_case(game: &str) -> String {
    let mut rom = String::new();
    for (i, c) in game.chars().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            rom.push('_');
        }
        rom.push(c.to_ascii_lowercase());
    }
    rom
}

/// Makes `ALE/<Game>-v5`.
pub fn make(id: &str) -> Result<Box<dyn Env>> {
    let Some(game) = id.strip_prefix("ALE/").and_then(|rest| rest.strip_suffix("-v5")) else {
        bail!("Atari env ids are ALE/<Game>-v5 (e.g. ALE/Pong-v5), got `{id}`");
    };
    let rom = roms_dir().join(format!("{}.bin", snake_case(game)));
    if !rom.is_file() {
        let games = available_games();
        if games.is_empty() {
            bail!(
                "no Atari ROMs in {}: run scripts/setup (it fetches the ROMs ale-py ships)",
                roms_dir().display()
            );
        }
        bail!(
            "unknown Atari game `{game}` (no {}); available: {}",
            rom.display(),
            games.join(", ")
        );
    }
    Ok(Box::new(AtariEnv::new(id, rom)?))
}

/// Area-average resize weights along one axis: for each output pixel, (source pixel, weight) pairs whose
/// weights sum to 1 (OpenCV's INTER_AREA for shrinking).
fn area_weights(source: usize, target: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = source as f64 / target as f64;
    (0..target)
        .map(|o| {
            let (start, end) = (o as f64 * scale, (o + 1) as f64 * scale);
            let mut weights = Vec::new();
            let mut s = start.floor() as usize;
            while (s as f64) < end && s < source {
                let overlap = (end.min(s as f64 + 1.0) - start.max(s as f64)).max(0.0);
                if overlap > 0.0 {
                    weights.push((s, (overlap / scale) as f32));
                }
                s += 1;
            }
            weights
        })
        .collect()
}

/// Shrinks grayscale frames to 84x84 by area averaging, in OpenCV's order of operations (its INTER_AREA
/// `ResizeArea_Invoker`, f32 throughout): each contributing source row is first summed horizontally, then
/// the rows are added with their vertical weights, and the sum is rounded half to even. Float sums in
/// another order differ in the last bit, which flips a pixel whenever the exact value sits near x.5.
struct Resizer {
    rows: Vec<Vec<(usize, f32)>>,
    columns: Vec<Vec<(usize, f32)>>,
    width: usize,
    /// One source row summed horizontally, and the output row being accumulated.
    horizontal: Vec<f32>,
    sum: Vec<f32>,
}

impl Resizer {
    fn new(height: usize, width: usize) -> Resizer {
        Resizer {
            rows: area_weights(height, SIZE),
            columns: area_weights(width, SIZE),
            width,
            horizontal: vec![0.0; SIZE],
            sum: vec![0.0; SIZE],
        }
    }

    fn resize(&mut self, frame: &[u8], out: &mut [f32]) {
        for (o_row, row_weights) in self.rows.iter().enumerate() {
            for (k, &(r, beta)) in row_weights.iter().enumerate() {
                let source = &frame[r * self.width..(r + 1) * self.width];
                for (h, column_weights) in self.horizontal.iter_mut().zip(&self.columns) {
                    *h = column_weights
                        .iter()
                        .fold(0.0, |acc, &(c, w)| acc + f32::from(source[c]) * w);
                }
                for (sum, &h) in self.sum.iter_mut().zip(&self.horizontal) {
                    *sum = if k == 0 { beta * h } else { *sum + beta * h };
                }
            }
            let target = &mut out[o_row * SIZE..(o_row + 1) * SIZE];
            for (value, &sum) in target.iter_mut().zip(&self.sum) {
                // Ties to even, as OpenCV's saturate_cast (cvRound) rounds.
                *value = sum.round_ties_even().clamp(0.0, 255.0);
            }
        }
    }
}

/// An Atari game with the preprocessing of the module docs.
pub struct AtariEnv {
    spec: EnvSpec,
    rom: PathBuf,
    emulator: Emulator,
    rng: ChaCha8Rng,
    fire_reset: bool,
    /// The last two raw grayscale frames of the current step.
    last_frame: Vec<u8>,
    previous_frame: Vec<u8>,
    pooled: Vec<u8>,
    resizer: Resizer,
    /// The last [`FRAME_STACK`] processed frames, oldest first.
    stack: Vec<f32>,
    lives: i32,
    /// The game must be reset (it ended, or never started); otherwise a reset only continues after a lost life.
    game_needs_reset: bool,
    game_score: f64,
    game_steps: usize,
    /// Games that ended and are not reported yet (score, steps): the one a step ended, or one that ended
    /// during a reset's NOOP/FIRE steps after a lost life (reported with the next step).
    finished: VecDeque<(f64, usize)>,
}

impl AtariEnv {
    pub fn new(id: &str, rom: PathBuf) -> Result<AtariEnv> {
        let emulator = Emulator::new(&rom, 0, STICKY_ACTION_PROBABILITY, MAX_FRAMES_PER_GAME)?;
        let actions = emulator.minimal_actions();
        let fire_reset = actions.len() >= 3 && actions[1] == FIRE;
        let (height, width) = emulator.screen_size();
        let spec = EnvSpec {
            id: id.to_string(),
            observation_space: Space::Image { channels: FRAME_STACK, height: SIZE, width: SIZE },
            action_space: Space::Discrete { n: actions.len() },
            max_episode_steps: None,
            reward_threshold: None,
            info_names: vec!["lives".into()],
            observation_indices: Default::default(),
        };
        Ok(AtariEnv {
            spec,
            rom,
            emulator,
            rng: ChaCha8Rng::from_os_rng(),
            fire_reset,
            last_frame: vec![0; height * width],
            previous_frame: vec![0; height * width],
            pooled: vec![0; height * width],
            resizer: Resizer::new(height, width),
            stack: vec![0.0; FRAME_STACK * SIZE * SIZE],
            lives: 0,
            game_needs_reset: true,
            game_score: 0.0,
            game_steps: 0,
            finished: VecDeque::new(),
        })
    }

    /// One frame: its reward; with `keep`, its screen becomes the last frame (the one before it the previous).
    fn frame(&mut self, action: i32, keep: bool) -> f64 {
        let reward = f64::from(self.emulator.act(action));
        if keep {
            std::mem::swap(&mut self.last_frame, &mut self.previous_frame);
            self.emulator.grayscale(&mut self.last_frame);
        }
        self.game_score += reward;
        reward
    }

    /// [`FRAME_SKIP`] frames of `action` (fewer if the game ends): the summed reward. Only the last two
    /// frames' screens are read (the pooled pair); a game that ends early keeps its final screen.
    fn skip_step(&mut self, action: i32) -> f64 {
        let mut reward = 0.0;
        for i in 0..FRAME_SKIP {
            reward += self.frame(action, i + 2 >= FRAME_SKIP);
            if self.game_ended() {
                if i + 2 < FRAME_SKIP {
                    self.emulator.grayscale(&mut self.last_frame);
                    self.previous_frame.copy_from_slice(&self.last_frame);
                }
                break;
            }
        }
        self.game_steps += 1;
        reward
    }

    /// Max-pools the last two frames, resizes, and pushes the result onto the stack.
    fn push_frame(&mut self) {
        for ((p, &a), &b) in self.pooled.iter_mut().zip(&self.last_frame).zip(&self.previous_frame)
        {
            *p = a.max(b);
        }
        let frame = SIZE * SIZE;
        self.stack.copy_within(frame.., 0);
        let newest = self.stack.len() - frame;
        self.resizer.resize(&self.pooled, &mut self.stack[newest..]);
    }

    /// Queues the current game for [`Env::finished_episode`]; a caller that never asks keeps only the
    /// last two.
    fn report_game(&mut self) {
        if self.finished.len() == 2 {
            self.finished.pop_front();
        }
        self.finished.push_back((self.game_score, self.game_steps));
    }

    fn game_ended(&self) -> bool {
        self.emulator.game_over() || self.emulator.truncated()
    }

    /// A new game: reset, then 1-30 NOOP frames (restarting if the game ends during them).
    fn new_game(&mut self) {
        loop {
            self.emulator.reset();
            self.game_score = 0.0;
            self.game_steps = 0;
            let noops = self.rng.random_range(1..=NOOP_MAX);
            for _ in 0..noops {
                self.frame(NOOP, false);
                if self.game_ended() {
                    break;
                }
            }
            self.emulator.grayscale(&mut self.last_frame);
            if !self.game_ended() {
                break;
            }
        }
        self.previous_frame.copy_from_slice(&self.last_frame);
    }
}

impl Env for AtariEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
            self.finished.clear();
            // ale-py reloads the ROM to reseed ALE; so do we.
            let ale_seed = self.rng.random::<i32>() & i32::MAX;
            self.emulator =
                Emulator::new(&self.rom, ale_seed, STICKY_ACTION_PROBABILITY, MAX_FRAMES_PER_GAME)?;
            self.game_needs_reset = true;
        }
        if self.game_needs_reset {
            self.new_game();
            self.game_needs_reset = false;
        } else {
            // After a lost life: one NOOP step continues the same game.
            self.skip_step(NOOP);
        }
        // FIRE, then the minimal set's action 2 (RIGHT in Breakout), as `FireResetEnv` steps them.
        if self.fire_reset && !self.game_ended() {
            self.skip_step(FIRE);
            if !self.game_ended() {
                self.skip_step(self.emulator.minimal_actions()[2]);
            }
        }
        if self.game_ended() {
            // The reset steps themselves ended the game (rare: its last life was lost in them). The game
            // still counts, then a new one starts.
            self.report_game();
            self.game_needs_reset = true;
            return self.reset(None, observation);
        }
        self.lives = self.emulator.lives();
        self.push_frame();
        let frame = SIZE * SIZE;
        let newest = self.stack.len() - frame;
        for i in 0..FRAME_STACK - 1 {
            self.stack.copy_within(newest.., i * frame);
        }
        observation.copy_from_slice(&self.stack);
        Ok(())
    }

    fn step(&mut self, action: &[f32], observation: &mut [f32], info: &mut [f64]) -> Result<Step> {
        let ale_action = self.emulator.minimal_actions()[action[0] as usize];
        let reward = self.skip_step(ale_action);
        self.push_frame();
        observation.copy_from_slice(&self.stack);
        let lives = self.emulator.lives();
        let game_over = self.emulator.game_over();
        let truncated = self.emulator.truncated() && !game_over;
        let life_lost = lives < self.lives && lives > 0;
        self.lives = lives;
        info[0] = f64::from(lives);
        if game_over || truncated {
            self.report_game();
            self.game_needs_reset = true;
        }
        // The sign of the reward (f64::signum would make 0 into 1).
        let clipped = if reward > 0.0 {
            1.0
        } else if reward < 0.0 {
            -1.0
        } else {
            0.0
        };
        Ok(Step { reward: clipped, terminated: game_over || life_lost, truncated })
    }

    fn finished_episode(&mut self) -> Option<(f64, usize)> {
        self.finished.pop_front()
    }

    fn reports_own_episodes(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_weights_cover_each_output_pixel_once() {
        for (source, target) in [(210, 84), (160, 84), (84, 84)] {
            let weights = area_weights(source, target);
            assert_eq!(weights.len(), target);
            for w in &weights {
                let sum: f32 = w.iter().map(|&(_, w)| w).sum();
                assert!((sum - 1.0).abs() < 1e-5, "{source}->{target}: {sum}");
            }
            let used: f32 = weights.iter().flatten().map(|&(_, w)| w).sum();
            assert!((used - target as f32).abs() < 1e-3);
        }
        // 210 -> 84 is 2.5 rows per output row: the first takes rows 0, 1 and half of 2.
        assert_eq!(area_weights(210, 84)[0], vec![(0, 0.4), (1, 0.4), (2, 0.2)]);
    }

    /// Breakout's reset: noops, then FIRE and RIGHT (action 2 of its minimal set [NOOP, FIRE, RIGHT,
    /// LEFT]) for 4 frames each, as `FireResetEnv`; replayed on a second emulator with the same seed. ALE's
    /// action 2 (UP, a no-op in Breakout) leaves the paddle elsewhere, so the check tells the two apart.
    #[test]
    fn fire_reset_steps_fire_then_the_minimal_sets_action_2() {
        let rom = roms_dir().join("breakout.bin");
        let mut env = AtariEnv::new("ALE/Breakout-v5", rom.clone()).unwrap();
        assert!(env.fire_reset);
        let right = env.emulator.minimal_actions()[2];
        assert_ne!(right, 2, "Breakout's minimal action 2 is RIGHT, not ALE's UP");
        let seed = 3;
        let mut observation = vec![0.0; FRAME_STACK * SIZE * SIZE];
        env.reset(Some(seed), &mut observation).unwrap();

        let replay = |second_action: i32| -> Vec<u8> {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let ale_seed = rng.random::<i32>() & i32::MAX;
            let noops = rng.random_range(1..=NOOP_MAX);
            let mut emulator =
                Emulator::new(&rom, ale_seed, STICKY_ACTION_PROBABILITY, MAX_FRAMES_PER_GAME)
                    .unwrap();
            emulator.reset();
            (0..noops).for_each(|_| _ = emulator.act(NOOP));
            (0..FRAME_SKIP).for_each(|_| _ = emulator.act(FIRE));
            (0..FRAME_SKIP).for_each(|_| _ = emulator.act(second_action));
            let mut screen = vec![0; env.last_frame.len()];
            emulator.grayscale(&mut screen);
            screen
        };
        assert!(env.last_frame == replay(right), "the reset's last screen is FIRE then RIGHT's");
        assert!(env.last_frame != replay(2), "and not FIRE then UP's");
    }

    fn fnv1a64(bytes: &[u8]) -> String {
        let mut hash: u64 = 0xCBF2_9CE4_8422_2325;
        for &b in bytes {
            hash = (hash ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3);
        }
        format!("{hash:016x}")
    }

    /// The newest 84x84 frame of an observation, as bytes.
    fn newest_frame(observation: &[f32]) -> Vec<u8> {
        observation[(FRAME_STACK - 1) * SIZE * SIZE..].iter().map(|&v| v as u8).collect()
    }

    /// Gymnasium's `AtariPreprocessing` over ale-py (`scripts/record_fixtures.py atari-preprocessing`:
    /// Breakout, sticky actions from ALE seed 0, 17 reset NOOPs, SB3's fire reset and episodic-life
    /// continuation) against this env on the same actions: every step's clipped reward, lives, termination
    /// and 84x84 frame (by digest; pixels kept every 10th step), the resets after lost lives included. The
    /// step that ends the game is the one exception: Gymnasium keeps the previous step's frames when the
    /// game ends before the last two frames of a skip, this env the game's final screen.
    #[test]
    fn preprocessing_matches_gymnasiums_atari_preprocessing() {
        use std::io::Read;
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/atari/breakout-preprocessing.json.gz");
        let mut text = String::new();
        flate2::read::GzDecoder::new(std::fs::File::open(&path).unwrap())
            .read_to_string(&mut text)
            .unwrap();
        let fixture: serde_json::Value = serde_json::from_str(&text).unwrap();
        let mut env = AtariEnv::new("ALE/Breakout-v5", roms_dir().join("breakout.bin")).unwrap();
        let minimal: Vec<i64> = fixture["minimal_actions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a.as_i64().unwrap())
            .collect();
        assert_eq!(
            env.emulator.minimal_actions().iter().map(|&a| i64::from(a)).collect::<Vec<_>>(),
            minimal
        );
        // A generator whose first draw is the fixture's NOOP count (the env draws it at its first reset).
        let noops = fixture["noops"].as_u64().unwrap() as u32;
        let seed = (0..)
            .find(|&k| ChaCha8Rng::seed_from_u64(k).random_range(1..=NOOP_MAX) == noops)
            .unwrap();
        env.rng = ChaCha8Rng::seed_from_u64(seed);
        let mut observation = vec![0.0; FRAME_STACK * SIZE * SIZE];
        let mut info = vec![0.0];
        env.reset(None, &mut observation).unwrap();
        let same_frame = |observation: &[f32], expected: &serde_json::Value, context: &str| {
            let frame = newest_frame(observation);
            if let Some(pixels) = expected["pixels"].as_str() {
                let differing = (0..frame.len())
                    .filter(|&i| {
                        u8::from_str_radix(&pixels[2 * i..2 * i + 2], 16).unwrap() != frame[i]
                    })
                    .count();
                assert_eq!(differing, 0, "{context}: {differing} of 7056 pixels differ");
            }
            assert_eq!(fnv1a64(&frame), expected["frame"].as_str().unwrap(), "{context}: frame");
        };
        same_frame(&observation, &fixture["reset"], "the first reset");
        let steps = fixture["steps"].as_array().unwrap();
        assert!(steps.len() > 100 && steps.last().unwrap()["game_over"] == true);
        let mut lives_lost = 0;
        for (t, expected) in steps.iter().enumerate() {
            let context = format!("step {t}");
            let action = expected["action"].as_f64().unwrap() as f32;
            let step = env.step(&[action], &mut observation, &mut info).unwrap();
            let reward = expected["reward"].as_f64().unwrap();
            assert_eq!(
                step.reward,
                reward.signum() * f64::from(reward != 0.0),
                "{context}: reward"
            );
            assert_eq!(info[0], expected["lives"].as_f64().unwrap(), "{context}: lives");
            let game_over = expected["game_over"].as_bool().unwrap();
            if game_over {
                assert!(
                    step.terminated && env.finished_episode().is_some(),
                    "{context}: game over"
                );
                break;
            }
            same_frame(&observation, expected, &context);
            if let Some(reset) = expected.get("reset") {
                assert!(step.terminated, "{context}: a lost life ends the training episode");
                env.reset(None, &mut observation).unwrap();
                same_frame(&observation, reset, &format!("{context}: the reset after a lost life"));
                lives_lost += 1;
            } else {
                assert!(!step.terminated, "{context}: not terminated");
            }
        }
        assert_eq!(lives_lost, 4, "Breakout's five lives: four continuations, then the game ends");
    }

    #[test]
    fn names_map_to_rom_files_and_back() {
        assert_eq!(snake_case("SpaceInvaders"), "space_invaders");
        assert_eq!(snake_case("Pong"), "pong");
        assert_eq!(camel_case("montezuma_revenge"), "MontezumaRevenge");
    }
}
