#!/usr/bin/env python3
"""Gymnasium's own stepping speed, measured the way `envs bench` measures ours.

Actions are sampled before timing; auto-reset is Gymnasium's own (TimeLimit + vector autoreset).
Prints one JSON object: {"env", "mode", "nr_envs", "env_steps", "seconds", "steps_per_second"}.
Usage: .venv/bin/python scripts/bench_gymnasium.py ENV_ID MODE NR_ENVS STEPS
  MODE: single (gymnasium.make, reset on episode end), sync / async (gymnasium.make_vec), native
  (the env's own vectorised implementation, CartPole only).
"""

import json
import sys
import time

import gymnasium as gym
import numpy as np


def main():
    env_id, mode, nr_envs, steps = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    batches = 1024
    if mode == "single":
        env = gym.make(env_id)
        env.action_space.seed(0)
        actions = [env.action_space.sample() for _ in range(batches)]
        env.reset(seed=0)
        start = time.perf_counter()
        for i in range(steps):
            _, _, terminated, truncated, _ = env.step(actions[i % batches])
            if terminated or truncated:
                env.reset()
        seconds = time.perf_counter() - start
        env_steps = steps
    else:
        vectorization = {"sync": "sync", "async": "async", "native": "vector_entry_point"}[mode]
        env = gym.make_vec(env_id, num_envs=nr_envs, vectorization_mode=vectorization)
        env.action_space.seed(0)
        actions = [env.action_space.sample() for _ in range(batches)]
        env.reset(seed=0)
        vector_steps = -(-steps // nr_envs)
        start = time.perf_counter()
        for i in range(vector_steps):
            env.step(actions[i % batches])
        seconds = time.perf_counter() - start
        env_steps = vector_steps * nr_envs
        env.close()
    print(json.dumps({"env": env_id, "mode": mode, "nr_envs": nr_envs, "env_steps": env_steps,
                      "seconds": seconds, "steps_per_second": env_steps / seconds,
                      "gymnasium": gym.__version__, "numpy": np.__version__}))


if __name__ == "__main__":
    main()
