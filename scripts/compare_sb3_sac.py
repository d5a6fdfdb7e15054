#!/usr/bin/env python3
"""One SB3 SAC (or sb3-contrib TQC, or SB3 TD3) training run with rlx-rs's hyperparameters, logged like rlx-rs's progress.csv.

Writes a CSV with a row every LOG_EVERY env steps: `step`, `rollout/episode_return`, the mean return of the
training episodes that ended since the previous row (empty when none did), and
`rollout/episode_return_last_100`, SB3's 100-episode running mean: the same statistics rlx-rs logs.
TQC (ALGO tqc) uses RL-X's defaults: 2 critics x 25 quantiles, 2 dropped per net. TD3 (ALGO td3) uses RL-X's
defaults: Gaussian exploration noise 0.1 in SB3's [-1, 1] action units, target smoothing 0.2 clipped at 0.5,
policy delay 2 (SB3's actor loss is on the first critic only; RL-X and rlx-rs take the minimum of both).
CrossQ (ALGO crossq, sb3-contrib) uses RL-X's defaults but the width: HIDDEN units in the policy and the
critics alike, learning rate 1e-3, Adam beta1 0.5 (sb3-contrib's default for CrossQ), policy delay 3, Batch
Renormalization with momentum 0.99 of the running value (PyTorch's 0.01 of the new batch) and a 100k-step
warm-up, no target networks.
Usage: .venv-bench/bin/python scripts/compare_sb3_sac.py ENV SEED TOTAL_STEPS HIDDEN LOG_EVERY OUT_CSV [sac|tqc|td3|crossq]
"""

import csv
import sys

import gymnasium as gym
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback


class IntervalReturns(BaseCallback):
    def __init__(self, log_every, writer):
        super().__init__()
        self.log_every, self.writer, self.returns = log_every, writer, []

    def _on_step(self):
        for info in self.locals["infos"]:
            if "episode" in info:  # added by SB3's Monitor wrapper when an episode ends
                self.returns.append(info["episode"]["r"])
        if self.num_timesteps % self.log_every == 0:
            mean = sum(self.returns) / len(self.returns) if self.returns else ""
            # SB3's own rollout/ep_rew_mean: the last 100 episodes (its Monitor buffer).
            recent = [e["r"] for e in self.model.ep_info_buffer]
            last_100 = sum(recent) / len(recent) if recent else ""
            self.writer.writerow([self.num_timesteps, mean, last_100])
            self.returns = []
        return True


def main():
    env_id, seed, total, hidden, log_every, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), \
        int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
    algo = sys.argv[7] if len(sys.argv) > 7 else "sac"
    torch.set_num_threads(1)
    kwargs = dict(learning_rate=3e-4, buffer_size=1_000_000, learning_starts=5000, batch_size=256, tau=0.005,
                  gamma=0.99, train_freq=1, gradient_steps=1, ent_coef="auto", target_entropy="auto",
                  device="cpu", seed=seed, verbose=0)
    if algo == "td3":
        import numpy as np
        from stable_baselines3 import TD3
        from stable_baselines3.common.noise import NormalActionNoise

        env = gym.make(env_id)
        actions = env.action_space.shape[0]
        for key in ("ent_coef", "target_entropy"):
            kwargs.pop(key)
        model = TD3("MlpPolicy", env, policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5,
                    action_noise=NormalActionNoise(np.zeros(actions), 0.1 * np.ones(actions)),
                    policy_kwargs=dict(net_arch=[hidden, hidden]), **kwargs)
    elif algo == "tqc":
        from sb3_contrib import TQC

        model = TQC("MlpPolicy", gym.make(env_id), top_quantiles_to_drop_per_net=2,
                    policy_kwargs=dict(net_arch=[hidden, hidden], n_quantiles=25, n_critics=2), **kwargs)
    elif algo == "crossq":
        from sb3_contrib import CrossQ

        kwargs.pop("tau")  # no target networks
        kwargs["learning_rate"] = 1e-3
        model = CrossQ("MlpPolicy", gym.make(env_id), policy_delay=3,
                       policy_kwargs=dict(net_arch={"pi": [hidden, hidden], "qf": [hidden, hidden]},
                                          batch_norm_momentum=0.01, renorm_warmup_steps=100_000), **kwargs)
    else:
        model = SAC("MlpPolicy", gym.make(env_id), policy_kwargs=dict(net_arch=[hidden, hidden]), **kwargs)
    with open(out, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["step", "rollout/episode_return", "rollout/episode_return_last_100"])
        model.learn(total_timesteps=total, callback=IntervalReturns(log_every, writer))


if __name__ == "__main__":
    main()
