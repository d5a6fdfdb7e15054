#!/usr/bin/env python3
"""Records the algorithm keys of the RL-X Flax algorithms rlx-rs implements with their defaults (each
`rl_x/algorithms/<algorithm>/flax/default_config.py`'s `get_config`), as JSON for tests/tests/rlx_keys.rs, which
checks the README's key table against them and against each binary's `--mode show-config`.
Usage: RLX_REVISION=<short hash> PYTHONPATH=RLX_TREE .venv-rlx/bin/python scripts/record_rlx_keys.py \
  > tests/fixtures/rlx_keys.json       (scripts/rlx-peer.sh exports RLX_TREE from the `fetch` mirror)
"""

import importlib
import json
import os
import subprocess
import sys

ALGORITHMS = ["sac", "tqc", "redq", "droq", "aqe", "td3", "crossq", "dqn", "mpo", "ppo", "espo"]


def main():
    tree = importlib.import_module("rl_x").__path__[0]
    revision = os.environ.get("RLX_REVISION")
    try:
        revision = revision or subprocess.run(["git", "-C", tree, "rev-parse", "--short", "HEAD"], capture_output=True,
                                  text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        revision = revision or "unknown"
    keys = {}
    for algorithm in ALGORITHMS:
        module = importlib.import_module(f"rl_x.algorithms.{algorithm}.flax.default_config")
        config = module.get_config(f"{algorithm}.flax").to_dict()
        config.pop("name")
        keys[algorithm] = config
    json.dump({"rlx_revision": revision, "algorithms": keys}, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
