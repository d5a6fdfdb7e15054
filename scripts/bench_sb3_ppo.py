#!/usr/bin/env python3
"""SB3's PPO with the paper's configuration (24 envs in a DummyVecEnv, nr_steps 2048, minibatch 1536,
10 epochs, 64 hidden units), timed per phase: collection (rollout) and update, over ITERATIONS iterations.
Prints one JSON object. Usage: .venv-bench/bin/python scripts/bench_sb3_ppo.py ENV THREADS ITERATIONS
"""

import json
import math
import sys
import time

import stable_baselines3
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

NR_ENVS, NR_STEPS = 24, 2048


class PhaseTimer(BaseCallback):
    def __init__(self):
        super().__init__()
        self.rollout_started = self.rollout_ended = None
        self.collection, self.update = [], []

    def _on_rollout_start(self):
        now = time.perf_counter()
        if self.rollout_ended is not None:  # the update ran between the last rollout's end and now
            self.update.append(now - self.rollout_ended)
        self.rollout_started = now

    def _on_rollout_end(self):
        self.rollout_ended = time.perf_counter()
        self.collection.append(self.rollout_ended - self.rollout_started)

    def _on_step(self):
        return True


def main():
    env_id, threads, iterations = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    torch.set_num_threads(threads)
    env = make_vec_env(env_id, n_envs=NR_ENVS, seed=1)
    model = PPO("MlpPolicy", env, learning_rate=3e-4, n_steps=NR_STEPS, batch_size=1536, n_epochs=10, gamma=0.99,
                gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), log_std_init=math.log(0.3)),
                device="cpu", seed=1, verbose=0)
    timer = PhaseTimer()
    started = time.perf_counter()
    # One extra rollout start marks the end of the last update; learn() stops before collecting it.
    model.learn(total_timesteps=iterations * NR_ENVS * NR_STEPS, callback=timer)
    total = time.perf_counter() - started
    timer.update.append(total - sum(timer.collection) - sum(timer.update))  # the last update
    steps = NR_ENVS * NR_STEPS
    print(json.dumps({"impl": "sb3", "env": env_id, "threads": threads, "iterations": iterations,
                      "collection_steps_per_second": steps * iterations / sum(timer.collection),
                      "update_steps_per_second": steps * iterations / sum(timer.update),
                      "steps_per_second": steps * iterations / total,
                      "sb3": stable_baselines3.__version__, "torch": torch.__version__}))


if __name__ == "__main__":
    main()
