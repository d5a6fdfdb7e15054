"""SB3's PPO on an Atari game with CleanRL's Atari settings, timed from outside: the peer of
`scripts/bench-atari-ppo`.

The env is rlx-rs's preprocessing: ALE v5 with sticky actions 0.25, SB3's AtariWrapper (noop reset, frame
skip 4 with max pooling, episodic life, fire reset, 84x84 grayscale, reward clipping) and a 4-frame stack, 8
copies in a DummyVecEnv. PPO: 128 steps per copy, minibatches of 256, 4 epochs, lr 2.5e-4, clip 0.1,
entropy 0.01, value 0.5, global-norm clipping 0.5. `separate`: a Nature CNN for the policy and one for the
critic, as rlx-rs and RL-X build them; `shared`: SB3's default CnnPolicy, one torso for both (about half the
network work). One warm-up iteration, then `iterations` timed ones. Prints JSON.

Usage: bench_sb3_atari_ppo.py GAME THREADS separate|shared [ITERATIONS]
"""

import json
import sys
import time

import ale_py
import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_atari_env
from stable_baselines3.common.vec_env import VecFrameStack


def main() -> None:
    game, threads, torso = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    iterations = int(sys.argv[4]) if len(sys.argv) > 4 else 3
    torch.set_num_threads(threads)
    gym.register_envs(ale_py)
    envs = make_atari_env(
        f"ALE/{game}-v5",
        n_envs=8,
        seed=1,
        env_kwargs={"frameskip": 1, "repeat_action_probability": 0.25},
    )
    envs = VecFrameStack(envs, n_stack=4)
    model = PPO(
        "CnnPolicy",
        envs,
        n_steps=128,
        batch_size=256,
        n_epochs=4,
        learning_rate=2.5e-4,
        clip_range=0.1,
        ent_coef=0.01,
        vf_coef=0.5,
        max_grad_norm=0.5,
        gamma=0.99,
        gae_lambda=0.95,
        policy_kwargs={"share_features_extractor": torso == "shared"},
        seed=1,
        device="cpu",
        verbose=0,
    )
    per_iteration = 8 * 128
    model.learn(total_timesteps=per_iteration)
    start = time.perf_counter()
    model.learn(total_timesteps=iterations * per_iteration, reset_num_timesteps=False)
    seconds = time.perf_counter() - start
    print(json.dumps({"game": game, "threads": threads, "torso": torso,
                      "steps_per_second": iterations * per_iteration / seconds}))


if __name__ == "__main__":
    main()
