#!/usr/bin/env python3
"""Turns RL-X's console log (`--runner.track_console=True`: one box of `│ name │ value │` rows per logging
step) into a learning curve in the format of scripts/curve_csv.py: `step` (RL-X's `steps/nr_env_steps`) and the
given columns, empty where a box lacks one. RL-X writes TensorBoard files through torch's SummaryWriter, which
its Flax-only stack here does not have; the console carries the same scalars (14 characters of each value).
A run resumed from a checkpoint (scripts/rlx-mpo-checkpoints.patch) appends to the same log and logs again the
steps its stopped predecessor had logged after that checkpoint: for each step the later box is kept.
Usage: rlx_console_csv.py CONSOLE_LOG OUT_CSV [COLUMN ...]   (default column: rollout/episode_return)
"""

import csv
import re
import sys

ROW = re.compile(r"│ (\S+)\s*│ (\S+)\s*│")


def boxes(lines):
    box = None
    for line in lines:
        if "┌" in line:
            box = {}
        elif "└" in line and box is not None:
            yield box
            box = None
        elif box is not None:
            match = ROW.search(line)
            if match:
                box[match.group(1)] = match.group(2)


def main():
    source, out = sys.argv[1], sys.argv[2]
    columns = sys.argv[3:] or ["rollout/episode_return"]
    with open(source, encoding="utf-8", errors="replace") as file:
        by_step = {int(float(box["steps/nr_env_steps"])): box for box in boxes(file) if "steps/nr_env_steps" in box}
    rows = [by_step[step] for step in sorted(by_step)]
    if not rows:
        sys.exit(f"rlx_console_csv: no logging box with steps/nr_env_steps in {source}")
    with open(out, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["step"] + columns)
        for box in rows:
            writer.writerow([box["steps/nr_env_steps"]] + [box.get(c, "") for c in columns])


if __name__ == "__main__":
    main()
