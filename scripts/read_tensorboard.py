#!/usr/bin/env python3
"""Prints every scalar of a TensorBoard run folder as JSON lines: {"tag", "step", "value"}.

Reads with TensorBoard's own EventAccumulator (what the TensorBoard UI uses), so a file it accepts here is
one TensorBoard displays. Used by envs/tests/tensorboard.rs.
Usage: .venv/bin/python scripts/read_tensorboard.py RUN_DIR
"""

import json
import sys

from tensorboard.backend.event_processing import event_accumulator


def main():
    run_dir = sys.argv[1]
    accumulator = event_accumulator.EventAccumulator(run_dir, size_guidance={event_accumulator.SCALARS: 0})
    accumulator.Reload()
    for tag in sorted(accumulator.Tags()["scalars"]):
        for event in accumulator.Scalars(tag):
            print(json.dumps({"tag": tag, "step": event.step, "value": event.value}))


if __name__ == "__main__":
    main()
