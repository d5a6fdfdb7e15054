#!/usr/bin/env python3
"""Atari stepping speed of the references, with the preprocessing rlx-rs applies (sticky actions 0.25, noop
reset, frame skip 4 with max pooling, 84x84 grayscale, 4-frame stack, episodic life, reward clipping), random
actions. Prints one JSON line.

Usage: bench_atari.py gymnasium|envpool GAME COPIES STEPS   (GAME as ale-py names it: Pong, Breakout)
"""
import json
import sys
import time

import numpy as np


def gymnasium_env(game, copies):
    import ale_py
    import gymnasium as gym

    gym.register_envs(ale_py)

    def make():
        env = gym.make(f"ALE/{game}-v5", frameskip=1, repeat_action_probability=0.25)
        env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84,
                                              terminal_on_life_loss=True, grayscale_obs=True)
        env = gym.wrappers.TransformReward(env, np.sign)
        return gym.wrappers.FrameStackObservation(env, 4)

    if copies == 1:
        return make(), False
    return gym.vector.SyncVectorEnv([make for _ in range(copies)]), True


def envpool_env(game, copies):
    import envpool

    env = envpool.make(f"{game}-v5", env_type="gymnasium", num_envs=copies, episodic_life=True,
                       reward_clip=True, repeat_action_probability=0.25, seed=0)
    return env, True


def main():
    impl, game, copies, steps = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    env, vector = (gymnasium_env if impl == "gymnasium" else envpool_env)(game, copies)
    env.reset(seed=0)
    space = env.action_space
    rng = np.random.default_rng(0)
    n = space.nvec[0] if vector and hasattr(space, "nvec") else (space.n if not vector else env.single_action_space.n)
    start = time.perf_counter()
    for _ in range(steps // copies):
        if vector:
            env.step(rng.integers(n, size=copies))
        else:
            _, _, terminated, truncated, _ = env.step(int(rng.integers(n)))
            if terminated or truncated:
                env.reset()
    seconds = time.perf_counter() - start
    done = steps // copies * copies
    print(json.dumps({"impl": impl, "game": game, "copies": copies, "steps": done, "seconds": seconds,
                      "steps_per_second": done / seconds, "frames_per_second": 4 * done / seconds}))


if __name__ == "__main__":
    main()
