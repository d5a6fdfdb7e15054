#!/usr/bin/env python3
"""One SB3 DQN training run with the hyperparameters of rlx-rs's CartPole test configuration
(tests/tests/dqn.rs), logged like rlx-rs's progress.csv (see compare_sb3_sac.py for the columns).

The same: two hidden layers of 256 ReLU units, Adam at 1e-3 annealed linearly to 0 over the run, replay of
100k, batch 64, learning from step 1000, one gradient step every 2 env steps, the target copied every 256,
Huber loss, gamma 0.99, epsilon from 1.0 to 0.01. Differences SB3 imposes: its epsilon decays from step 0 (to
0.01 at step 9000, where rlx-rs's reaches it), rlx-rs's from learning_starts (all actions before it are
random on both sides); SB3's gradient-norm clipping (10 by default) is turned off, as rlx-rs has none.
Usage: .venv-bench/bin/python scripts/compare_sb3_dqn.py ENV SEED TOTAL_STEPS LOG_EVERY OUT_CSV
"""

import csv
import sys

import gymnasium as gym
import torch
from stable_baselines3 import DQN

from compare_sb3_sac import IntervalReturns


def main():
    env_id, seed, total, log_every, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), \
        sys.argv[5]
    torch.set_num_threads(1)
    model = DQN("MlpPolicy", gym.make(env_id), learning_rate=lambda remaining: 1e-3 * remaining,
                buffer_size=100_000, learning_starts=1000, batch_size=64, gamma=0.99, train_freq=2,
                gradient_steps=1, target_update_interval=256, exploration_initial_eps=1.0,
                exploration_final_eps=0.01, exploration_fraction=9000 / total, max_grad_norm=1e10,
                policy_kwargs=dict(net_arch=[256, 256]), device="cpu", seed=seed, verbose=0)
    with open(out, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["step", "rollout/episode_return", "rollout/episode_return_last_100"])
        model.learn(total_timesteps=total, callback=IntervalReturns(log_every, writer))


if __name__ == "__main__":
    main()
