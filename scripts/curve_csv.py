#!/usr/bin/env python3
"""Keeps the learning curve of an rlx-rs run: copies `global_step` (as `step`) and the given columns of its
progress.csv into OUT_CSV, empty where a row lacks a value.
Usage: curve_csv.py PROGRESS_CSV OUT_CSV [COLUMN ...]   (default column: rollout/episode_return)
"""

import csv
import sys


def main():
    source, out = sys.argv[1], sys.argv[2]
    columns = sys.argv[3:] or ["rollout/episode_return"]
    with open(source) as file:
        rows = list(csv.DictReader(file))
    with open(out, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["step"] + columns)
        for row in rows:
            writer.writerow([row["global_step"]] + [row.get(c, "") for c in columns])


if __name__ == "__main__":
    main()
