#!/usr/bin/env python3
"""Records Gymnasium reference traces that the Rust conformance tests replay.

For each environment and start: reset Gymnasium's env with a seed, read the physical state
(`env.unwrapped.state`), then step with a fixed action sequence until the episode ends, recording
observation, reward, terminated and truncated at every step. The Rust test sets the same state and
replays the actions, so the two random streams (NumPy's PCG64, our ChaCha8) never need to agree.

Usage: scripts/fixtures  (runs this with the pinned Gymnasium of .venv)
       .venv/bin/python scripts/record_fixtures.py [--out envs/tests/fixtures/classic]
"""

import argparse
import json
import math
import pathlib

import gymnasium as gym
import numpy as np


def f32(value):
    """A float32 as the Python float of the same value (JSON then round-trips it exactly)."""
    return float(np.float32(value))


# Policies that steer an episode to the branch we want to cover (termination, clipping, the time limit).
# Each maps the current observation and a seeded generator to an action.
def random_policy(env):
    return lambda obs, rng: env.action_space.sample()


def cartpole_balance(obs, rng):
    x, x_dot, theta, theta_dot = obs
    return int(theta + 0.5 * theta_dot + 0.05 * x + 0.1 * x_dot > 0)


def mountain_car_energy(obs, rng):
    return 2 if obs[1] >= 0 else 0


def continuous_energy(magnitude):
    return lambda obs, rng: np.array([magnitude if obs[1] >= 0 else -magnitude], dtype=np.float32)


def pendulum_swing(magnitude):
    # Pump energy with the velocity's sign; magnitudes above 2 exercise the torque clip.
    return lambda obs, rng: np.array([magnitude * math.copysign(1.0, obs[2])], dtype=np.float32)


def acrobot_pump(obs, rng):
    # Torque with the second joint's velocity adds energy; a little noise breaks symmetric cycles.
    if rng.random() < 0.1:
        return int(rng.integers(3))
    return 2 if obs[5] > 0 else 0


# (env id, [(seed, policy name, policy factory)]): at least three starts each, covering both ways to end.
PLAN = [
    ("CartPole-v1", [(1, "random", random_policy), (2, "random", random_policy),
                     (3, "balance", lambda env: cartpole_balance), (4, "balance", lambda env: cartpole_balance)]),
    ("Pendulum-v1", [(1, "random", random_policy), (2, "random", random_policy),
                     (3, "swing-clipped", lambda env: pendulum_swing(3.0))]),
    ("MountainCar-v0", [(1, "random", random_policy), (2, "random", random_policy),
                        (3, "energy", lambda env: mountain_car_energy),
                        (4, "energy", lambda env: mountain_car_energy)]),
    ("MountainCarContinuous-v0", [(1, "random", random_policy), (2, "energy", lambda env: continuous_energy(1.0)),
                                  (3, "energy-out-of-range", lambda env: continuous_energy(1.3))]),
    ("Acrobot-v1", [(1, "random", random_policy), (2, "random", random_policy),
                    (3, "pump", lambda env: acrobot_pump), (4, "pump", lambda env: acrobot_pump)]),
]


def record_episode(env_id, seed, policy_name, policy_factory):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    policy = policy_factory(env)
    init_state = [float(v) for v in np.asarray(env.unwrapped.state, dtype=np.float64)]
    episode = {"seed": seed, "policy": policy_name, "init_state": init_state,
               "initial_observation": [f32(v) for v in obs], "actions": [], "steps": []}
    while True:
        action = policy(obs, rng)
        obs, reward, terminated, truncated, _ = env.step(action)
        episode["actions"].append([f32(v) for v in np.atleast_1d(action)])
        episode["steps"].append({"observation": [f32(v) for v in obs], "reward": float(reward),
                                 "terminated": bool(terminated), "truncated": bool(truncated)})
        if terminated or truncated:
            return episode


def to_json(document):
    """Compact JSON with one step per line, so a regenerated fixture diffs readably."""
    text = json.dumps(document, separators=(",", ":"))
    return text.replace('{"observation"', '\n{"observation"') + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=pathlib.Path(__file__).resolve().parent.parent / "envs/tests/fixtures/classic",
                        type=pathlib.Path)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for env_id, starts in PLAN:
        episodes = [record_episode(env_id, seed, name, factory) for seed, name, factory in starts]
        ends = [("terminated" if e["steps"][-1]["terminated"] else "truncated") for e in episodes]
        document = {"env_id": env_id, "gymnasium_version": gym.__version__, "numpy_version": np.__version__,
                    "episodes": episodes}
        path = args.out / f"{env_id}.json"
        path.write_text(to_json(document))
        lengths = [len(e["steps"]) for e in episodes]
        print(f"{env_id}: {len(episodes)} episodes, lengths {lengths}, ends {ends} -> {path}")


if __name__ == "__main__":
    main()
