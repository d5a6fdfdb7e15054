#!/usr/bin/env python3
"""The figures and REPRODUCTION-<budget>.md of scripts/reproduce, from its run folder.

Reads DIR/<name>.csv (columns `step`, `rollout/episode_return`: the mean return of the training episodes that
ended in each log interval, and for SAC `rollout/episode_return_last_100`, the 100-episode running mean; the
same statistics for rlx-rs and SB3) and DIR/<name>.seconds (wall time).
Writes DIR/reward_curves.png (mean and standard-deviation band over seeds), DIR/relative_speed.png (steps/s
normalised by SB3 on CPU, with the seeds' standard deviation), DIR/beyond_the_paper.png, and
reproduction/REPRODUCTION-<folder name>.md with the tables behind each figure, the machine and the versions.
Usage: plot_reproduction.py DIR BUDGET SEEDS SAC_STEPS PPO_STEPS OFF_STEPS ON_STEPS [--root-copy]
(--root-copy also writes REPRODUCTION.md at the repository root, its figure links relative to the root.)
"""

import csv
import glob
import math
import os
import platform
import statistics
import subprocess
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read_curve(path, column="rollout/episode_return"):
    steps, returns, last = [], [], math.nan
    with open(path) as file:
        for row in csv.DictReader(file):
            value = row.get(column, "")
            last = float(value) if value not in ("", None) else last  # no episode ended: keep the last mean
            steps.append(int(float(row["step"])))
            returns.append(last)
    return steps, returns


def curves(folder, prefix, column="rollout/episode_return"):
    """The runs DIR/<prefix>-<seed>.csv, cut to the shortest, as (steps, per-seed returns)."""
    runs = [read_curve(p, column) for p in sorted(glob.glob(os.path.join(folder, f"{prefix}-*.csv")))]
    if not runs:
        return None
    length = min(len(s) for s, _ in runs)
    return runs[0][0][:length], [r[:length] for _, r in runs]


def band(axis, steps, runs, label, colour):
    mean, std = mean_std(runs)
    axis.plot(steps, mean, color=colour, label=f"{label} ({len(runs)} seeds)")
    axis.fill_between(steps, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)],
                      color=colour, alpha=0.2)


def mean_std(runs):
    """Per logged step: mean and standard deviation over seeds (NaN where a seed has no episode yet)."""
    columns = list(zip(*runs))
    complete = [not any(math.isnan(v) for v in c) for c in columns]
    return ([statistics.fmean(c) if ok else math.nan for c, ok in zip(columns, complete)],
            [statistics.pstdev(c) if ok else math.nan for c, ok in zip(columns, complete)])


def band_agreement(rlx, sb3):
    """Over rlx-rs's logged points (those where both sides have finished episodes), at SB3's nearest logged
    step: how many put rlx-rs's seed mean inside SB3's mean +- std band, how many have the two bands overlap,
    how many points there are, and the gaps between the two means relative to SB3's."""
    (rlx_steps, rlx_runs), (sb3_steps, sb3_runs) = rlx, sb3
    rlx_mean, rlx_std = mean_std(rlx_runs)
    sb3_mean, sb3_std = mean_std(sb3_runs)
    inside = overlap = total = 0
    gaps = []
    for step, value, spread in zip(rlx_steps, rlx_mean, rlx_std):
        nearest = min(range(len(sb3_steps)), key=lambda i: abs(sb3_steps[i] - step))
        if math.isnan(value) or math.isnan(sb3_mean[nearest]):
            continue
        total += 1
        gap = abs(value - sb3_mean[nearest])
        inside += gap <= sb3_std[nearest]
        overlap += gap <= sb3_std[nearest] + spread
        gaps.append(gap / max(abs(sb3_mean[nearest]), 1e-9))
    return inside, overlap, total, gaps


def checkpoints(steps, runs, count=5):
    """Mean +- std over seeds at `count` evenly spaced logged steps (the table behind a curve)."""
    mean, std = mean_std(runs)
    defined = [i for i, m in enumerate(mean) if not math.isnan(m)]
    picks = sorted({defined[round(k * (len(defined) - 1) / (count - 1))] for k in range(count)})
    return [(steps[i], mean[i], std[i]) for i in picks]


def final_returns(runs, steps):
    """Per seed: the mean of its rows in the last 10% of the steps."""
    cutoff = 0.9 * steps[-1]
    finals = []
    for run in runs:
        tail = [r for s, r in zip(steps, run) if s > cutoff and not math.isnan(r)]
        finals.append(statistics.fmean(tail) if tail else math.nan)
    return finals


def speeds(folder, pattern, steps):
    """Steps/s of each run matching DIR/<pattern>.seconds."""
    values = []
    for path in sorted(glob.glob(os.path.join(folder, f"{pattern}.seconds"))):
        with open(path) as file:
            values.append(steps / float(file.read()))
    return values


def command_output(command):
    try:
        return subprocess.run(command, capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return "unknown"


def main():
    folder, budget = sys.argv[1], sys.argv[2]
    seeds, sac_steps, ppo_steps, off_steps, on_steps = (int(a) for a in sys.argv[3:8])
    root_copy = "--root-copy" in sys.argv[8:]
    colours = {"rlx": "tab:orange", "sb3": "tab:blue"}
    report = [f"# Reproduction of the paper's results: `scripts/reproduce --budget {budget}`", ""]
    if budget == "small":
        report += ["What this budget can say: whether rlx-rs learns the way SB3 does over the first part of "
                   f"each curve ({sac_steps} SAC steps on Humanoid-v4, where the paper runs 1M; {ppo_steps} PPO "
                   f"steps on Walker2d-v4), with {seeds} seeds a side, and how fast each trains on this machine. It "
                   "cannot say where the curves end: the paper budget (`--budget paper`, 6 seeds, days of CPU) "
                   "does.", ""]
    else:
        report += ["The paper's budgets: 6 seeds a side, SAC 1M and PPO 5M steps, speed from separate runs of "
                   "50k SAC and 500k PPO steps.", ""]

    # 1. Reward parity.
    figure, axes = plt.subplots(1, 2, figsize=(12, 4))
    table = ["| task | implementation | seeds | final return, mean +- std | seed range |", "|---|---|---|---|---|"]
    curve_table = ["| task | implementation | " + " | ".join(f"point {i + 1}" for i in range(5)) + " |",
                   "|---|---|" + "---|" * 5]
    verdicts = []
    for axis, (algo, env, title) in zip(axes, [("sac", "Humanoid-v4", "SAC"), ("ppo", "Walker2d-v4", "PPO")]):
        # SAC as the paper plots it: SB3's 100-episode running mean (rlx-rs logs the same statistic).
        column = "rollout/episode_return_last_100" if algo == "sac" else "rollout/episode_return"
        found_by_impl, finals_by_impl = {}, {}
        for impl, label in [("sb3", "SB3"), ("rlx", "rlx-rs")]:
            found = curves(folder, f"{algo}-{impl}-{env}", column)
            if found is None:
                continue
            steps, runs = found
            found_by_impl[impl] = found
            band(axis, steps, runs, label, colours[impl])
            finals = final_returns(runs, steps)
            finals_by_impl[impl] = finals
            table.append(f"| {title} {env} | {label} | {len(runs)} | {statistics.fmean(finals):.0f} +- "
                         f"{statistics.pstdev(finals):.0f} | {min(finals):.0f} .. {max(finals):.0f} |")
            curve_table.append(f"| {title} {env} | {label} | " + " | ".join(
                f"{m:.0f} +- {d:.0f} @ {s}" for s, m, d in checkpoints(steps, runs)) + " |")
        if len(found_by_impl) == 2:
            inside, overlap, total, gaps = band_agreement(found_by_impl["rlx"], found_by_impl["sb3"])
            rlx_final = statistics.fmean(finals_by_impl["rlx"])
            sb3_finals = finals_by_impl["sb3"]
            low = statistics.fmean(sb3_finals) - statistics.pstdev(sb3_finals)
            high = statistics.fmean(sb3_finals) + statistics.pstdev(sb3_finals)
            where = "inside" if low <= rlx_final <= high else ("above" if rlx_final > high else "below")
            sb3_mean, sb3_std = mean_std(found_by_impl["sb3"][1])
            spreads = [d / abs(m) for m, d in zip(sb3_mean, sb3_std) if not math.isnan(m) and m != 0]
            sb3_spread = statistics.median(spreads) if spreads else math.nan
            verdicts.append(f"- {title} on {env} (SB3's own seeds spread by {100 * sb3_spread:.1f}% of its "
                            f"mean at the median point): at {inside} of {total} logged points "
                            f"({100 * inside / max(total, 1):.0f}%) rlx-rs's mean lies inside SB3's mean +- std "
                            f"band, at {overlap} ({100 * overlap / max(total, 1):.0f}%) the two bands overlap, "
                            f"and the two means differ by {100 * statistics.median(gaps):.1f}% of SB3's at the "
                            f"median point ({100 * max(gaps):.1f}% at most); "
                            f"rlx-rs's final mean {rlx_final:.0f} is {where} SB3's final band {low:.0f} .. "
                            f"{high:.0f}.")
        axis.set_title(f"{title} on {env}")
        axis.set_xlabel("env steps")
        axis.set_ylabel("training episode return")
        axis.grid(alpha=0.3)
        axis.legend()
    figure.tight_layout()
    figure.savefig(os.path.join(folder, "reward_curves.png"), dpi=100)
    report += ["## Reward parity", "", "![reward curves](FIGURES/reward_curves.png)", "",
               f"SAC on Humanoid-v4 ({sac_steps} steps) and PPO on Walker2d-v4 ({ppo_steps} steps), the paper's "
               "hyperparameter table, mean and standard deviation over seeds. SAC's curves are the 100-episode "
               "running mean (SB3's `ep_rew_mean`, as the paper plots SAC), PPO's the mean of the episodes that "
               "ended in each iteration. Final return: the mean of each run's log rows in its last 10% of "
               "steps.", ""] + table + ["", "The curves at five evenly spaced logged steps (mean +- std over "
                                        "seeds @ step):", ""] + curve_table + ["", "Against SB3's band:", ""]
    report += verdicts + [""]

    # 2. Relative speed, normalised by SB3 on CPU.
    speed_source = "speed-" if glob.glob(os.path.join(folder, "speed-*.seconds")) else ""
    rows = ["| algorithm (task, steps) | SB3 steps/s | rlx-rs steps/s | rlx-rs / SB3 |", "|---|---|---|---|"]
    bars = []
    for algo, env, steps in [("sac", "Humanoid-v4", sac_steps), ("ppo", "Walker2d-v4", ppo_steps)]:
        if speed_source:
            steps = 50000 if algo == "sac" else 500000
            sb3, rlx = speeds(folder, f"speed-{algo}-sb3-*", steps), speeds(folder, f"speed-{algo}-rlx-*", steps)
        else:
            sb3, rlx = speeds(folder, f"{algo}-sb3-{env}-*", steps), speeds(folder, f"{algo}-rlx-{env}-*", steps)
        if not sb3 or not rlx:
            continue
        base = statistics.fmean(sb3)
        ratios = [r / base for r in rlx]
        bars.append((f"{algo.upper()}\n{env}", statistics.fmean(ratios), statistics.pstdev(ratios)))
        rows.append(f"| {algo.upper()} ({env}, {steps}) | {base:.0f} | {statistics.fmean(rlx):.0f} | "
                    f"**{statistics.fmean(ratios):.2f}x** |")
    figure, axis = plt.subplots(figsize=(6, 4))
    positions = range(len(bars))
    axis.bar([p - 0.2 for p in positions], [1.0] * len(bars), width=0.4, color=colours["sb3"], label="SB3 (CPU)")
    axis.bar([p + 0.2 for p in positions], [b[1] for b in bars], yerr=[b[2] for b in bars], width=0.4,
             color=colours["rlx"], label="rlx-rs (CPU)")
    axis.set_xticks(list(positions), [b[0] for b in bars])
    axis.set_ylabel("steps/s relative to SB3 on CPU")
    axis.legend()
    axis.grid(axis="y", alpha=0.3)
    figure.tight_layout()
    figure.savefig(os.path.join(folder, "relative_speed.png"), dpi=100)
    how = ("separate runs of 50k SAC and 500k PPO steps, as the paper measures" if speed_source else
           "the reward runs above: total steps over wall time, start-up and SAC's learning_starts included")
    report += ["## Relative speed", "", "![relative speed](FIGURES/relative_speed.png)", "",
               f"Steps/s from {how}; one run per core, each single-threaded.", ""] + rows + [""]

    # 3. Beyond the paper: every rlx-rs algorithm on Hopper-v5, and dqn (discrete actions) on CartPole-v1.
    figure, (axis, discrete_axis) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw={"width_ratios": [5, 2]})
    rows = ["| algorithm | env | steps | seeds | final return, mean +- std |", "|---|---|---|---|---|"]
    palette = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray",
               "tab:olive", "tab:cyan"]
    for algo, colour in zip(["sac", "tqc", "redq", "droq", "aqe", "td3", "crossq", "mpo", "ppo", "espo"], palette):
        found = curves(folder, f"beyond-{algo}-Hopper-v5")
        if found is None:
            continue
        steps, runs = found
        budget_steps = on_steps if algo in ("ppo", "espo") else off_steps
        # On-policy runs take 10x the steps: plot them against the fraction of their budget.
        scaled = [s * off_steps / budget_steps for s in steps]
        band(axis, scaled, runs, f"{algo} ({budget_steps} steps)", colour)
        finals = final_returns(runs, steps)
        rows.append(f"| {algo} | Hopper-v5 | {budget_steps} | {len(runs)} | {statistics.fmean(finals):.0f} +- "
                    f"{statistics.pstdev(finals):.0f} |")
    axis.set_title("Hopper-v5 (on-policy x-axis scaled to its budget)")
    axis.set_xlabel("off-policy env steps")
    axis.set_ylabel("training episode return")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7)
    found = curves(folder, "beyond-dqn-CartPole-v1")
    if found is not None:
        steps, runs = found
        band(discrete_axis, steps, runs, "dqn", "tab:blue")
        finals = final_returns(runs, steps)
        rows.append(f"| dqn | CartPole-v1 | {steps[-1]} | {len(runs)} | {statistics.fmean(finals):.0f} +- "
                    f"{statistics.pstdev(finals):.0f} |")
        discrete_axis.legend(fontsize=7)
    discrete_axis.set_title("CartPole-v1 (discrete actions)")
    discrete_axis.set_xlabel("env steps")
    discrete_axis.grid(alpha=0.3)
    figure.suptitle("Every rlx-rs algorithm")
    figure.tight_layout()
    figure.savefig(os.path.join(folder, "beyond_the_paper.png"), dpi=100)
    report += ["## Beyond the paper", "", "![beyond the paper](FIGURES/beyond_the_paper.png)", "",
               "RL-X's defaults at 64 hidden units (crossq's critics too, where RL-X's are 2048 wide); PPO and "
               f"ESPO with the paper's PPO configuration. Off-policy runs take {off_steps} steps and on-policy ones "
               f"{on_steps} (10x, as on-policy methods need); the table ranks how fast each learns within its "
               "budget, not where it ends up. dqn, the one algorithm for discrete actions, runs CartPole-v1 with "
               "the CartPole configuration of its tests (256 units).", ""] + rows + [""]

    # The machine, versions and commands.
    cpu = command_output(["sh", "-c", "grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"]) or platform.processor()
    versions = command_output([sys.executable, "-m", "pip", "freeze"]).splitlines()
    wanted = ("stable-baselines3", "torch", "gymnasium", "mujoco", "numpy")
    report += ["## Machine, versions, commands", "",
               f"- CPU this report was rendered on: {cpu.strip()} ({os.cpu_count()} cores); {platform.platform()} "
               "(runs kept from an earlier invocation may have run on another machine: see their dates in "
               "BENCHMARKS.md)",
               f"- {command_output(['rustc', '--version'])}; Python {platform.python_version()}; "
               + ", ".join(v for v in versions if v.lower().replace("_", "-").startswith(wanted)),
               f"- `scripts/reproduce --budget {budget}` ({seeds} seeds), which runs:", ""]
    commands = os.path.join(folder, "commands.md")
    if os.path.exists(commands):
        with open(commands) as file:
            report += [line.rstrip("\n") for line in file] + [""]
    os.makedirs("reproduction", exist_ok=True)
    # Named after the run folder: reproduction/REPRODUCTION-small.md for reproduction/small.
    # Figure links relative to each report: reproduction/<name>/ from reproduction/, the full path from the root.
    name = os.path.basename(os.path.normpath(folder))
    text = "\n".join(report)
    with open(os.path.join("reproduction", f"REPRODUCTION-{name}.md"), "w") as file:
        file.write(text.replace("(FIGURES/", f"({name}/"))
    if root_copy:
        with open("REPRODUCTION.md", "w") as file:
            file.write(text.replace("(FIGURES/", f"(reproduction/{name}/"))
    print(text)


if __name__ == "__main__":
    main()
