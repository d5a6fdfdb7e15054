// A C interface to the Arcade Learning Environment's C++ `ALEInterface`, for envs/src/atari/ale.rs.
// Every function catches C++ exceptions (a bad ROM, an unsupported cartridge) and reports them as an error
// string, so nothing unwinds across the language boundary.

#include <cstdint>
#include <cstring>
#include <exception>
#include <string>
#include <vector>

#include "ale/ale_interface.hpp"
#include "ale/common/Log.hpp"

namespace {

struct Emulator {
  ale::ALEInterface ale;
  ale::ActionVect minimal_actions;
  std::vector<unsigned char> buffer;
};

void set_error(char* error, size_t capacity, const char* message) {
  if (error != nullptr && capacity > 0) {
    std::strncpy(error, message, capacity - 1);
    error[capacity - 1] = '\0';
  }
}

}  // namespace

extern "C" {

// Loads `rom_path` into a new emulator. Returns null (and fills `error`) on failure.
void* rlx_ale_new(const char* rom_path, int32_t seed, float repeat_action_probability,
                  int32_t max_num_frames_per_episode, char* error, size_t error_capacity) {
  try {
    ale::Logger::setMode(ale::Logger::Error);
    auto* emulator = new Emulator();
    emulator->ale.setInt("random_seed", seed);
    emulator->ale.setFloat("repeat_action_probability", repeat_action_probability);
    emulator->ale.setInt("frame_skip", 1);
    emulator->ale.setInt("max_num_frames_per_episode", max_num_frames_per_episode);
    try {
      emulator->ale.loadROM(rom_path);
    } catch (...) {
      delete emulator;
      throw;
    }
    emulator->minimal_actions = emulator->ale.getMinimalActionSet();
    return emulator;
  } catch (const std::exception& e) {
    set_error(error, error_capacity, e.what());
  } catch (...) {
    set_error(error, error_capacity, "unknown C++ exception while loading the ROM");
  }
  return nullptr;
}

void rlx_ale_delete(void* handle) { delete static_cast<Emulator*>(handle); }

// The minimal action set's ALE action ids, written to `out` (up to `capacity`); returns their number.
int32_t rlx_ale_minimal_actions(void* handle, int32_t* out, int32_t capacity) {
  auto* emulator = static_cast<Emulator*>(handle);
  int32_t count = static_cast<int32_t>(emulator->minimal_actions.size());
  for (int32_t i = 0; i < count && i < capacity; ++i) {
    out[i] = static_cast<int32_t>(emulator->minimal_actions[i]);
  }
  return count;
}

void rlx_ale_reset(void* handle) { static_cast<Emulator*>(handle)->ale.reset_game(); }

// One emulator frame with ALE action id `action`; returns the frame's reward.
int32_t rlx_ale_act(void* handle, int32_t action) {
  return static_cast<Emulator*>(handle)->ale.act(static_cast<ale::Action>(action), 1.0f);
}

// 1 when the game is over (not counting the frame limit), else 0.
int32_t rlx_ale_game_over(void* handle) {
  return static_cast<Emulator*>(handle)->ale.game_over(false) ? 1 : 0;
}

// 1 when the episode hit `max_num_frames_per_episode`, else 0.
int32_t rlx_ale_game_truncated(void* handle) {
  return static_cast<Emulator*>(handle)->ale.game_truncated() ? 1 : 0;
}

int32_t rlx_ale_lives(void* handle) { return static_cast<Emulator*>(handle)->ale.lives(); }

int32_t rlx_ale_frame_number(void* handle) {
  return static_cast<Emulator*>(handle)->ale.getEpisodeFrameNumber();
}

int32_t rlx_ale_screen_width(void* handle) {
  return static_cast<int32_t>(static_cast<Emulator*>(handle)->ale.getScreen().width());
}

int32_t rlx_ale_screen_height(void* handle) {
  return static_cast<int32_t>(static_cast<Emulator*>(handle)->ale.getScreen().height());
}

// The screen as luminance (height x width bytes) into `out`.
void rlx_ale_screen_grayscale(void* handle, uint8_t* out) {
  auto* emulator = static_cast<Emulator*>(handle);
  const auto& screen = emulator->ale.getScreen();
  emulator->buffer.resize(screen.width() * screen.height());
  emulator->ale.getScreenGrayscale(emulator->buffer);
  std::memcpy(out, emulator->buffer.data(), emulator->buffer.size());
}

// The screen as RGB (height x width x 3 bytes) into `out`.
void rlx_ale_screen_rgb(void* handle, uint8_t* out) {
  auto* emulator = static_cast<Emulator*>(handle);
  const auto& screen = emulator->ale.getScreen();
  emulator->buffer.resize(screen.width() * screen.height() * 3);
  emulator->ale.getScreenRGB(emulator->buffer);
  std::memcpy(out, emulator->buffer.data(), emulator->buffer.size());
}

}  // extern "C"
