#!/usr/bin/env python3
"""Seed and hyperparameter sweeps of the rlx-rs binaries: on this machine, on Slurm, and one report.

  sweep local SPEC [--jobs N]           run the study here, N runs at a time; rerun it to go on
  sweep slurm SPEC [--dry-run]          submit one sbatch job array (one task per run); --dry-run prints it
  sweep report DIR [--metric TAG]       table + curves PNG of every experiment under DIR

SPEC is a TOML file (see the README's "Sweeps and clusters"):

  project = "hopper-lr"        # runs/<project>/<experiment>/seed-<seed>
  algorithm = "sac"            # one of the workspace's algorithm crates
  env = "Hopper-v5"
  seeds = [1, 2, 3]
  [flags]                      # the same for every run: --total-timesteps 100000 ...
  total-timesteps = 100000
  [grid]                       # every combination is one experiment: learning-rate=0.001
  learning-rate = [3e-4, 1e-3]
  [slurm]                      # sbatch options, passed through: --time=02:00:00 ...
  time = "02:00:00"

Every run is first written as a run folder holding only its config.json (the binary's own
`--mode show-config` output, which also checks every flag before anything runs or is submitted); from then
on every start is `<binary> --resume <run folder>`: with no checkpoint yet the binary starts the run, with
one it continues, and a run a signal stopped exits with status 75 (saved, resumable). So a rerun of
`sweep local`, a requeued Slurm task and a preempted one all do the right thing with one command.
"""

import argparse
import csv
import itertools
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ALGORITHMS = ["sac", "tqc", "redq", "droq", "aqe", "td3", "crossq", "dqn", "mpo", "ppo", "espo"]
# The exit status of a run a signal stopped after saving (envs::run::stop::STOPPED_EXIT_STATUS).
STOPPED = 75
# Flags the sweep sets itself: the run folder and the seed come from the spec's structure.
RESERVED = {"seed", "env", "runs-dir", "project-name", "exp-name", "run-name", "resume", "mode", "load-model"}
SPEC_KEYS = {"project", "algorithm", "env", "seeds", "flags", "grid", "slurm", "runs-dir"}
# Keys of a saved config that may differ between the folder the sweep wrote and a later run of it.
VOLATILE = {"mode", "resume", "threads"}


class SpecError(Exception):
    """A spec or command-line problem, reported as one `sweep: ...` line and exit status 2."""


def cli_value(key, value):
    """A TOML value as the binary's command line spells it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return value
    raise SpecError(f"`{key}` = {value!r}: a flag takes a number, a string or true/false")


def folder_value(value):
    """A grid value as it appears in an experiment's folder name (learning-rate=0.001)."""
    text = cli_value("grid", value)
    if "/" in text or text in ("", ".", ".."):
        raise SpecError(f"grid value {value!r} cannot name a folder")
    return text


def load_spec(path, runs_dir_override=None):
    try:
        with open(path, "rb") as file:
            spec = tomllib.load(file)
    except FileNotFoundError:
        raise SpecError(f"{path}: no such file")
    except tomllib.TOMLDecodeError as error:
        raise SpecError(f"{path} is not valid TOML: {error}")
    unknown = set(spec) - SPEC_KEYS
    if unknown:
        raise SpecError(f"{path}: unknown key(s) {', '.join(sorted(unknown))} (known: {', '.join(sorted(SPEC_KEYS))})")
    for key in ("project", "algorithm", "env"):
        if not isinstance(spec.get(key), str) or not spec[key]:
            raise SpecError(f"{path}: `{key}` (a string) is missing")
    if "/" in spec["project"] or spec["project"] in (".", ".."):
        raise SpecError(f"{path}: project {spec['project']!r} must be one folder name")
    if spec["algorithm"] not in ALGORITHMS:
        raise SpecError(f"{path}: unknown algorithm {spec['algorithm']!r} (one of {', '.join(ALGORITHMS)})")
    seeds = spec.get("seeds")
    if not isinstance(seeds, list) or not seeds:
        raise SpecError(f"{path}: `seeds` must be a non-empty list of integers, e.g. seeds = [1, 2, 3]")
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise SpecError(f"{path}: `seeds` must be distinct integers >= 0, got {seeds}")
    for table in ("flags", "grid", "slurm"):
        if not isinstance(spec.setdefault(table, {}), dict):
            raise SpecError(f"{path}: `{table}` must be a table ([{table}])")
    for key in itertools.chain(spec["flags"], spec["grid"]):
        if key in RESERVED or key.replace("_", "-") in RESERVED:
            raise SpecError(f"{path}: `{key}` is set by the sweep (the spec's env, seeds and project name it)")
        if key.startswith("-") or "_" in key:
            raise SpecError(f"{path}: write flags as the command line names them without dashes, e.g. `learning-rate`, not `{key}`")
    both = set(spec["flags"]) & set(spec["grid"])
    if both:
        raise SpecError(f"{path}: {', '.join(sorted(both))} is in both [flags] and [grid]")
    for key, values in spec["grid"].items():
        if not isinstance(values, list) or not values:
            raise SpecError(f"{path}: grid `{key}` must be a non-empty list of values")
    runs_dir = Path(runs_dir_override or spec.get("runs-dir", "runs"))
    spec["runs-dir"] = runs_dir if runs_dir.is_absolute() else Path.cwd() / runs_dir
    return spec


def experiments(spec):
    """(experiment folder name, {flag: value}) for every combination of the grid."""
    keys = list(spec["grid"])
    if not keys:
        return [("base", {})]
    combos = []
    for values in itertools.product(*(spec["grid"][k] for k in keys)):
        name = "+".join(f"{k}={folder_value(v)}" for k, v in zip(keys, values))
        combos.append((name, dict(zip(keys, values))))
    return combos


def binary_path(spec, build):
    binary = ROOT / "target" / "release" / spec["algorithm"]
    if build:
        command = ["cargo", "build", "--release", "--quiet", "-p", spec["algorithm"]]
        print(f"sweep: {' '.join(command)}", flush=True)
        if subprocess.run(command, cwd=ROOT).returncode != 0:
            raise SpecError(f"building {spec['algorithm']} failed")
    if not binary.exists():
        raise SpecError(f"{binary} is missing: build it (cargo build --release -p {spec['algorithm']}) or drop --no-build")
    return binary


class Run:
    def __init__(self, spec, binary, experiment, grid_flags, seed):
        self.experiment, self.seed = experiment, seed
        self.dir = spec["runs-dir"] / spec["project"] / experiment / f"seed-{seed}"
        self.args = [str(binary), "--env", spec["env"], "--seed", str(seed)]
        for key, value in itertools.chain(spec["flags"].items(), grid_flags.items()):
            self.args += [f"--{key}", cli_value(key, value)]
        self.args += [
            "--runs-dir", str(spec["runs-dir"]), "--project-name", spec["project"],
            "--exp-name", experiment, "--run-name", f"seed-{seed}",
        ]
        self.binary = binary

    def show_config(self):
        """The binary's own merged configuration for this run, or the SpecError it gave."""
        result = subprocess.run(self.args + ["--mode", "show-config"], capture_output=True, text=True)
        if result.returncode != 0:
            message = (result.stderr or result.stdout).strip().splitlines()
            detail = message[0] if message else f"exit status {result.returncode}"
            raise SpecError(f"{self.experiment}, seed {self.seed}: {Path(self.args[0]).name} refused its flags: {detail}")
        return json.loads(result.stdout)

    def prepare(self, config):
        """Writes the run folder's config.json (`config`, the binary's) unless it exists; an existing one
        must match the spec."""
        path = self.dir / "config.json"
        if path.exists():
            saved = json.loads(path.read_text()).get("config", {})
            differ = sorted(k for k in set(saved) | set(config) if k not in VOLATILE and saved.get(k) != config.get(k))
            if differ:
                raise SpecError(
                    f"{self.dir} was made with other settings ({', '.join(differ)}): keep the spec as it was, "
                    "or give the study a new project name"
                )
            return
        (self.dir / "models").mkdir(parents=True, exist_ok=True)
        temporary = path.with_suffix(".json.tmp")
        temporary.write_text(json.dumps({"command_line": self.args, "config": config}, indent=2) + "\n")
        os.replace(temporary, path)

    def resume_command(self):
        return [str(self.binary), "--resume", str(self.dir)]


def all_runs(spec, binary):
    return [
        Run(spec, binary, name, flags, seed)
        for name, flags in experiments(spec)
        for seed in spec["seeds"]
    ]


def run_state(run_dir):
    """'finished', 'stopped' (some steps logged) or 'new', from progress.csv and the saved config."""
    try:
        total = json.loads((run_dir / "config.json").read_text())["config"]["total_timesteps"]
    except (OSError, KeyError, ValueError):
        return "new"
    steps = logged_steps(run_dir)
    if not steps:
        return "new"
    return "finished" if steps[-1] >= total else "stopped"


def logged_steps(run_dir):
    try:
        with open(run_dir / "progress.csv", newline="") as file:
            return [int(row["global_step"]) for row in csv.DictReader(file) if row.get("global_step")]
    except OSError:
        return []


def prepare_all(spec, build, check=lambda: None, write=True):
    """The study's runs with their folders written (unless not `write`); every run's flags are checked by
    its binary, and `check` is called, before any folder is written."""
    binary = binary_path(spec, build)
    runs = all_runs(spec, binary)
    configs = [run.show_config() for run in runs]
    check()
    if write:
        for run, config in zip(runs, configs):
            run.prepare(config)
    return runs


# --- local -------------------------------------------------------------------------------------------


def sweep_local(spec, jobs, build):
    # The runs stop on SIGINT even where the shell that started the sweep had it ignored (a script's
    # background job): so does the sweep, which would otherwise start the next runs once those stopped.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    runs = prepare_all(spec, build)
    todo = [r for r in runs if run_state(r.dir) != "finished"]
    print(f"sweep: {len(runs)} runs in {spec['runs-dir'] / spec['project']}; {len(runs) - len(todo)} finished, {len(todo)} to run, {jobs} at a time", flush=True)
    # Each run's update threads share the cores with the other jobs.
    threads = [] if "threads" in spec["flags"] else ["--threads", str(max(1, (os.cpu_count() or 1) // jobs))]
    running, failed, stopped = {}, [], []
    pending = list(todo)
    try:
        while pending or running:
            while pending and len(running) < jobs:
                run = pending.pop(0)
                log = open(run.dir / "sweep.log", "a")
                process = subprocess.Popen(run.resume_command() + threads, stdout=log, stderr=subprocess.STDOUT)
                running[process.pid] = (process, run, log)
                print(f"sweep: started {run.experiment} seed {run.seed}", flush=True)
            for pid, (process, run, log) in list(running.items()):
                status = process.poll()
                if status is None:
                    continue
                log.close()
                del running[pid]
                if status == 0:
                    print(f"sweep: finished {run.experiment} seed {run.seed}", flush=True)
                elif status == STOPPED:
                    stopped.append(run)
                else:
                    failed.append((run, status))
                    print(f"sweep: {run.experiment} seed {run.seed} failed (exit status {status}); see {run.dir / 'sweep.log'}", flush=True)
            time.sleep(0.2)
    except KeyboardInterrupt:
        # Ctrl-C reached the runs too (one process group): each stops after its step, saved.
        for process, run, log in running.values():
            process.wait()
            log.close()
            stopped.append(run)
        pending = []
    if stopped:
        print(f"sweep: {len(stopped)} run(s) stopped, saved; rerun `sweep local` to resume them", flush=True)
    if failed:
        print(f"sweep: {len(failed)} run(s) failed", flush=True)
    return 0 if not failed and not stopped else 1


# --- Slurm -------------------------------------------------------------------------------------------

BATCH_TEMPLATE = """#!/bin/bash
{directives}
# One task per run of the study {project}: task i trains run i below, always with --resume. With no
# checkpoint yet the binary starts the run; with one it continues. Ahead of the time limit Slurm sends USR1
# to this shell only (B:), the trap passes it on, the run saves and exits 75, and the task requeues itself.
# A requeue, cancel, preemption or the limit itself sends TERM to every process of the job, the trainer
# included: this shell must not pass that one on (a second signal makes the trainer exit at once, unsaved),
# only outlive it. Slurm requeues a requeued or preempted job itself, and a cancelled one must stay
# cancelled, so the task requeues itself only after the time-limit warning.
set -u
runs=(
{run_list}
)
run_dir="${{runs[$SLURM_ARRAY_TASK_ID]}}"
echo "sweep: task $SLURM_ARRAY_TASK_ID (job $SLURM_JOB_ID, restart ${{SLURM_RESTART_COUNT:-0}}) on $(hostname): $run_dir" >> "$run_dir/sweep.log"
{binary} --resume "$run_dir" --threads "${{SLURM_CPUS_PER_TASK:-1}}" >> "$run_dir/sweep.log" 2>&1 &
trainer=$!
warned=0
trap 'warned=1; kill -s USR1 "$trainer" 2>/dev/null' USR1
trap ':' TERM INT
while :; do
  wait "$trainer"
  status=$?
  # Above 128 with the trainer alive: a trapped signal interrupted wait; wait on for the trainer's status.
  if [ "$status" -gt 128 ] && kill -0 "$trainer" 2>/dev/null; then continue; fi
  if [ "$status" -gt 128 ]; then
    wait "$trainer" 2>/dev/null
    late=$?
    [ "$late" -ne 127 ] && status=$late
  fi
  break
done
if [ "$status" -eq {stopped} ] && [ "$warned" = 1 ]; then
  echo "sweep: stopped ahead of the time limit and saved; requeueing" >> "$run_dir/sweep.log"
  scontrol requeue "$SLURM_JOB_ID" || true
fi
exit "$status"
"""


def batch_script(spec, runs):
    project_dir = spec["runs-dir"] / spec["project"]
    slurm = {"job-name": spec["project"], **spec["slurm"]}
    directives = [f"#SBATCH --array=0-{len(runs) - 1}", "#SBATCH --requeue", "#SBATCH --open-mode=append"]
    if "signal" not in slurm:
        # Two minutes before the time limit: enough for a last step and checkpoint of most runs.
        directives.append("#SBATCH --signal=B:USR1@120")
    if "output" not in slurm:
        directives.append(f"#SBATCH --output={project_dir}/slurm-%A_%a.out")
    signal = str(slurm.get("signal", "B:USR1@120"))
    if not signal.startswith("B:USR1@"):
        # Without B: Slurm signals job steps only, and the run is the batch shell's child, not a step.
        raise SpecError(f"[slurm] signal = {signal!r}: write \"B:USR1@<seconds>\" (the batch shell passes USR1 to the run)")
    for key, value in slurm.items():
        if key in ("array", "requeue", "open-mode"):
            raise SpecError(f"[slurm] `{key}` is set by the sweep")
        directives.append(f"#SBATCH --{key}" if value is True else f"#SBATCH --{key}={cli_value(key, value)}")
    return BATCH_TEMPLATE.format(
        directives="\n".join(directives),
        project=spec["project"],
        run_list="\n".join(f"  {shlex.quote(str(r.dir))}" for r in runs),
        binary=shlex.quote(str(runs[0].binary)),
        stopped=STOPPED,
    )


def sweep_slurm(spec, dry_run, build):
    sbatch = shutil.which("sbatch")

    def sbatch_present():
        if not dry_run and sbatch is None:
            raise SpecError("sbatch not found: run this on a Slurm login node (or `scripts/slurm-local start` here), or use --dry-run to see the script")

    # A dry run checks every run's flags but writes nothing.
    runs = prepare_all(spec, build, sbatch_present, write=not dry_run)
    todo = [r for r in runs if run_state(r.dir) != "finished"]
    if not todo:
        print(f"sweep: all {len(runs)} runs are finished; nothing to submit")
        return 0
    script = batch_script(spec, todo)
    if dry_run:
        print(script, end="")
        return 0
    project_dir = spec["runs-dir"] / spec["project"]
    path = project_dir / f"sweep-{time.strftime('%Y%m%d-%H%M%S')}.sbatch"
    path.write_text(script)
    result = subprocess.run([sbatch, "--parsable", str(path)], capture_output=True, text=True)
    if result.returncode != 0:
        raise SpecError(f"sbatch refused {path}: {result.stderr.strip()}")
    job_id = result.stdout.strip().split(";")[0]
    print(f"sweep: submitted job array {job_id} ({len(todo)} tasks, script {path})")
    print(job_id)
    return 0


# --- report ------------------------------------------------------------------------------------------


def read_progress(run_dir, metric):
    """(steps, metric values, wall seconds) of a run's progress.csv; wall time from each row's steps/s."""
    steps, values, seconds, last = [], [], 0.0, 0
    with open(run_dir / "progress.csv", newline="") as file:
        for row in csv.DictReader(file):
            step = int(row["global_step"])
            sps = float(row.get("time/sps") or 0)
            if sps > 0:
                seconds += (step - last) / sps
            last = step
            if row.get(metric):
                steps.append(step)
                values.append(float(row[metric]))
    return steps, values, seconds, last


def mean_std(values):
    """Mean and sample standard deviation (0 for one value)."""
    mean = sum(values) / len(values)
    if len(values) < 2:
        return mean, 0.0
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))


def clock(seconds):
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def report(directory, metric, png):
    directory = Path(directory)
    if not directory.is_dir():
        raise SpecError(f"{directory} is not a folder")
    run_dirs = sorted(p.parent for p in directory.rglob("progress.csv"))
    if not run_dirs:
        raise SpecError(f"{directory} holds no run folders (none has a progress.csv)")
    groups = {}
    for run_dir in run_dirs:
        name = str(run_dir.parent.relative_to(directory)) if run_dir.parent != directory else "."
        groups.setdefault(name, []).append(run_dir)
    rows, curves = [], {}
    for name, members in groups.items():
        finals, steps, walls, rates, curve = [], [], [], [], []
        for run_dir in members:
            run_steps, values, seconds, last = read_progress(run_dir, metric)
            if not values:
                continue
            finals.append(values[-1])
            steps.append(last)
            walls.append(seconds)
            rates.append(last / seconds if seconds > 0 else 0.0)
            curve.append((run_steps, values))
        if not finals:
            print(f"sweep: {name}: no run logged {metric} yet; left out", file=sys.stderr)
            continue
        mean, std = mean_std(finals)
        rows.append({
            "experiment": name, "runs": len(finals), "final_mean": mean, "final_std": std,
            "steps": min(steps), "wall_seconds": sum(walls) / len(walls), "steps_per_second": sum(rates) / len(rates),
        })
        curves[name] = curve
    if not rows:
        raise SpecError(f"no run under {directory} has logged {metric}")
    rows.sort(key=lambda r: r["final_mean"], reverse=True)
    table_path = directory / "report.csv"
    with open(table_path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    width = max(len("experiment"), *(len(r["experiment"]) for r in rows))
    print(f"final {metric} (last logged value per run; mean +- sample std over runs), best first")
    print(f"{'experiment':<{width}}  runs  {'final return':>22}  {'steps':>10}  {'wall time':>9}  {'steps/s':>9}")
    for r in rows:
        final = f"{r['final_mean']:.2f} +- {r['final_std']:.2f}"
        print(f"{r['experiment']:<{width}}  {r['runs']:>4}  {final:>22}  {r['steps']:>10}  {clock(r['wall_seconds']):>9}  {r['steps_per_second']:>9.1f}")
    plot(curves, metric, png or directory / "report.png", directory.resolve().name)
    print(f"sweep: table {table_path}, curves {png or directory / 'report.png'}")
    return 0


def plot(curves, metric, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    figure, axes = plt.subplots(figsize=(8, 5))
    for name, runs in curves.items():
        # The runs' values on the steps all of them reached (interpolated where their rows differ).
        end = min(steps[-1] for steps, _ in runs)
        grid = np.array(sorted({s for steps, _ in runs for s in steps if s <= end}), dtype=float)
        values = np.array([np.interp(grid, steps, vals) for steps, vals in runs])
        mean = values.mean(axis=0)
        std = values.std(axis=0, ddof=1) if len(runs) > 1 else np.zeros_like(mean)
        axes.plot(grid, mean, label=f"{name} ({len(runs)})")
        axes.fill_between(grid, mean - std, mean + std, alpha=0.2)
    axes.set_title(f"{title}: mean +- 1 std over seeds")
    axes.set_xlabel("env steps")
    axes.set_ylabel(metric)
    axes.legend(fontsize="small")
    axes.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def main():
    parser = argparse.ArgumentParser(prog="sweep", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    local = commands.add_parser("local", help="run the study on this machine")
    local.add_argument("spec")
    local.add_argument("--jobs", type=int, default=1, help="runs at a time (default 1)")
    slurm = commands.add_parser("slurm", help="submit the study as one sbatch job array")
    slurm.add_argument("spec")
    slurm.add_argument("--dry-run", action="store_true", help="print the batch script, submit nothing")
    for sub in (local, slurm):
        sub.add_argument("--runs-dir", help="folder of all runs (default: the spec's runs-dir, or ./runs)")
        sub.add_argument("--no-build", action="store_true", help="use target/release/<algorithm> as it is")
    rep = commands.add_parser("report", help="table and curves of every experiment under a folder")
    rep.add_argument("directory")
    rep.add_argument("--metric", default="rollout/episode_return_last_100", help="progress.csv column (default: %(default)s)")
    rep.add_argument("--png", help="where the curves go (default: DIRECTORY/report.png)")
    args = parser.parse_args()
    try:
        if args.command == "report":
            return report(args.directory, args.metric, args.png)
        spec = load_spec(args.spec, args.runs_dir)
        if args.command == "local":
            if args.jobs < 1:
                raise SpecError("--jobs must be 1 or more")
            return sweep_local(spec, args.jobs, not args.no_build)
        return sweep_slurm(spec, args.dry_run, not args.no_build)
    except SpecError as error:
        print(f"sweep: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
