#!/usr/bin/env python3
"""SB3's or SBX's SAC with rlx-rs's (RL-X's) hyperparameters, timed over the training phase only.

Times STEPS env steps (each with one gradient step) that start 200 steps after the random warm-up of
LEARNING_STARTS steps, so SBX's one-off JIT compilation (about 2 s in its first update) stays out.
Prints one JSON object. Usage: .venv-bench/bin/python scripts/bench_peer_sac.py sb3|sbx ENV HIDDEN THREADS STEPS
"""

import json
import os
import sys
import time

IMPL, ENV, HIDDEN, THREADS, STEPS = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
if IMPL == "sbx" and THREADS == 1:
    # Must be set before jax is imported: XLA's CPU backend otherwise runs an Eigen pool on every core.
    os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"

import gymnasium as gym  # noqa: E402
import stable_baselines3  # noqa: E402
import torch  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

LEARNING_STARTS = 5000
START = LEARNING_STARTS + 200


class TrainingPhaseTimer(BaseCallback):
    def __init__(self, steps):
        super().__init__()
        self.steps, self.started, self.seconds = steps, None, None

    def _on_step(self):
        if self.num_timesteps == START:
            self.started = time.perf_counter()
        if self.num_timesteps == START + self.steps:
            self.seconds = time.perf_counter() - self.started
            return False
        return True


def main():
    torch.set_num_threads(THREADS)  # SB3's networks, and the replay buffer SBX borrows from SB3
    versions = {"sb3": stable_baselines3.__version__, "torch": torch.__version__}
    kwargs = dict(learning_rate=3e-4, buffer_size=1_000_000, learning_starts=LEARNING_STARTS, batch_size=256,
                  tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, ent_coef="auto",
                  policy_kwargs=dict(net_arch=[HIDDEN, HIDDEN]), seed=1, verbose=0)
    if IMPL == "sbx":
        import jax
        import sbx

        model = sbx.SAC("MlpPolicy", gym.make(ENV), policy_delay=1, **kwargs)
        versions.update(sbx=sbx.__version__, jax=jax.__version__)
    else:
        model = stable_baselines3.SAC("MlpPolicy", gym.make(ENV), device="cpu", **kwargs)
    timer = TrainingPhaseTimer(STEPS)
    model.learn(total_timesteps=START + STEPS + 1, callback=timer)
    print(json.dumps({"impl": IMPL, "env": ENV, "hidden": HIDDEN, "threads": THREADS, "steps": STEPS,
                      "seconds": timer.seconds, "steps_per_second": STEPS / timer.seconds, **versions}))


if __name__ == "__main__":
    main()
