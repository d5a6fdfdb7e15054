#!/usr/bin/env python3
"""RL-X's own entry point (its experiments/experiment.py: the Runner, unchanged) with three Gymnasium
environments RL-X does not register itself, registered from outside RL-X as its experiments README describes:
`gym.mujoco.half_cheetah_v4`, `gym.mujoco.hopper_v4` and `gym.classic.pendulum_v1`. RL-X's gymnasium pin
(0.29.1) has no v5 MuJoCo tasks, so the comparisons in scripts/compare-rlx run v4 on both sides.

Each one reuses RL-X's own `gym.mujoco.humanoid_v4` environment code (its create_train_and_eval_env makes
`gym.make(config.environment.type)` behind RL-X's episode-statistics and info wrappers; its properties say flat
observations, continuous actions, numpy) with only `type` changed, so everything but the task is what RL-X
runs for Humanoid. Needs RL-X on PYTHONPATH; every argument goes to RL-X's runner.

Usage: PYTHONPATH=RLX_TREE python rlx_experiment.py --algorithm.name=espo.flax --environment.name=... [...]
"""

from rl_x.environments.environment_manager import register_environment
from rl_x.environments.gym.mujoco.humanoid_v4.create_env import create_train_and_eval_env
from rl_x.environments.gym.mujoco.humanoid_v4.default_config import get_config as humanoid_config
from rl_x.environments.gym.mujoco.humanoid_v4.general_properties import GeneralProperties
from rl_x.runner.runner import Runner

GYMNASIUM_IDS = {
    "gym.mujoco.half_cheetah_v4": "HalfCheetah-v4",
    "gym.mujoco.hopper_v4": "Hopper-v4",
    "gym.classic.pendulum_v1": "Pendulum-v1",
}


def config_for(gymnasium_id):
    def get_config(environment_name):
        config = humanoid_config(environment_name)
        config.type = gymnasium_id
        return config

    return get_config


if __name__ == "__main__":
    for name, gymnasium_id in GYMNASIUM_IDS.items():
        register_environment(name, config_for(gymnasium_id), create_train_and_eval_env, GeneralProperties)
    Runner().run()
