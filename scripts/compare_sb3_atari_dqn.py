#!/usr/bin/env python3
"""One SB3 DQN run on an Atari game with RL-X's DQN defaults but a shorter epsilon decay (those of rlx-rs's
side in scripts/compare-atari-dqn), logged like rlx-rs's progress.csv: a row every LOG_EVERY env steps with
`step` and `rollout/episode_return`, the mean score of the whole games (all lives, unclipped: SB3's Monitor sits under
the Atari wrappers) that ended in it, empty when none did.

The same on both sides: the Nature CNN (512 units, then a linear Q head), Adam at 3e-4, replay of 100k
transitions, batch 32, random actions for the first 20k steps, a gradient step every 4 env steps, the target
copied every 8000, gamma 0.99, epsilon from 1.0 to 0.01 over 100k steps (RL-X: 250k, too long for the budget
here), the Huber loss (rlx-rs's default; RL-X squares the error), no gradient clipping (SB3's default of 10 is
turned off: RL-X and rlx-rs have none). One difference SB3 imposes: its epsilon decays from step 0 (to 0.01 at
step 120k, where rlx-rs's, decaying over 100k steps from learning_starts, reaches it); before step 20k both
act uniformly at random.

Resumable: every SAVE_EVERY env steps the model (weights, Adam, step count), its replay buffer and the curve
so far are saved under STATE_DIR; a rerun continues from there. The env restarts its game on resume (SB3
cannot save it), which costs at most one partial game.
Usage: compare_sb3_atari_dqn.py GAME SEED TOTAL_STEPS OUT_CSV STATE_DIR
"""

import csv
import os
import shutil
import sys

import ale_py
import gymnasium as gym
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_atari_env
from stable_baselines3.common.vec_env import VecFrameStack

LEARNING_STARTS, EPSILON_DECAY_STEPS = 20_000, 100_000
LOG_EVERY, SAVE_EVERY = 1000, 50_000


class IntervalScores(BaseCallback):
    def __init__(self, curve_path, state_dir):
        super().__init__()
        self.curve_path, self.state_dir, self.scores = curve_path, state_dir, []

    def _on_step(self):
        for info in self.locals["infos"]:
            if "episode" in info:
                self.scores.append(info["episode"]["r"])
        if self.num_timesteps % LOG_EVERY == 0:
            mean = sum(self.scores) / len(self.scores) if self.scores else ""
            with open(self.curve_path, "a", newline="") as file:
                csv.writer(file).writerow([self.num_timesteps, mean])
            self.scores = []
        if self.num_timesteps % SAVE_EVERY == 0:
            save(self.model, self.curve_path, self.state_dir)
        return True


def save(model, curve_path, state_dir):
    # Model, buffer and curve each named by their step; the `step` file, renamed into place last, says which
    # set is whole: a kill at any point leaves the previous set named by it. Older sets are removed after.
    step = model.num_timesteps
    model.save_replay_buffer(os.path.join(state_dir, f"buffer-{step}.pkl"))
    shutil.copy(curve_path, os.path.join(state_dir, f"curve-{step}.csv"))
    model.save(os.path.join(state_dir, f"model-{step}.zip"))
    with open(os.path.join(state_dir, "step.tmp"), "w") as file:
        file.write(str(step))
    os.replace(os.path.join(state_dir, "step.tmp"), os.path.join(state_dir, "step"))
    for name in os.listdir(state_dir):
        if name.split("-")[0] in ("buffer", "curve", "model") and name.split("-")[1].split(".")[0] != str(step):
            os.remove(os.path.join(state_dir, name))


def main():
    game, seed, total, out, state_dir = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
    torch.set_num_threads(1)
    gym.register_envs(ale_py)
    os.makedirs(state_dir, exist_ok=True)
    env = make_atari_env(f"ALE/{game}-v5", n_envs=1, seed=seed,
                         env_kwargs={"frameskip": 1, "repeat_action_probability": 0.25})
    env = VecFrameStack(env, n_stack=4)
    curve_path = out + ".partial"
    step_file = os.path.join(state_dir, "step")
    if os.path.exists(step_file):
        step = open(step_file).read().strip()
        model = DQN.load(os.path.join(state_dir, f"model-{step}.zip"), env=env, device="cpu")
        model.load_replay_buffer(os.path.join(state_dir, f"buffer-{step}.pkl"))
        shutil.copy(os.path.join(state_dir, f"curve-{step}.csv"), curve_path)
    else:
        model = DQN("CnnPolicy", env, learning_rate=3e-4, buffer_size=100_000, learning_starts=LEARNING_STARTS,
                    batch_size=32, gamma=0.99, train_freq=4, gradient_steps=1, target_update_interval=8000,
                    exploration_initial_eps=1.0, exploration_final_eps=0.01,
                    exploration_fraction=(LEARNING_STARTS + EPSILON_DECAY_STEPS) / total, max_grad_norm=1e10,
                    seed=seed, device="cpu", verbose=0)
        with open(curve_path, "w", newline="") as file:
            csv.writer(file).writerow(["step", "rollout/episode_return"])
    remaining = total - model.num_timesteps
    if remaining > 0:
        model.learn(total_timesteps=remaining, reset_num_timesteps=False, callback=IntervalScores(curve_path, state_dir))
    os.replace(curve_path, out)


if __name__ == "__main__":
    main()
