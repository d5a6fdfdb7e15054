#!/usr/bin/env python3
"""sb3-contrib's TQC with rlx-rs's (RL-X's) hyperparameters, timed over the training phase only.

Times STEPS env steps (each with one gradient step) that start 200 steps after LEARNING_STARTS random ones.
Prints one JSON object. Usage: .venv-bench/bin/python scripts/bench_sb3_tqc.py ENV HIDDEN THREADS STEPS
"""

import json
import sys
import time

import gymnasium as gym
import sb3_contrib
import torch
from stable_baselines3.common.callbacks import BaseCallback

ENV, HIDDEN, THREADS, STEPS = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
LEARNING_STARTS = 1000
START = LEARNING_STARTS + 200


class TrainingPhaseTimer(BaseCallback):
    def __init__(self):
        super().__init__()
        self.started, self.seconds = None, None

    def _on_step(self):
        if self.num_timesteps == START:
            self.started = time.perf_counter()
        if self.num_timesteps == START + STEPS:
            self.seconds = time.perf_counter() - self.started
            return False
        return True


torch.set_num_threads(THREADS)
model = sb3_contrib.TQC("MlpPolicy", gym.make(ENV), device="cpu", learning_rate=3e-4, buffer_size=1_000_000,
                        learning_starts=LEARNING_STARTS, batch_size=256, tau=0.005, gamma=0.99, train_freq=1,
                        gradient_steps=1, ent_coef="auto", top_quantiles_to_drop_per_net=2,
                        policy_kwargs=dict(net_arch=[HIDDEN, HIDDEN], n_quantiles=25, n_critics=2), seed=1)
timer = TrainingPhaseTimer()
model.learn(total_timesteps=START + STEPS + 1, callback=timer)
print(json.dumps({"env": ENV, "hidden": HIDDEN, "threads": THREADS, "steps": STEPS, "seconds": timer.seconds,
                  "steps_per_second": STEPS / timer.seconds, "sb3_contrib": sb3_contrib.__version__,
                  "torch": torch.__version__}))
