#!/usr/bin/env python3
"""SB3's SAC with rlx-rs's (RL-X's) hyperparameters, timed over the training phase only.

Times env steps LEARNING_STARTS..LEARNING_STARTS+STEPS (each with one gradient step), after the random warm-up.
Prints one JSON object. Usage: .venv-bench/bin/python scripts/bench_sb3_sac.py ENV HIDDEN THREADS STEPS
"""

import json
import sys
import time

import gymnasium as gym
import stable_baselines3
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

LEARNING_STARTS = 5000


class TrainingPhaseTimer(BaseCallback):
    def __init__(self, steps):
        super().__init__()
        self.steps, self.started, self.seconds = steps, None, None

    def _on_step(self):
        if self.num_timesteps == LEARNING_STARTS:
            self.started = time.perf_counter()
        if self.num_timesteps == LEARNING_STARTS + self.steps:
            self.seconds = time.perf_counter() - self.started
            return False
        return True


def main():
    env_id, hidden, threads, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    torch.set_num_threads(threads)
    model = SAC("MlpPolicy", gym.make(env_id), learning_rate=3e-4, buffer_size=1_000_000,
                learning_starts=LEARNING_STARTS, batch_size=256, tau=0.005, gamma=0.99, train_freq=1,
                gradient_steps=1, ent_coef="auto", policy_kwargs=dict(net_arch=[hidden, hidden]),
                device="cpu", seed=1, verbose=0)
    timer = TrainingPhaseTimer(steps)
    model.learn(total_timesteps=LEARNING_STARTS + steps + 1, callback=timer)
    print(json.dumps({"impl": "sb3", "env": env_id, "hidden": hidden, "threads": threads, "steps": steps,
                      "seconds": timer.seconds, "steps_per_second": steps / timer.seconds,
                      "sb3": stable_baselines3.__version__, "torch": torch.__version__}))


if __name__ == "__main__":
    main()
