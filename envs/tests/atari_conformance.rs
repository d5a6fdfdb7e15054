//! Replays raw-emulator traces of `ale-py` 0.12.1 (recorded by `scripts/record_fixtures.py atari`: frame
//! skip 1, no sticky actions, random seed 0) and requires the same reward, lives, game-over flag and screen
//! (grayscale every frame, RGB every 50th, compared by FNV-1a digest) at every frame.
#![cfg(feature = "atari")]

use serde::Deserialize;
use std::io::Read;
use std::path::PathBuf;

#[derive(Deserialize)]
struct Fixture {
    game: String,
    minimal_actions: Vec<i32>,
    frames: Vec<Frame>,
}

#[derive(Deserialize)]
struct Frame {
    action: i32,
    reward: i32,
    lives: i32,
    game_over: bool,
    gray: String,
    rgb: Option<String>,
    #[serde(default)]
    reset: bool,
}

fn fnv1a64(bytes: &[u8]) -> String {
    let mut hash: u64 = 0xCBF2_9CE4_8422_2325;
    for &b in bytes {
        hash = (hash ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3);
    }
    format!("{hash:016x}")
}

fn replay(game: &str) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!("tests/fixtures/atari/{game}.json.gz"));
    let mut text = String::new();
    flate2::read::GzDecoder::new(std::fs::File::open(&path).unwrap())
        .read_to_string(&mut text)
        .unwrap();
    let fixture: Fixture = serde_json::from_str(&text).unwrap();
    assert_eq!(fixture.game, game);

    let rom = envs::atari::roms_dir().join(format!("{game}.bin"));
    let mut emulator = envs::atari::Emulator::new(&rom, 0, 0.0, 108_000).unwrap();
    assert_eq!(emulator.minimal_actions(), fixture.minimal_actions.as_slice());
    let (height, width) = emulator.screen_size();
    let (mut gray, mut rgb) = (vec![0u8; height * width], vec![0u8; height * width * 3]);
    for (t, frame) in fixture.frames.iter().enumerate() {
        let reward = emulator.act(frame.action);
        let context = format!("{game} frame {t}");
        assert_eq!(reward, frame.reward, "{context}: reward");
        assert_eq!(emulator.lives(), frame.lives, "{context}: lives");
        assert_eq!(emulator.game_over(), frame.game_over, "{context}: game over");
        emulator.grayscale(&mut gray);
        assert_eq!(fnv1a64(&gray), frame.gray, "{context}: grayscale screen");
        if let Some(expected) = &frame.rgb {
            emulator.rgb(&mut rgb);
            assert_eq!(&fnv1a64(&rgb), expected, "{context}: RGB screen");
        }
        if frame.reset {
            emulator.reset();
        }
    }
    assert!(fixture.frames.len() >= 3000);
}

#[test]
fn pong_matches_ale_py() {
    replay("pong");
}

#[test]
fn breakout_matches_ale_py_through_game_overs() {
    replay("breakout");
}

#[test]
fn space_invaders_matches_ale_py() {
    replay("space_invaders");
}
