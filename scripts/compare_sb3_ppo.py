#!/usr/bin/env python3
"""One SB3 PPO training run with rlx-rs's hyperparameters (the paper's PPO configuration), logged like
rlx-rs's progress.csv: a row per iteration with `step` and `rollout/episode_return`, the mean return of the
training episodes that ended during that iteration (empty when none did).
Usage: .venv-bench/bin/python scripts/compare_sb3_ppo.py ENV SEED TOTAL_STEPS OUT_CSV
"""

import csv
import math
import os
import sys

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

NR_ENVS, NR_STEPS, MINIBATCH, HIDDEN, EPOCHS = 24, 2048, 1536, 64, 10
if os.environ.get("RLX_SB3_PPO_SMALL") == "1":  # scripts/reproduce's plumbing check (RLX_REPRODUCE_SCALE)
    NR_ENVS, NR_STEPS, MINIBATCH, EPOCHS = 4, 256, 256, 2


class IterationReturns(BaseCallback):
    def __init__(self, writer):
        super().__init__()
        self.writer, self.returns = writer, []

    def _on_step(self):
        for info in self.locals["infos"]:
            if "episode" in info:  # added by SB3's Monitor wrapper when an episode ends
                self.returns.append(info["episode"]["r"])
        return True

    def _on_rollout_end(self):
        mean = sum(self.returns) / len(self.returns) if self.returns else ""
        self.writer.writerow([self.num_timesteps, mean])
        self.returns = []


def main():
    env_id, seed, total, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    torch.set_num_threads(1)
    env = make_vec_env(env_id, n_envs=NR_ENVS, seed=seed)
    model = PPO("MlpPolicy", env, learning_rate=3e-4, n_steps=NR_STEPS, batch_size=MINIBATCH, n_epochs=EPOCHS,
                gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                policy_kwargs=dict(net_arch=dict(pi=[HIDDEN, HIDDEN], vf=[HIDDEN, HIDDEN]),
                                   log_std_init=math.log(0.3)),
                device="cpu", seed=seed, verbose=0)
    with open(out, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["step", "rollout/episode_return"])
        model.learn(total_timesteps=total, callback=IterationReturns(writer))


if __name__ == "__main__":
    main()
