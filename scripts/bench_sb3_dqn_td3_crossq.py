#!/usr/bin/env python3
"""SB3's TD3 (RL-X's TD3 defaults), sb3-contrib's CrossQ (RL-X's CrossQ defaults: 2048-unit critics) or DQN (rlx-rs's CartPole test configuration; on an ALE/ game, RL-X's DQN
defaults with the Nature CNN and the preprocessing of scripts/compare_sb3_atari_dqn.py), timed over the
training phase only: STEPS env steps that start 200 steps after the random warm-up. Prints one JSON object.
Usage: .venv-bench/bin/python scripts/bench_sb3_dqn_td3_crossq.py td3|crossq|dqn ENV THREADS STEPS
"""

import json
import sys
import time

import ale_py
import gymnasium as gym
import numpy as np
import stable_baselines3
import torch
from sb3_contrib import CrossQ
from stable_baselines3 import DQN, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_atari_env
from stable_baselines3.common.vec_env import VecFrameStack
from stable_baselines3.common.noise import NormalActionNoise

ALGO, ENV, THREADS, STEPS = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
LEARNING_STARTS = {"td3": 5000, "crossq": 5000, "dqn": 1000}[ALGO]
START = LEARNING_STARTS + 200


class TrainingPhaseTimer(BaseCallback):
    def __init__(self):
        super().__init__()
        self.started = self.seconds = None

    def _on_step(self):
        if self.num_timesteps == START:
            self.started = time.perf_counter()
        if self.num_timesteps == START + STEPS:
            self.seconds = time.perf_counter() - self.started
            return False
        return True


def main():
    torch.set_num_threads(THREADS)
    if ENV.startswith("ALE/"):
        gym.register_envs(ale_py)
        env = make_atari_env(ENV, n_envs=1, seed=1, env_kwargs={"frameskip": 1, "repeat_action_probability": 0.25})
        model = DQN("CnnPolicy", VecFrameStack(env, n_stack=4), learning_rate=3e-4, buffer_size=100_000,
                    learning_starts=LEARNING_STARTS, batch_size=32, train_freq=4, gradient_steps=1,
                    target_update_interval=8000, exploration_fraction=251_000 / (START + STEPS + 1),
                    exploration_final_eps=0.01, max_grad_norm=1e10, device="cpu", seed=1, verbose=0)
    elif ALGO == "crossq":
        env = gym.make(ENV)
        # PyTorch's batch-norm momentum is the weight of the new batch: RL-X's 0.99 of the running value.
        model = CrossQ("MlpPolicy", env, learning_rate=1e-3, buffer_size=1_000_000, learning_starts=LEARNING_STARTS,
                       batch_size=256, gamma=0.99, policy_delay=3,
                       policy_kwargs=dict(net_arch={"pi": [256, 256], "qf": [2048, 2048]}, batch_norm_momentum=0.01,
                                          renorm_warmup_steps=100_000),
                       device="cpu", seed=1, verbose=0)
    elif ALGO == "td3":
        env = gym.make(ENV)
        actions = env.action_space.shape[0]
        model = TD3("MlpPolicy", env, learning_rate=3e-4, buffer_size=1_000_000, learning_starts=LEARNING_STARTS,
                    batch_size=256, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, policy_delay=2,
                    action_noise=NormalActionNoise(np.zeros(actions), 0.1 * np.ones(actions)),
                    policy_kwargs=dict(net_arch=[256, 256]), device="cpu", seed=1, verbose=0)
    else:
        env = gym.make(ENV)
        model = DQN("MlpPolicy", env, learning_rate=1e-3, buffer_size=100_000, learning_starts=LEARNING_STARTS,
                    batch_size=64, train_freq=2, gradient_steps=1, target_update_interval=256,
                    exploration_final_eps=0.01, policy_kwargs=dict(net_arch=[256, 256]), device="cpu", seed=1,
                    verbose=0)
    timer = TrainingPhaseTimer()
    model.learn(total_timesteps=START + STEPS + 1, callback=timer)
    print(json.dumps({"algo": ALGO, "env": ENV, "threads": THREADS, "steps": STEPS,
                      "steps_per_second": STEPS / timer.seconds, "sb3": stable_baselines3.__version__,
                      "torch": torch.__version__}))


if __name__ == "__main__":
    main()
