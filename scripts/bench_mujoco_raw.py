#!/usr/bin/env python3
"""Python `mujoco`'s floor for the same loop as envs/examples/mujoco_raw.rs: random controls,
mj_step(nstep=frame_skip), Humanoid-v5's episode end and Gymnasium's reset. Prints one JSON object.
Usage: .venv/bin/python scripts/bench_mujoco_raw.py ASSETS_DIR/humanoid.xml 5 100000
"""

import json
import sys
import time

import mujoco
import numpy as np


def main():
    xml, frame_skip, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    model = mujoco.MjModel.from_xml_path(xml)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    low, high = model.actuator_ctrlrange.T
    controls = rng.uniform(low, high, size=(1024, model.nu))
    init_qpos, init_qvel = data.qpos.copy(), data.qvel.copy()

    def reset():
        mujoco.mj_resetData(model, data)
        data.qpos[:] = init_qpos + rng.uniform(-0.01, 0.01, size=model.nq)
        data.qvel[:] = init_qvel + rng.uniform(-0.01, 0.01, size=model.nv)
        mujoco.mj_forward(model, data)

    reset()
    episode_steps = episodes = 0
    start = time.perf_counter()
    for step in range(steps):
        data.ctrl[:] = controls[step % 1024]
        mujoco.mj_step(model, data, nstep=frame_skip)
        episode_steps += 1
        z = data.qpos[2]
        if not (1.0 < z < 2.0) or episode_steps == 1000:
            reset()
            episode_steps, episodes = 0, episodes + 1
    seconds = time.perf_counter() - start
    print(json.dumps({"model": xml, "frame_skip": frame_skip, "env_steps": steps, "episodes": episodes,
                      "seconds": seconds, "steps_per_second": steps / seconds, "mujoco": mujoco.__version__}))


if __name__ == "__main__":
    main()
