"""Times one training run from the outside: starts COMMAND, stamps each stdout line that reports an env step
count with time.perf_counter() as it arrives, and prints JSON with the steady steps/s between the first
report at or after FROM_STEP and the last report. Both sides of scripts/bench-rlx go through this, so RL-X
and rlx-rs are timed the same way (RL-X's own `time/sps` is a mean of per-step rates, which reads high).

It also watches the resident memory of the whole process tree (RL-X's PPO runs its envs in subprocesses)
and kills the run past --max-rss-gb, reporting {"oom": true, "peak_rss_gb": ...} instead of letting the
kernel's OOM killer take the machine down.

Usage: bench_rlx.py --from-step N [--max-rss-gb G] [--cwd DIR] -- COMMAND...
"""

import argparse
import json
import os
import re
import subprocess
import sys
import threading
import time

# rlx-rs prints "step 6000/15000 (...)"; RL-X with --runner.track_console=False logs "Step: 6000".
STEP_LINE = re.compile(r"(?:\bstep (\d+)/\d+)|(?:\bStep: (\d+))")


def tree_rss_bytes(root_pid):
    """Resident bytes of root_pid and all its descendants (from /proc)."""
    children = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            children.setdefault(int(fields[1]), []).append(int(entry))
        except (OSError, IndexError, ValueError):
            continue
    total, stack = 0, [root_pid]
    while stack:
        pid = stack.pop()
        stack.extend(children.get(pid, []))
        try:
            with open(f"/proc/{pid}/statm") as f:
                total += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, IndexError, ValueError):
            pass
    return total


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--from-step", type=int, required=True)
    parser.add_argument("--max-rss-gb", type=float, default=18.0)
    parser.add_argument("--cwd", default=None)
    parser.add_argument("command", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command

    env = dict(os.environ, PYTHONUNBUFFERED="1", WANDB_MODE="disabled")
    process = subprocess.Popen(command, cwd=args.cwd, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, start_new_session=True)
    peak = [0]
    killed = [False]

    def watch():
        while process.poll() is None:
            rss = tree_rss_bytes(process.pid)
            peak[0] = max(peak[0], rss)
            if rss > args.max_rss_gb * 2**30:
                killed[0] = True
                os.killpg(process.pid, 9)
                return
            time.sleep(0.2)

    threading.Thread(target=watch, daemon=True).start()
    started = time.perf_counter()
    marks, tail = [], []
    for line in process.stdout:
        now = time.perf_counter()
        tail = (tail + [line.rstrip()])[-20:]
        match = STEP_LINE.search(line)
        if match:
            marks.append((int(match.group(1) or match.group(2)), now))
    code = process.wait()
    result = {"peak_rss_gb": round(peak[0] / 2**30, 2), "wall_s": round(time.perf_counter() - started, 1)}
    if killed[0]:
        result["oom"] = True
        print(json.dumps(result))
        return
    if code != 0:
        sys.exit(f"bench_rlx: {command[0]} exited with {code}; its last lines:\n" + "\n".join(tail))
    window = [(step, t) for step, t in marks if step >= args.from_step]
    if len(window) < 2:
        sys.exit(f"bench_rlx: fewer than two step reports from step {args.from_step}; last lines:\n"
                 + "\n".join(tail))
    (first_step, first_t), (last_step, last_t) = window[0], window[-1]
    result.update(steps_per_second=round((last_step - first_step) / (last_t - first_t), 1),
                  window=[first_step, last_step])
    print(json.dumps(result))


if __name__ == "__main__":
    main()
