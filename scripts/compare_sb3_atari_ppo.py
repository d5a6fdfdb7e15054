#!/usr/bin/env python3
"""One SB3 PPO run on an Atari game with CleanRL's Atari settings (those of rlx-rs's side in
scripts/compare-atari-ppo), logged like rlx-rs's progress.csv: a row per iteration with `step` and
`rollout/episode_return`, the mean score of the whole games (all lives, unclipped: SB3's Monitor sits under
the Atari wrappers) that ended in it, empty when none did.

Resumable: every SAVE_EVERY iterations the model (weights, Adam, step count) and the curve so far are saved
under STATE_DIR; a rerun continues from there. The envs restart their games on resume (SB3 cannot save
them), which costs at most one partial game per copy.
Usage: compare_sb3_atari_ppo.py GAME SEED TOTAL_STEPS OUT_CSV STATE_DIR
"""

import csv
import os
import shutil
import sys

import ale_py
import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_atari_env
from stable_baselines3.common.vec_env import VecFrameStack

NR_ENVS, NR_STEPS, SAVE_EVERY = 8, 128, 25


def learning_rate(progress_remaining):
    # CleanRL's linear annealing to 0 over the run (rlx-rs: --anneal-learning-rate).
    return 2.5e-4 * progress_remaining


class IterationScores(BaseCallback):
    def __init__(self, curve_path, state_dir):
        super().__init__()
        self.curve_path, self.state_dir, self.scores, self.iterations = curve_path, state_dir, [], 0

    def _on_step(self):
        for info in self.locals["infos"]:
            if "episode" in info:
                self.scores.append(info["episode"]["r"])
        return True

    def _on_rollout_end(self):
        mean = sum(self.scores) / len(self.scores) if self.scores else ""
        with open(self.curve_path, "a", newline="") as file:
            csv.writer(file).writerow([self.num_timesteps, mean])
        self.scores = []
        self.iterations += 1
        if self.iterations % SAVE_EVERY == 0:
            save(self.model, self.curve_path, self.state_dir)


def save(model, curve_path, state_dir):
    # Model and curve together, each written aside and renamed, so a kill leaves the previous pair whole.
    model.save(os.path.join(state_dir, "model.tmp.zip"))
    shutil.copy(curve_path, os.path.join(state_dir, "curve.tmp.csv"))
    os.replace(os.path.join(state_dir, "curve.tmp.csv"), os.path.join(state_dir, "curve.csv"))
    os.replace(os.path.join(state_dir, "model.tmp.zip"), os.path.join(state_dir, "model.zip"))


def main():
    game, seed, total, out, state_dir = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
    torch.set_num_threads(1)
    gym.register_envs(ale_py)
    os.makedirs(state_dir, exist_ok=True)
    envs = make_atari_env(f"ALE/{game}-v5", n_envs=NR_ENVS, seed=seed,
                          env_kwargs={"frameskip": 1, "repeat_action_probability": 0.25})
    envs = VecFrameStack(envs, n_stack=4)
    curve_path = out + ".partial"
    checkpoint = os.path.join(state_dir, "model.zip")
    if os.path.exists(checkpoint) and os.path.exists(os.path.join(state_dir, "curve.csv")):
        model = PPO.load(checkpoint, env=envs, device="cpu")
        shutil.copy(os.path.join(state_dir, "curve.csv"), curve_path)
    else:
        model = PPO("CnnPolicy", envs, n_steps=NR_STEPS, batch_size=256, n_epochs=4, learning_rate=learning_rate,
                    clip_range=0.1, ent_coef=0.01, vf_coef=0.5, max_grad_norm=0.5, gamma=0.99, gae_lambda=0.95,
                    policy_kwargs={"share_features_extractor": False}, seed=seed, device="cpu", verbose=0)
        with open(curve_path, "w", newline="") as file:
            csv.writer(file).writerow(["step", "rollout/episode_return"])
    remaining = total - model.num_timesteps
    if remaining > 0:
        model.learn(total_timesteps=remaining, reset_num_timesteps=False,
                    callback=IterationScores(curve_path, state_dir))
    os.replace(curve_path, out)


if __name__ == "__main__":
    main()
