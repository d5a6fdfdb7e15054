#!/usr/bin/env python3
"""Plots rlx-rs against SB3 learning curves and prints the Markdown table for BENCHMARKS.md.

Reads DIR/{rlx,sb3}-ENV-SEED.csv (columns `step` and `rollout/episode_return`: the mean return of the training
episodes that ended in each log interval). The final return of a run is the mean of its rows in the last 10% of
its steps; the table gives the mean over seeds and the seeds' range, and whether rlx-rs's mean lies within
SB3's range (or above or below it); also each implementation's mean over the whole run (all rows, all seeds: the area under the
curve, which is less noisy than the final rows). Usage: plot_comparison.py DIR OUT_PNG TITLE ENV [ENV ...]
[--impls=PREFIX:LABEL,...]: other implementations than sb3 and rlx, the first the reference the others' means
are placed against (DIR/PREFIX-ENV-SEED.csv).
"""

import csv
import glob
import math
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read_curve(path):
    steps, returns, last = [], [], math.nan
    with open(path) as file:
        for row in csv.DictReader(file):
            value = row.get("rollout/episode_return", "")
            last = float(value) if value not in ("", None) else last  # no episode ended: keep the last mean
            steps.append(int(float(row.get("step") or row["global_step"])))
            returns.append(last)
    return steps, returns


def final_return(steps, returns):
    cutoff = 0.9 * steps[-1]
    tail = [r for s, r in zip(steps, returns) if s > cutoff and not math.isnan(r)]
    return sum(tail) / len(tail)


def main():
    folder, out_png, title = sys.argv[1], sys.argv[2], sys.argv[3]
    envs = [a for a in sys.argv[4:] if not a.startswith("--impls=")]
    impls = [("sb3", "SB3"), ("rlx", "rlx-rs")]
    for arg in sys.argv[4:]:
        if arg.startswith("--impls="):
            impls = [tuple(item.split(":", 1)) for item in arg[len("--impls="):].split(",")]
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:gray",
               "tab:pink", "tab:olive", "tab:cyan"]
    if len(impls) > len(colours):
        sys.exit(f"plot_comparison.py: at most {len(colours)} implementations in one plot, got {len(impls)}")
    figure, axes = plt.subplots(1, len(envs), figsize=(6 * len(envs), 4), squeeze=False)
    print(f"| env | implementation | seeds | final return, mean | final return, seed range | within {impls[0][1]}'s "
          "range | whole-run mean |")
    print("|---|---|---|---|---|---|---|")
    for axis, env in zip(axes[0], envs):
        sb3_range = None
        for index, ((impl, label), colour) in enumerate(zip(impls, colours)):
            paths = sorted(glob.glob(os.path.join(folder, f"{impl}-{env}-*.csv")))
            curves = [read_curve(p) for p in paths]
            if not curves:
                continue
            length = min(len(s) for s, _ in curves)
            steps = curves[0][0][:length]
            columns = list(zip(*(r[:length] for _, r in curves)))
            mean = [sum(c) / len(c) for c in columns]
            axis.plot(steps, mean, color=colour, label=f"{label} ({len(curves)} seeds)")
            axis.fill_between(steps, [min(c) for c in columns], [max(c) for c in columns], color=colour, alpha=0.2)
            finals = [final_return(s, r) for s, r in curves]
            finals_mean = sum(finals) / len(finals)
            within = ""
            if index == 0:
                sb3_range = (min(finals), max(finals))
            elif sb3_range is not None:
                low, high = sb3_range
                within = "yes" if low <= finals_mean <= high else ("above" if finals_mean > high else "below")
            rows = [r for _, curve in curves for r in curve[:length] if not math.isnan(r)]
            print(f"| {env} | {label} | {len(finals)} | {finals_mean:.0f} | {min(finals):.0f} .. {max(finals):.0f} "
                  f"| {within} | {sum(rows) / len(rows):.0f} |")
        axis.set_title(f"{env}: {title}")
        axis.set_xlabel("env steps")
        axis.set_ylabel("training episode return")
        axis.grid(alpha=0.3)
        axis.legend()
    figure.tight_layout()
    figure.savefig(out_png, dpi=100)


if __name__ == "__main__":
    main()
