//! The Arcade Learning Environment's emulator, through the C shim `shim.cpp` (compiled by `build.rs`).

use anyhow::{bail, Result};
use std::ffi::{c_char, c_void, CString};
use std::path::Path;
use std::ptr::NonNull;

extern "C" {
    fn rlx_ale_new(
        rom_path: *const c_char,
        seed: i32,
        repeat_action_probability: f32,
        max_num_frames_per_episode: i32,
        error: *mut c_char,
        error_capacity: usize,
    ) -> *mut c_void;
    fn rlx_ale_delete(handle: *mut c_void);
    fn rlx_ale_minimal_actions(handle: *mut c_void, out: *mut i32, capacity: i32) -> i32;
    fn rlx_ale_reset(handle: *mut c_void);
    fn rlx_ale_act(handle: *mut c_void, action: i32) -> i32;
    fn rlx_ale_game_over(handle: *mut c_void) -> i32;
    fn rlx_ale_game_truncated(handle: *mut c_void) -> i32;
    fn rlx_ale_lives(handle: *mut c_void) -> i32;
    fn rlx_ale_frame_number(handle: *mut c_void) -> i32;
    fn rlx_ale_screen_width(handle: *mut c_void) -> i32;
    fn rlx_ale_screen_height(handle: *mut c_void) -> i32;
    fn rlx_ale_screen_grayscale(handle: *mut c_void, out: *mut u8);
    fn rlx_ale_screen_rgb(handle: *mut c_void, out: *mut u8);
}

/// One emulator with a ROM loaded, stepping one frame per [`Emulator::act`] (ALE's `frame_skip` 1).
pub struct Emulator {
    handle: NonNull<c_void>,
    minimal_actions: Vec<i32>,
    width: usize,
    height: usize,
}

// SAFETY: the emulator is owned by this value alone and never shared; ALE keeps no thread-local state.
unsafe impl Send for Emulator {}

impl Emulator {
    /// Loads `rom`. `repeat_action_probability` is ALE's sticky-action probability (v5: 0.25), `seed` its
    /// random seed (sticky actions), `max_frames` the frame limit after which an episode is truncated.
    pub fn new(
        rom: &Path,
        seed: i32,
        repeat_action_probability: f32,
        max_frames: i32,
    ) -> Result<Emulator> {
        let path = CString::new(rom.to_string_lossy().as_bytes())?;
        let mut error = vec![0u8; 512];
        // SAFETY: valid C strings and a writable error buffer of the given capacity.
        let handle = unsafe {
            rlx_ale_new(
                path.as_ptr(),
                seed,
                repeat_action_probability,
                max_frames,
                error.as_mut_ptr().cast(),
                error.len(),
            )
        };
        let Some(handle) = NonNull::new(handle) else {
            let end = error.iter().position(|&b| b == 0).unwrap_or(error.len());
            bail!(
                "ALE could not load {}: {}",
                rom.display(),
                String::from_utf8_lossy(&error[..end])
            );
        };
        let mut actions = vec![0i32; 32];
        // SAFETY: `handle` is a live emulator; `actions` holds 32 slots (ALE has 18 actions).
        let (count, width, height) = unsafe {
            let count = rlx_ale_minimal_actions(handle.as_ptr(), actions.as_mut_ptr(), 32);
            (count, rlx_ale_screen_width(handle.as_ptr()), rlx_ale_screen_height(handle.as_ptr()))
        };
        actions.truncate(count as usize);
        Ok(Emulator {
            handle,
            minimal_actions: actions,
            width: width as usize,
            height: height as usize,
        })
    }

    /// The game's minimal action set as ALE action ids (0 is NOOP, 1 FIRE, 2 UP, ...).
    pub fn minimal_actions(&self) -> &[i32] {
        &self.minimal_actions
    }

    pub fn screen_size(&self) -> (usize, usize) {
        (self.height, self.width)
    }

    pub fn reset(&mut self) {
        // SAFETY: live emulator (as in every method below).
        unsafe { rlx_ale_reset(self.handle.as_ptr()) }
    }

    /// One frame with ALE action id `action`; the frame's reward.
    pub fn act(&mut self, action: i32) -> i32 {
        unsafe { rlx_ale_act(self.handle.as_ptr(), action) }
    }

    /// The game ended (not counting the frame limit).
    pub fn game_over(&self) -> bool {
        unsafe { rlx_ale_game_over(self.handle.as_ptr()) != 0 }
    }

    /// The episode reached the frame limit.
    pub fn truncated(&self) -> bool {
        unsafe { rlx_ale_game_truncated(self.handle.as_ptr()) != 0 }
    }

    pub fn lives(&self) -> i32 {
        unsafe { rlx_ale_lives(self.handle.as_ptr()) }
    }

    pub fn episode_frame_number(&self) -> i32 {
        unsafe { rlx_ale_frame_number(self.handle.as_ptr()) }
    }

    /// The screen's luminance, `height * width` bytes, row-major.
    pub fn grayscale(&self, out: &mut [u8]) {
        assert_eq!(out.len(), self.height * self.width, "grayscale buffer size");
        unsafe { rlx_ale_screen_grayscale(self.handle.as_ptr(), out.as_mut_ptr()) }
    }

    /// The screen as RGB, `height * width * 3` bytes, row-major.
    pub fn rgb(&self, out: &mut [u8]) {
        assert_eq!(out.len(), self.height * self.width * 3, "RGB buffer size");
        unsafe { rlx_ale_screen_rgb(self.handle.as_ptr(), out.as_mut_ptr()) }
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        unsafe { rlx_ale_delete(self.handle.as_ptr()) }
    }
}
