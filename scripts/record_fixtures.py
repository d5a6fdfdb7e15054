#!/usr/bin/env python3
"""Records Gymnasium (and dm_control) reference traces that the Rust conformance tests replay.

For each environment and start: reset Gymnasium's env with a seed, read the physical state
(`env.unwrapped.state` for classic control, `data.qpos`/`data.qvel` for MuJoCo), then step with a fixed
action sequence, recording observation, reward, terminated, truncated (and MuJoCo's scalar `info`) at every
step. The Rust test sets the same state and replays the actions, so the two random streams (NumPy's PCG64,
our ChaCha8) never need to agree. MuJoCo traces use the `mujoco==3.17.0` bindings, the same physics binary
rlx-rs links.

DeepMind Control traces (`dmc`) come from `dm-control==1.0.50` on the same MuJoCo; they start from dm_control's
own random initial state (recorded as qpos/qvel, plus the reacher's target) and run whole 1000-step episodes.

Atari traces (`atari`) are the raw ALE emulator of `ale-py==0.12.1`, frame by frame, without sticky actions.
The preprocessing trace (`atari-preprocessing`) is Gymnasium's `AtariPreprocessing` (frame skip 4, max of the
last two frames, 84x84 grayscale by OpenCV's area resize) over `ALE/Breakout-v5` with sticky actions (ALE's
random seed 0), a fixed number of reset NOOPs, SB3's fire reset and its episodic-life continuation (one NOOP
step, then FIRE and action 2): it needs `opencv-python-headless` (pinned in scripts/requirements-atari.txt)
besides .venv's packages.

Usage: scripts/fixtures [classic|mujoco|dmc|atari|atari-preprocessing]  (the pinned packages of .venv)
Output: envs/tests/fixtures/classic/<id>.json, envs/tests/fixtures/{mujoco,dmc,atari}/<id>.json.gz
"""

import argparse
import gzip
import json
import math
import pathlib

import gymnasium as gym
import numpy as np


def f32(value):
    """A float32 as the shortest decimal that reads back as the same float32 (keeps fixtures small)."""
    return float(str(np.float32(value)))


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


MUJOCO_IDS = [f"{name}-{version}" for version in ("v5", "v4") for name in (
    "Humanoid", "HalfCheetah", "Hopper", "Walker2d", "Ant", "Swimmer", "Reacher", "InvertedPendulum",
    "InvertedDoublePendulum", "HumanoidStandup")] + ["Pusher-v5"]
MUJOCO_STEPS_PER_START = 300
MUJOCO_MIN_STEPS = 600


def record_mujoco_start(env_id, seed, gentle):
    """One start: up to 300 steps or the episode's end. Gentle starts scale random actions by 0.1, which
    keeps the walkers up for longer; the others usually fall, covering termination."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    data = env.unwrapped.data
    episode = {"seed": seed, "policy": "gentle" if gentle else "random",
               "qpos": data.qpos.tolist(), "qvel": data.qvel.tolist(),
               "initial_observation": [f32(v) for v in obs], "actions": [], "steps": []}
    for _ in range(MUJOCO_STEPS_PER_START):
        action = env.action_space.sample()
        if gentle:
            action = (action * np.float32(0.1)).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        scalars = {k: float(v) for k, v in info.items() if np.ndim(v) == 0}
        episode["actions"].append([f32(v) for v in action])
        episode["steps"].append({"observation": [f32(v) for v in obs], "reward": float(reward),
                                 "terminated": bool(terminated), "truncated": bool(truncated), "info": scalars})
        if terminated or truncated:
            break
    env.close()
    return episode


def record_mujoco(out):
    out.mkdir(parents=True, exist_ok=True)
    import mujoco
    for env_id in MUJOCO_IDS:
        episodes, seed = [], 0
        while len(episodes) < 2 or sum(len(e["steps"]) for e in episodes) < MUJOCO_MIN_STEPS:
            seed += 1
            episodes.append(record_mujoco_start(env_id, seed, gentle=seed % 2 == 0))
        document = {"env_id": env_id, "gymnasium_version": gym.__version__, "mujoco_version": mujoco.__version__,
                    "episodes": episodes}
        path = out / f"{env_id}.json.gz"
        # mtime=0 keeps a regenerated, unchanged fixture byte-identical.
        with gzip.GzipFile(path, "wb", mtime=0) as f:
            f.write(to_json(document).encode())
        lengths = [len(e["steps"]) for e in episodes]
        ends = sum(e["steps"][-1]["terminated"] for e in episodes)
        print(f"{env_id}: {len(episodes)} starts, lengths {lengths}, {ends} terminated -> {path}")


# (env id, dm_control domain, task): the tasks `envs` implements.
DMC_TASKS = [(f"dmc/{domain}-{task}", domain, task) for domain, task in [
    ("cartpole", "balance"), ("cartpole", "balance_sparse"), ("cartpole", "swingup"), ("cartpole", "swingup_sparse"),
    ("cheetah", "run"), ("walker", "stand"), ("walker", "walk"), ("walker", "run"), ("hopper", "stand"),
    ("hopper", "hop"), ("reacher", "easy"), ("reacher", "hard"), ("finger", "spin"), ("ball_in_cup", "catch"),
    ("pendulum", "swingup")]]
DMC_STARTS = 2


def ball_in_cup_start(physics):
    """The ball resting in the cup's target zone: the ball's slide offsets that put it on the target site."""
    qpos = np.zeros(physics.model.nq)
    with physics.reset_context():
        physics.data.qpos[:] = qpos
    target, ball = physics.named.data.site_xpos["target"], physics.named.data.xpos["ball"]
    qpos[physics.model.jnt_qposadr[physics.model.name2id("ball_x", "joint")]] = target[0] - ball[0]
    qpos[physics.model.jnt_qposadr[physics.model.name2id("ball_z", "joint")]] = target[2] - ball[2]
    return qpos, np.zeros(physics.model.nv)


def finger_spinning_start(physics):
    """The spinner already turning at -20 rad/s (the reward pays below -15)."""
    qpos, qvel = physics.data.qpos.copy(), np.zeros(physics.model.nv)
    qvel[physics.model.jnt_dofadr[physics.model.name2id("hinge", "joint")]] = -20.0
    return qpos, qvel


def still_start(qpos):
    return lambda physics: (np.asarray(qpos, dtype=np.float64), np.zeros(physics.model.nv))


# Second starts for tasks whose rewards random actions rarely earn, chosen so the trace covers the paid branch.
DMC_REWARDING_STARTS = {
    "dmc/cartpole-swingup_sparse": still_start([0.0, 0.01]),
    "dmc/cartpole-balance_sparse": still_start([0.0, 0.0]),
    "dmc/hopper-stand": lambda physics: (np.zeros(physics.model.nq), np.zeros(physics.model.nv)),
    "dmc/hopper-hop": lambda physics: (np.zeros(physics.model.nq), np.zeros(physics.model.nv)),
    "dmc/finger-spin": finger_spinning_start,
    "dmc/ball_in_cup-catch": ball_in_cup_start,
    "dmc/pendulum-swingup": still_start([0.02]),
}


def dmc_task_state(env_id, physics):
    """Model parameters the task randomises per episode (what Rust's `set_state` takes as `task`)."""
    if env_id.startswith("dmc/reacher-"):
        return physics.named.model.geom_pos["target", ["x", "y"]].tolist()
    return []


def flat(observation):
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in observation.values()])


def record_dmc_start(env_id, domain, task, seed):
    """One whole episode (1000 steps, ending in truncation) from dm_control's own random start (or, for the
    second start of a task with a sparse reward, a start in its paid region: DMC_REWARDING_STARTS). The start is
    re-imposed through `reset_context` (reset, set qpos/qvel, forward without actuation), exactly what Rust's
    `set_state` does, so solver warm starts and the clock agree too. Actions are uniform in [-1, 1] at
    float32 precision; the second start scales them by 0.3."""
    from dm_control import suite
    env = suite.load(domain, task, task_kwargs={"random": seed})
    env.reset()
    physics = env.physics
    qpos, qvel = physics.data.qpos.copy(), physics.data.qvel.copy()
    if seed == 2 and env_id in DMC_REWARDING_STARTS:
        qpos, qvel = DMC_REWARDING_STARTS[env_id](physics)
    with physics.reset_context():
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = qvel
    obs = flat(env.task.get_observation(physics))
    rng = np.random.default_rng(seed)
    scale = 1.0 if seed % 2 == 1 else 0.3
    nu = env.action_spec().shape[0]
    episode = {"seed": seed, "policy": "random" if scale == 1.0 else "gentle", "qpos": qpos.tolist(),
               "qvel": qvel.tolist(), "task": dmc_task_state(env_id, physics),
               "initial_observation": [f32(v) for v in obs], "actions": [], "steps": []}
    while True:
        action = (rng.uniform(-1, 1, nu) * scale).astype(np.float32)
        step = env.step(action.astype(np.float64))
        episode["actions"].append([f32(v) for v in action])
        episode["steps"].append({"observation": [f32(v) for v in flat(step.observation)],
                                 "reward": float(step.reward), "terminated": False, "truncated": step.last(),
                                 "info": {}})
        if step.last():
            return episode


def record_dmc(out):
    out.mkdir(parents=True, exist_ok=True)
    import importlib.metadata
    import mujoco
    for env_id, domain, task in DMC_TASKS:
        episodes = [record_dmc_start(env_id, domain, task, seed) for seed in range(1, DMC_STARTS + 1)]
        document = {"env_id": env_id, "dm_control_version": importlib.metadata.version("dm-control"),
                    "mujoco_version": mujoco.__version__, "episodes": episodes}
        path = out / f"{env_id[len('dmc/'):]}.json.gz"
        with gzip.GzipFile(path, "wb", mtime=0) as f:
            f.write(to_json(document).encode())
        returns = [round(sum(s["reward"] for s in e["steps"]), 1) for e in episodes]
        print(f"{env_id}: {len(episodes)} episodes, returns {returns} -> {path}")


ATARI_GAMES = ["pong", "breakout", "space_invaders"]
ATARI_FRAMES = 3000


def fnv1a64(data):
    """FNV-1a, 64 bits: the frame digest the Rust test computes too."""
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


def record_atari(out):
    """The raw emulator (ALE 0.12.1, frame skip 1, no sticky actions, random seed 0): ATARI_FRAMES frames of
    random minimal-set actions, each held for 1-8 frames, resetting the game when it ends. Per frame: the
    action, reward, lives, game over, and digests of the grayscale screen (and, every 50 frames, RGB)."""
    out.mkdir(parents=True, exist_ok=True)
    import ale_py
    from ale_py import roms
    for game in ATARI_GAMES:
        ale = ale_py.ALEInterface()
        ale.setLoggerMode(ale_py.LoggerMode.Error)
        ale.setInt("random_seed", 0)
        ale.setFloat("repeat_action_probability", 0.0)
        ale.setInt("frame_skip", 1)
        ale.setInt("max_num_frames_per_episode", 108_000)
        ale.loadROM(roms.get_rom_path(game))
        actions = [a.value for a in ale.getMinimalActionSet()]
        rng = np.random.default_rng(0)
        frames, action, hold = [], actions[0], 0
        for t in range(ATARI_FRAMES):
            if hold == 0:
                action, hold = actions[rng.integers(len(actions))], int(rng.integers(1, 9))
            hold -= 1
            reward = ale.act(ale_py.Action(action))
            frame = {"action": action, "reward": int(reward), "lives": int(ale.lives()),
                     "game_over": bool(ale.game_over(with_truncation=False)),
                     "gray": fnv1a64(ale.getScreenGrayscale().tobytes())}
            if t % 50 == 0:
                frame["rgb"] = fnv1a64(ale.getScreenRGB().tobytes())
            frames.append(frame)
            if frame["game_over"]:
                ale.reset_game()
                frames[-1]["reset"] = True
        document = {"game": game, "ale_py_version": ale_py.__version__, "minimal_actions": actions,
                    "frames": frames}
        path = out / f"{game}.json.gz"
        with gzip.GzipFile(path, "wb", mtime=0) as f:
            f.write((json.dumps(document, separators=(",", ":")).replace('{"action"', '\n{"action"') + "\n").encode())
        score = sum(f["reward"] for f in frames)
        resets = sum("reset" in f for f in frames)
        print(f"{game}: {len(frames)} frames, score {score}, {resets} game overs -> {path}")


PREPROCESSING_NOOPS = 17
PREPROCESSING_STEPS = 1500


def record_atari_preprocessing(out):
    """Breakout through Gymnasium's AtariPreprocessing until the game ends (or PREPROCESSING_STEPS steps):
    random minimal-set actions; per step the action, reward, lives, terminated and the 84x84 frame's digest
    (and every 10th step its pixels, hex); after each lost life the episodic-life reset's frame."""
    out.mkdir(parents=True, exist_ok=True)
    import ale_py
    from ale_py import roms
    from gymnasium.wrappers import AtariPreprocessing

    gym.register_envs(ale_py)
    env = gym.make("ALE/Breakout-v5", frameskip=1, repeat_action_probability=0.25)
    # ALE's sticky-action generator from seed 0, as rlx-rs's AtariEnv::new seeds its emulator.
    env.unwrapped.ale.setInt("random_seed", 0)
    env.unwrapped.ale.loadROM(roms.get_rom_path("breakout"))
    preprocessed = AtariPreprocessing(env, noop_max=0, frame_skip=4, screen_size=84,
                                      terminal_on_life_loss=False, grayscale_obs=True)
    preprocessed.reset()
    for _ in range(PREPROCESSING_NOOPS):
        env.step(0)

    def frame_of(observation, t):
        record = {"frame": fnv1a64(observation.tobytes())}
        if t % 10 == 0:
            record["pixels"] = observation.tobytes().hex()
        return record

    def fire_reset():
        preprocessed.step(1)
        observation, *_ = preprocessed.step(2)
        return observation

    reset = frame_of(fire_reset(), 0)
    n = env.action_space.n
    rng = np.random.default_rng(0)
    lives = env.unwrapped.ale.lives()
    steps = []
    for t in range(PREPROCESSING_STEPS):
        action = int(rng.integers(n))
        observation, reward, terminated, truncated, _ = preprocessed.step(action)
        step = {"action": action, "reward": float(reward), "lives": int(env.unwrapped.ale.lives()),
                "game_over": bool(terminated), **frame_of(observation, t)}
        steps.append(step)
        if terminated or truncated:
            break
        if step["lives"] < lives:
            # SB3's EpisodicLifeEnv (one NOOP step), then FireResetEnv (FIRE, action 2).
            preprocessed.step(0)
            step["reset"] = frame_of(fire_reset(), 0)
        lives = step["lives"]
    document = {"game": "breakout", "ale_py_version": ale_py.__version__, "gymnasium_version": gym.__version__,
                "noops": PREPROCESSING_NOOPS, "minimal_actions": [int(a.value) for a in env.unwrapped._action_set],
                "reset": reset, "steps": steps}
    path = out / "breakout-preprocessing.json.gz"
    with gzip.GzipFile(path, "wb", mtime=0) as f:
        f.write((json.dumps(document, separators=(",", ":")).replace('{"action"', '\n{"action"') + "\n").encode())
    score = sum(s["reward"] for s in steps)
    print(f"breakout preprocessing: {len(steps)} steps, score {score}, game over {steps[-1]['game_over']} -> {path}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("family", nargs="?", choices=["classic", "mujoco", "dmc", "atari", "atari-preprocessing", "all"], default="all")
    parser.add_argument("--out", default=pathlib.Path(__file__).resolve().parent.parent / "envs/tests/fixtures",
                        type=pathlib.Path)
    args = parser.parse_args()
    if args.family in ("mujoco", "all"):
        record_mujoco(args.out / "mujoco")
    if args.family in ("classic", "all"):
        record_classic(args.out / "classic")
    if args.family in ("dmc", "all"):
        record_dmc(args.out / "dmc")
    if args.family in ("atari", "all"):
        record_atari(args.out / "atari")
    if args.family in ("atari-preprocessing", "all"):
        record_atari_preprocessing(args.out / "atari")


def record_classic(out):
    out.mkdir(parents=True, exist_ok=True)
    for env_id, starts in PLAN:
        episodes = [record_episode(env_id, seed, name, factory) for seed, name, factory in starts]
        ends = [("terminated" if e["steps"][-1]["terminated"] else "truncated") for e in episodes]
        document = {"env_id": env_id, "gymnasium_version": gym.__version__, "numpy_version": np.__version__,
                    "episodes": episodes}
        path = out / f"{env_id}.json"
        path.write_text(to_json(document))
        lengths = [len(e["steps"]) for e in episodes]
        print(f"{env_id}: {len(episodes)} episodes, lengths {lengths}, ends {ends} -> {path}")


if __name__ == "__main__":
    main()
