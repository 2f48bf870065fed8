"""Runs a grid of training runs (env ids x seeds x the paper's variants), locally or as a Slurm job array.

Every run gets the folder runs/{env_id}__{variant}__{seed}. Before anything starts, the sweep compares each
existing folder's args.json with the command it would run (both parsed by the script's own Args) and gives
every run one state; running the same sweep again does what the state says:

    done         final.json, and the run's flags are the planned ones: skipped
    extend       done, but the planned --total-timesteps is larger: continued from its checkpoint (--resume)
    resume       a checkpoint, no final.json: continued from the checkpoint's step (to the planned budget)
    new          no folder: started
    rerun        a folder without a checkpoint (the run failed before its first one): moved aside to
                 runs/NAME.failed-N and started again
    mismatched   a flag that changes the learning differs from the plan (which flags is printed): left alone;
                 --rerun-mismatched moves the folder aside to runs/NAME.mismatched-N and starts the run again
    diverged     the last attempt stopped on a NaN/inf loss: left alone, shown with its step; --rerun-failed
                 moves the folder aside (NAME.failed-N) and starts it again from step 0
    failed 3 times   the last 3 attempts failed (crash, kill, refused input) without getting past the step they
                 started from: left alone until --rerun-failed (as for diverged)
    running      queued or running in another sweep on this machine, or on Slurm: left alone

Flags that do not change the learning (FREE_ON_RESUME below) may differ: a resumed or extended run takes the
planned values. seed and run_name are part of the folder and resume is the sweep's own; they never differ.

Failures. The scripts exit 0 when done, 75 when SIGTERM stopped them after a checkpoint (the next call
resumes), 65 when training diverged, 74 when the disk is full, 1 on bad input or a crash, 143 on SIGTERM
without a checkpoint, 130 on Ctrl-C, and negative when a signal killed them. Every attempt is recorded in
runs/sweep/NAME.attempts.json (the run's own folder gets nothing from the sweep). A diverged run is not retried
by later calls (it would diverge again); a full disk stops the sweep from starting further runs in that call
(exit 74; a later call retries); a crash or kill is retried (resumed from its checkpoint, or rerun) by later
calls, until 3 attempts in a row failed without progress. --rerun-failed starts diverged and given-up runs
again; deleting runs/sweep/NAME.attempts.json makes the next call retry a given-up run from its checkpoint.

    python scripts/sweep.py --table 1 --dry-run                  # each run's state and command
    python scripts/sweep.py --table 3 --jobs 2                   # two runs at a time on this machine
    python scripts/sweep.py --script aeq_td3.py --env-ids Hopper-v5 --seeds 1 2 --variants AEQ-TD3 TD3 \\
        -- --total-timesteps 100000                              # after --: extra flags for every run
    python scripts/sweep.py --table 2 --executor slurm --partition gpu --time 12:00:00 --gpus-per-run 1

The extra flags after -- are checked against every script of the grid before anything starts (a flag a script
does not know or a value it refuses: a one-line error, exit 2).

Following long runs: each run's output goes to runs/sweep/NAME.log (`tail -f runs/sweep/NAME.log`); the
scripts write a `[status] step k/n (p%) ... ETA ...` line there at every evaluation and every few minutes. The
sweep prints every running run's step, total and ETA every --status-every seconds, and --dry-run shows them
for the runs another sweep or Slurm is running. On Slurm the sweep reads the jobs' states from sacct, and
refuses to go on when sacct does not answer (it would otherwise start live runs a second time).

Exit status: 0 when nothing is left that this command can do (every run done, or left alone with a message),
1 when a run failed or diverged in this call (or on bad input), 2 for bad extra flags, 74 when a full disk
stopped it, 75 when runs were stopped or not started (rerun the same command).
"""
import argparse
import contextlib
import dataclasses
import importlib
import io
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cloudpickle
import submitit
from submitit.core.job_environment import JobEnvironment
from submitit.slurm.slurm import SlurmInfoWatcher
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # aeq_utils, and the scripts' Args
RUNS = Path("runs")  # the scripts write runs/{run_name} under the current directory
LOGS = RUNS / "sweep"  # per-run logs (NAME.log), attempts (NAME.attempts.json), job markers (NAME.job), submitit's
try:
    # the scripts' exit codes (EXIT_DISK_FULL: the sweep exits with it too when a full disk stopped it)
    from aeq_utils.errors import (EXIT_DISK_FULL, EXIT_DIVERGED, EXIT_INTERRUPTED as EXIT_CTRL_C,  # noqa: E402
                                  EXIT_REQUEUE, EXIT_SIGTERM)
    # The Args fields a resumed run may take new values of (total_timesteps only larger): they do not change
    # what the run learns, so a run whose args.json differs from the plan only in these is no mismatch.
    # scripts/report.py reads this too: a table cell ignores them (but total_timesteps, another experiment).
    from aeq_utils.checkpoint import FREE_ON_RESUME  # noqa: E402
except ModuleNotFoundError as e:
    sys.exit(f"error: {ROOT} is not a whole checkout of this repository ({e})")
EXIT_BAD_EXTRA = 2  # an extra flag after -- that a script of the grid does not take
MAX_FAILURES = 3  # attempts in a row that fail without progress before the sweep leaves a run alone
STOP_TIMEOUT_S = 90  # how long a stopped script may take to write its checkpoint
SLURM_SIGNAL_DELAY_S = 120  # Slurm warns the job this long before its time limit (> STOP_TIMEOUT_S)
SLURM_MAX_REQUEUES = 20  # time-limit requeues per run: a 2M-step run may need several --time slots
# sacct states of a job that will still run (PREEMPTED is final: a requeued job shows REQUEUED, then PENDING)
LIVE_SLURM_STATES = {"PENDING", "RUNNING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED", "CONFIGURING", "COMPLETING",
                     "SUSPENDED", "RESIZING", "SIGNALING", "STAGE_OUT"}

# The fields that never count as a mismatch: seed and run_name are the folder's name, resume is the sweep's.
FOLDER_FIELDS = ("seed", "run_name", "resume")

# The paper's rows: name -> (script, the flags that differ from the script's defaults). The name is each run's
# --exp-name, which scripts/report.py groups by.
FIG8_VALUES = ("0.1", "0.3", "0.5", "0.7")
VARIANTS = {
    # Table 1 (2M steps, the scripts' default budget for TD3)
    "AEQ-TD3": ("aeq_td3.py", ()),
    "AEQ-TD3-N2": ("aeq_td3.py", ("--num-q", "2")),
    "TD3": ("aeq_td3.py", ("--num-q", "2", "--q-target", "min")),
    # Table 1's SAC column at 2M steps; "-2M" tells it from Table 2's SAC (300k steps), which would otherwise
    # share its folder on Walker2d and Ant
    "SAC-2M": ("aeq_sac.py", ("--num-q", "2", "--q-target", "min", "--utd-ratio", "1", "--total-timesteps", "2000000")),
    # Table 2 (300k steps, aeq_sac.py's default budget)
    "AEQ-SAC": ("aeq_sac.py", ()),
    "SAC": ("aeq_sac.py", ("--num-q", "2", "--q-target", "min", "--utd-ratio", "1")),
    "SAC20": ("aeq_sac.py", ("--num-q", "2", "--q-target", "min", "--utd-ratio", "20")),
    "REDQ": ("aeq_sac.py", ("--q-target", "redq", "--num-min", "2")),
    # Table 3 (ablations, N = 10, UTD 1)
    "TD3-Min-10": ("aeq_td3.py", ("--q-target", "min")),
    "TD3-Mean-10": ("aeq_td3.py", ("--q-target", "mean")),
    "TD3-REDQ-10": ("aeq_td3.py", ("--q-target", "redq", "--num-min", "2")),
    "AEQ-TD3-RF": ("aeq_td3.py", ("--q-target", "rf")),
    "AEQ-TD3-NF": ("aeq_td3.py", ("--q-target", "nf")),
    # Fig. 8: one of beta_b, beta_s varied, the other at 0.5 (the point 0.5, 0.5 is AEQ-TD3 itself)
    **{f"AEQ-TD3-bb{b}-bs{s}": ("aeq_td3.py", ("--beta-b", b, "--beta-s", s))
       for b, s in sorted({(v, "0.5") for v in FIG8_VALUES} | {("0.5", v) for v in FIG8_VALUES}) if (b, s) != ("0.5", "0.5")},
}


@dataclass(frozen=True)
class Grid:
    env_ids: tuple
    variants: tuple
    not_run: str = ""  # the paper's rows that no script here implements


MUJOCO5 = ("HalfCheetah-v5", "Ant-v5", "Walker2d-v5", "Hopper-v5", "Swimmer-v5")
GRIDS = {
    "table 1": Grid(MUJOCO5, ("AEQ-TD3", "AEQ-TD3-N2", "TD3", "SAC-2M"), "PPO (not implemented in this repository)"),
    "table 2": Grid(("Walker2d-v5", "Ant-v5"), ("AEQ-SAC", "SAC", "SAC20", "REDQ"),
                    "TQC20 (not implemented in this repository)"),
    # TD3 too: Fig. 3 normalises the ablations by TD3's final score (the runs are Table 1's, same folders)
    "table 3": Grid(("Ant-v5", "Walker2d-v5"),
                    ("TD3-Min-10", "TD3-Mean-10", "TD3-REDQ-10", "AEQ-TD3-RF", "AEQ-TD3-NF", "AEQ-TD3", "TD3")),
    # TD3 is the figure's dash-dotted line
    "fig 8": Grid(("HalfCheetah-v5",), tuple(v for v in VARIANTS if v.startswith("AEQ-TD3-bb")) + ("AEQ-TD3", "TD3")),
}
SWEEP_FLAGS = ("--run-name", "--exp-name", "--env-id", "--seed", "--resume", "--checkpoint-frequency")


class UsageError(Exception):
    """Bad input, reported as one line (exit 1, or exit_code)."""

    def __init__(self, message, exit_code=1):
        super().__init__(message)
        self.exit_code = exit_code


# ---------------------------------------------------------------------------------------------------------------
# A run's folder and its record of attempts (runs/sweep/NAME.attempts.json; the run folder gets nothing)


def failed_name(run_dir, kind="failed"):
    """The first free runs/NAME.{kind}-N, where a failed (or mismatched) run's folder is kept."""
    n = 1
    while Path(f"{run_dir}.{kind}-{n}").exists():
        n += 1
    return Path(f"{run_dir}.{kind}-{n}")


def read_final(run_dir):
    with open(Path(run_dir) / "final.json") as f:
        return json.load(f)


def checkpoint_step(run_dir):
    """The global step of runs/NAME/checkpoint.pt (mmap: cheap even for a large buffer), None without one."""
    path = Path(run_dir) / "checkpoint.pt"
    if not path.exists():
        return None
    import torch  # only here: the sweep itself never needs it otherwise
    try:
        return int(torch.load(path, map_location="cpu", weights_only=True, mmap=True)["global_step"])
    except Exception:  # unreadable (the script says why when it resumes)
        return None


def has_flag(command, flag):
    return any(a == flag or a.startswith(flag + "=") for a in command)


def resume_command(command, total, run_dir):
    """The planned command, continuing runs/NAME: the budget is given explicitly (on --resume an absent flag
    keeps the run's own value, which may be smaller)."""
    budget = [] if total is None or has_flag(command, "--total-timesteps") else ["--total-timesteps", str(total)]
    return [*command, *budget, "--resume", str(run_dir)]


def pid_path(name):
    """Where a running job keeps its script's pid (the local sweep stops a run through it)."""
    return LOGS / f"{name}.pid"


def attempts_path(name):
    return LOGS / f"{name}.attempts.json"


# What an attempt's exit means. COUNTED ones without progress make a run's streak of failures; NEUTRAL ones
# neither count nor break it; anything else (done, progress, a reset by --rerun-*) ends the streak.
COUNTED = ("crashed", "refused", "killed", "terminated", "lost")
NEUTRAL = ("disk full", "interrupted", "stopped")


def read_attempts(name):
    try:
        record = json.loads(attempts_path(name).read_text())
        if isinstance(record, dict) and isinstance(record.get("history"), list):
            return record
    except (FileNotFoundError, ValueError):
        pass
    return {"open": None, "history": []}


def write_attempts(name, record):
    path = attempts_path(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    record["history"] = record["history"][-50:]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, path)


def begin_attempt(name, how, start_step):
    record = read_attempts(name)
    if record.get("open"):  # an attempt that never reported: its process was killed with its job or sweep
        record["history"].append(lost_entry(record["open"], start_step))
    record["open"] = {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "host": socket.gethostname(),
                      "how": how, "start_step": start_step or 0}
    write_attempts(name, record)


def end_attempt(name, kind, exit_code, end_step, message):
    record = read_attempts(name)
    attempt = record.get("open") or {"start_step": 0}
    record["open"] = None
    record["history"].append({**attempt, "ended": time.strftime("%Y-%m-%d %H:%M:%S"), "kind": kind,
                              "exit": exit_code, "end_step": end_step or 0, "message": message})
    write_attempts(name, record)
    return record["history"][-1]


def lost_entry(attempt, end_step):
    return {**attempt, "ended": None, "kind": "lost", "exit": None, "end_step": end_step or 0,
            "message": "ended without a report (its job or sweep was killed)"}


def reset_attempts(name, why):
    record = read_attempts(name)
    if record["history"] or record.get("open"):
        record["open"] = None
        record["history"].append({"kind": "reset", "ended": time.strftime("%Y-%m-%d %H:%M:%S"), "message": why})
        write_attempts(name, record)


def failure_streak(history):
    """The attempts at the end of history that failed without getting past the step they started from."""
    n = 0
    for entry in reversed(history):
        progressed = entry.get("end_step", 0) > entry.get("start_step", 0)
        if entry["kind"] in COUNTED and not progressed:
            n += 1
        elif not (entry["kind"] in NEUTRAL and not progressed):
            break
    return n


def last_outcome(history):
    """The last attempt that was not neutral (None if none)."""
    return next((e for e in reversed(history) if e["kind"] not in NEUTRAL), None)


DIVERGED_LINE = re.compile(r"training diverged by step (\d+)")


def classify(exit_code, message, finished):
    """What an attempt's exit code and last line of output mean (the scripts before and after their exit codes
    were split: a divergence or a full disk also showed as exit 1 with its message)."""
    if exit_code == 0:
        return "done" if finished else "crashed"
    if exit_code == EXIT_REQUEUE:
        return "stopped"
    if exit_code == EXIT_CTRL_C:
        return "interrupted"
    if exit_code == EXIT_DIVERGED or DIVERGED_LINE.search(message):
        return "diverged"
    if exit_code == EXIT_DISK_FULL or "no space left" in message.lower():
        return "disk full"
    if exit_code == EXIT_SIGTERM:
        return "terminated"
    if exit_code is not None and exit_code < 0:
        return "killed"
    return "refused" if message.startswith("error:") else "crashed"


def describe(entry):
    """One line for an attempt's outcome."""
    kind, message = entry["kind"], entry.get("message") or ""
    if kind == "diverged":
        found = DIVERGED_LINE.search(message)
        return f"diverged at step {found[1]}" if found else "diverged"
    if kind == "killed":
        return message
    return f"{kind} (exit {entry.get('exit')}): {message}" if message else f"{kind} (exit {entry.get('exit')})"


def last_line(text):
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else ""


def log_tail(path, lines=15):
    try:
        with open(path, errors="replace") as f:
            return f.read().splitlines()[-lines:]
    except FileNotFoundError:
        return ["(no log)"]


STATUS_LINE = re.compile(r"\[status\] step (\d+)/(\d+) \((\d+)%\)\s+(\S+) steps/s\s+ETA (\S+)\s+last eval (.*?)\s*$")


def run_status(name, now=None):
    """The last `[status] step k/n (p%) ... ETA ...` line the script wrote to runs/sweep/NAME.log, as
    "step k/n (p%), ETA h:mm:ss, last eval ..." (with the line's age when it is over a minute), or None."""
    path = LOGS / f"{name}.log"
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 65536))
            tail = f.read().decode(errors="replace")
        age = (now or time.time()) - path.stat().st_mtime
    except OSError:
        return None
    found = [m for m in map(STATUS_LINE.search, tail.splitlines()) if m]
    if not found:
        return None
    step, total, percent, speed, eta, last_eval = found[-1].groups()
    text = f"step {step}/{total} ({percent}%), {speed} steps/s, ETA {eta}, last eval {last_eval}"
    return text + (f" ({format_age(age)} ago)" if age >= 60 else "")


def format_age(seconds):
    minutes = int(seconds // 60)
    return f"{minutes} min" if minutes < 120 else f"{minutes // 60} h"


# ---------------------------------------------------------------------------------------------------------------
# The job: one run of a script, as a subprocess that submitit can checkpoint and requeue


class RunJob(submitit.helpers.Checkpointable):
    """Runs one script command in `cwd`, its output appended to `log`; resumes, extends or moves aside by the
    folder's state, and records the attempt's outcome in runs/sweep/NAME.attempts.json.

    The state is read when the job starts, not when it is submitted, so a job that Slurm requeues (preemption,
    time limit, node failure) resumes from whatever checkpoint the previous attempt left. `total` is the
    planned budget: a finished run below it is extended.
    """

    def __init__(self, name, command, cwd, log, env, total=None):
        self.name, self.command, self.cwd, self.log, self.env = name, list(command), str(cwd), str(log), dict(env)
        self.total = total
        self._proc = None

    @property
    def run_dir(self):
        return RUNS / self.name

    def child_env(self):
        env = dict(os.environ)
        for key, value in self.env.items():  # None unsets (the local executor hides the GPUs otherwise)
            if value is None:
                env.pop(key, None)
            else:
                env[key] = value
        env["PYTHONUNBUFFERED"] = "1"
        return env

    def start_state(self):
        """(how, command, start step): how one of done / extend / resume / rerun / fresh."""
        run_dir, has_checkpoint = self.run_dir, (self.run_dir / "checkpoint.pt").exists()
        if (run_dir / "final.json").exists():
            reached = read_final(run_dir).get("global_step", 0)
            if self.total is None or reached >= self.total:
                return "done", None, reached
            if not has_checkpoint:
                raise RuntimeError(f"{self.name}: finished at step {reached} without a checkpoint.pt to extend it "
                                   f"to {self.total} from")
            return "extend", resume_command(self.command, self.total, run_dir), checkpoint_step(run_dir)
        if has_checkpoint:
            return "resume", resume_command(self.command, self.total, run_dir), checkpoint_step(run_dir)
        if run_dir.exists():
            os.rename(run_dir, failed_name(run_dir))  # keep what the failed attempt wrote
            return "rerun", self.command, 0
        return "fresh", self.command, 0

    def __call__(self):
        os.chdir(self.cwd)
        how, command, start_step = self.start_state()
        if how == "done":
            return {"status": "done", "state": how, **read_final(self.run_dir)}
        Path(self.log).parent.mkdir(parents=True, exist_ok=True)
        usr_sig = JobEnvironment._usr_sig()
        begin_attempt(self.name, how, start_step)
        with open(self.log, "a") as log:
            threads = self.env.get("OMP_NUM_THREADS")
            log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} on {socket.gethostname()}, {how}, "
                      f"OMP_NUM_THREADS={threads}: {shlex.join(command)}\n")
            log.flush()
            start = log.tell()
            # the script ignores submitit's timeout signal (its default action would kill it without a
            # checkpoint): checkpoint() below stops it with SIGTERM instead
            self._proc = subprocess.Popen(command, cwd=self.cwd, env=self.child_env(), stdout=log,
                                          stderr=subprocess.STDOUT,
                                          preexec_fn=lambda: signal.signal(usr_sig, signal.SIG_IGN))
            pid_file = pid_path(self.name)
            pid_file.write_text(str(self._proc.pid))  # the local sweep stops a run through this on Ctrl-C
            try:
                # poll rather than wait(): submitit's signal handler (checkpoint) must be able to reap the child
                while (rc := self._proc.poll()) is None:
                    time.sleep(0.5)
            finally:
                pid_file.unlink(missing_ok=True)
            log.write(f"=== exit {rc}\n")
        with open(self.log, errors="replace") as f:
            f.seek(start)
            message = last_line(f.read().rsplit("=== exit", 1)[0])
        if rc < 0:
            message = f"killed by {signal.Signals(-rc).name}" if -rc in signal.valid_signals() else f"killed ({rc})"
        finished = (self.run_dir / "final.json").exists()
        kind = classify(rc, message, finished)
        end_attempt(self.name, kind, rc, checkpoint_step(self.run_dir), message)
        if kind == "done":
            return {"status": "done", "state": how, **read_final(self.run_dir)}
        if kind == "stopped":
            if os.environ.get("SUBMITIT_EXECUTOR") == "slurm":
                time.sleep(STOP_TIMEOUT_S)  # stopped by Slurm's SIGTERM: submitit's requeue signal may follow
            return {"status": "stopped", "state": how}
        raise RuntimeError(f"{self.name}: {Path(command[1]).name} {kind}, exit {rc}: {message} (log: {self.log})")

    def checkpoint(self, *args, **kwargs):
        """Called by submitit on Slurm's timeout or preemption signal: stop the script, which writes its
        checkpoint and exits 75, then requeue this job, which resumes from that checkpoint."""
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pass  # requeue anyway: the next attempt resumes from the last periodic checkpoint
        with open(self.log, "a") as log:
            log.write(f"=== exit {proc.returncode if proc else None}, requeued by submitit\n")
        if proc is not None:
            end_attempt(self.name, "stopped", proc.returncode, checkpoint_step(self.run_dir), "requeued by submitit")
        return submitit.helpers.DelayedSubmission(RunJob(self.name, self.command, self.cwd, self.log, self.env,
                                                         self.total))

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_proc"] = None  # a live Popen does not pickle
        return state


# This file runs as __main__ or is imported from scripts/ by the tests: either way the job processes may not
# find it on their path, so its functions and classes travel by value.
if __name__ != "__main__":
    cloudpickle.register_pickle_by_value(sys.modules[__name__])


# ---------------------------------------------------------------------------------------------------------------
# The grid


@dataclass(frozen=True)
class Run:
    env_id: str
    variant: str
    seed: int

    @property
    def name(self):
        return f"{self.env_id}__{self.variant}__{self.seed}"

    @property
    def script(self):
        return VARIANTS[self.variant][0]

    def command(self, checkpoint_frequency, extra):
        """The script's command line for a fresh run (resume_command() continues one)."""
        script, flags = VARIANTS[self.variant]
        return [sys.executable, str(ROOT / script), "--run-name", self.name, "--exp-name", self.variant,
                "--env-id", self.env_id, "--seed", str(self.seed), *flags,
                "--checkpoint-frequency", str(checkpoint_frequency), *extra]


def expand(args):
    """The runs of the sweep, in order env, variant, seed."""
    if (args.table is not None) + (args.fig is not None) + (args.script is not None) != 1:
        raise UsageError("give exactly one of --table, --fig or --script")
    if args.script is not None:
        script = Path(args.script).name
        known = {s for s, _ in VARIANTS.values()}
        if script not in known:
            raise UsageError(f"--script {args.script}: the sweep knows {', '.join(sorted(known))}")
        if not args.variants or not args.env_ids:
            raise UsageError("--script needs --variants and --env-ids")
        grid = Grid(tuple(args.env_ids), tuple(args.variants))
        for v in grid.variants:
            if v in VARIANTS and VARIANTS[v][0] != script:
                raise UsageError(f"--variants {v} is a variant of {VARIANTS[v][0]}, not of {script}")
    else:
        key = f"table {args.table}" if args.table is not None else f"fig {args.fig}"
        if key not in GRIDS:
            raise UsageError(f"--{key}: the paper's grids here are --table 1, 2, 3 and --fig 8")
        grid = GRIDS[key]
        if args.variants:
            outside = [v for v in args.variants if v not in grid.variants]
            if outside:
                raise UsageError(f"--variants {' '.join(outside)}: not a row of {key} ({', '.join(grid.variants)})")
            grid = Grid(grid.env_ids, tuple(args.variants))
        if args.env_ids:
            grid = Grid(tuple(args.env_ids), grid.variants, grid.not_run)
    unknown = [v for v in grid.variants if v not in VARIANTS]
    if unknown:
        raise UsageError(f"unknown variant {unknown[0]} (known: {', '.join(VARIANTS)})")
    if len(set(args.seeds)) != len(args.seeds) or len(set(grid.variants)) != len(grid.variants) \
            or len(set(grid.env_ids)) != len(grid.env_ids):
        raise UsageError("--env-ids, --variants and --seeds must not repeat a value")
    return [Run(e, v, s) for e in grid.env_ids for v in grid.variants for s in args.seeds], grid.not_run


def check_scripts(runs):
    for run in runs:
        if not (ROOT / run.script).exists():
            raise UsageError(f"{run.script} (needed by {run.variant}) is not in {ROOT}")


# ---------------------------------------------------------------------------------------------------------------
# The planned command as the script's Args, and the extra flags checked against every script of the grid

_SCRIPT_MODULES = {}


def script_module(script):
    """aeq_td3 / aeq_sac imported from the repository root (importing a script has no side effects)."""
    name = Path(script).stem
    if name not in _SCRIPT_MODULES:
        if str(ROOT) not in sys.path:
            sys.path.insert(0, str(ROOT))
        _SCRIPT_MODULES[name] = importlib.import_module(name)
    return _SCRIPT_MODULES[name]


def tyro_parse(script, flags):
    """(the Args the flags mean, as args.json would hold them, None) or (None, tyro's complaint in one line)."""
    import tyro

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            parsed = tyro.cli(script_module(script).Args, args=list(flags))
        except SystemExit:
            parsed = None
    if parsed is None:
        return None, tyro_message(out.getvalue())
    return json.loads(json.dumps(dataclasses.asdict(parsed))), None  # as JSON has them: tuples become lists


def tyro_message(text):
    """The message inside tyro's boxed error (between its first two rules), on one line."""
    lines = [line.strip() for line in text.splitlines()]
    rules = [k for k, line in enumerate(lines) if line and set(line) <= {"-", "─", "━"}]
    body = lines[rules[0] + 1:rules[1]] if len(rules) >= 2 else lines
    return " ".join(line for line in body if line) or "not accepted"


def script_flags(script):
    """The --flags a script takes: its Args fields (dashes or underscores), --no-X for a boolean X."""
    flags = set()
    for f in dataclasses.fields(script_module(script).Args):
        for name in {f.name, f.name.replace("_", "-")}:
            flags.add(f"--{name}")
            if f.type in (bool, "bool"):
                flags.add(f"--no-{name}")
                flags.add(f"--no_{name}")
    return flags


def check_extra(extra, runs, checkpoint_frequency, sweep_options=()):
    """The extra flags must not change a run's identity (its folder, name, env, seed, or its variant's flags;
    --total-timesteps excepted: a budget), and every script of the grid must take them: exit 1, resp. 2."""
    names = {a.split("=", 1)[0] for a in extra if a.startswith("--")}
    for flag in SWEEP_FLAGS:
        if flag in names:
            raise UsageError(f"{flag} is set by the sweep for every run; it cannot be an extra flag")
    for run in runs:
        owned = {f for f in VARIANTS[run.variant][1] if f.startswith("--")} - {"--total-timesteps"}
        if names & owned:
            raise UsageError(f"{sorted(names & owned)[0]} is set by the variant {run.variant}; choose another variant")
    if not extra:
        return
    for script in sorted({run.script for run in runs}):
        known = script_flags(script)
        for a in extra:
            flag = a.split("=", 1)[0]
            if a.startswith("--") and flag not in known:
                hint = " (a flag of the sweep: put it before --)" if flag in sweep_options else ""
                raise UsageError(f"{flag} after --: {script} has no such flag{hint}", EXIT_BAD_EXTRA)
    for variant in dict.fromkeys(run.variant for run in runs):
        run = next(r for r in runs if r.variant == variant)
        _, complaint = tyro_parse(run.script, run.command(checkpoint_frequency, extra)[2:])
        if complaint is not None:
            raise UsageError(f"the flags after -- do not parse for {run.script} ({variant}): {complaint}",
                             EXIT_BAD_EXTRA)


def planned_args(runs, checkpoint_frequency, extra):
    """{run name: the Args dict its planned command means} (tyro runs once per variant: the runs of a variant
    differ only in the flags the sweep sets)."""
    by_variant, planned = {}, {}
    for run in runs:
        if run.variant not in by_variant:
            parsed, complaint = tyro_parse(run.script, run.command(checkpoint_frequency, extra)[2:])
            if complaint is not None:  # the variants' own flags are the sweep's: a bug, not a user's input
                raise UsageError(f"{run.script} refuses the planned command of {run.variant}: {complaint}")
            by_variant[run.variant] = parsed
        planned[run.name] = {**by_variant[run.variant], "env_id": run.env_id, "seed": run.seed, "run_name": run.name}
    return planned


def flag_name(field_name):
    return "--" + field_name.replace("_", "-")


def show_value(value):
    if isinstance(value, list):
        return " ".join(map(str, value)) or "(none)"
    return str(value)


def mismatches(saved, planned, script):
    """Why a run folder is not the planned run: ["--num-q 3 in the run, 2 planned", ...]; [] when it is (it may
    still differ in FREE_ON_RESUME, and its budget may grow)."""
    if saved is None:
        return ["no readable args.json"]
    if saved.get("script") != Path(script).stem:
        return [f"made by {saved.get('script')}, planned {Path(script).stem}"]
    args, missing = saved["args"], "(absent)"
    out = []
    for key in sorted(set(args) | set(planned)):
        if key in FOLDER_FIELDS or key in FREE_ON_RESUME:
            continue
        if args.get(key, missing) != planned.get(key, missing):
            out.append(f"{flag_name(key)} {show_value(args.get(key, missing))} in the run, "
                       f"{show_value(planned.get(key, missing))} planned")
    run_total, total = args.get("total_timesteps"), planned["total_timesteps"]
    if not isinstance(run_total, int):
        out.append(f"--total-timesteps {show_value(run_total)} in the run, {total} planned")
    elif run_total > total:
        out.append(f"--total-timesteps {run_total} in the run, {total} planned (a run's budget only grows)")
    return out


def free_changes(saved, planned):
    """The FREE_ON_RESUME flags a resumed run takes new values of, as 'the flag new (was old)'."""
    args = saved["args"]
    return [f"{flag_name(k)} {show_value(planned[k])} (was {show_value(args[k])})"
            for k in FREE_ON_RESUME if k != "total_timesteps" and k in args and k in planned and args[k] != planned[k]]


def read_args_json(run_dir):
    try:
        saved = json.loads((Path(run_dir) / "args.json").read_text())
        return saved if isinstance(saved, dict) and isinstance(saved.get("args"), dict) else None
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------------------------------------------
# Each run's state


TO_RUN = ("extend", "resume", "new", "rerun")


@dataclass
class Plan:
    """A run's state (done / extend / resume / new / rerun / mismatched / diverged / failed / running), what is
    shown beside its name, and for the states that run: the command's budget and where the folder goes first."""
    run: Run
    state: str
    note: str = ""
    total: int | None = None
    move_to: Path | None = None  # moved aside by the sweep before the run starts (--rerun-mismatched/-failed)
    reset: str = ""  # why the run's attempt record starts over (--rerun-mismatched/-failed)
    command: list = field(default_factory=list)


def plan(runs, args, dry_run=False):
    """[Plan] of every run, in the grid's order. Raises UsageError when sacct does not answer."""
    live = live_jobs([r.name for r in runs])
    planned = planned_args(runs, args.checkpoint_frequency, args.extra)
    return [plan_run(run, planned[run.name], live.get(run.name), args, dry_run) for run in runs]


def plan_run(run, planned, live, args, dry_run):
    """The run's state, in this order: running (a live job); done or mismatched (the folder against the plan);
    diverged or failed 3 times (its attempt record); extend, resume, rerun or new (the folder)."""
    name, run_dir, total = run.name, RUNS / run.name, planned["total_timesteps"]
    command = run.command(args.checkpoint_frequency, args.extra)
    if live is not None:
        status = run_status(name)
        return Plan(run, "running", f"{live}" + (f": {status}" if status else ": no [status] line in its log yet"))
    has_final, has_checkpoint = (run_dir / "final.json").exists(), (run_dir / "checkpoint.pt").exists()
    saved, differ = None, []
    if has_final or has_checkpoint:  # a folder without either failed before its first checkpoint: a rerun
        saved = read_args_json(run_dir)
        differ = mismatches(saved, planned, run.script)
        run_total = saved["args"].get("total_timesteps") if saved else None
        if not differ and has_final and total > run_total and not has_checkpoint:
            differ = [f"--total-timesteps {run_total} in the run, {total} planned, and no checkpoint.pt to extend "
                      "it from"]
        if not differ and has_final and total == run_total:
            final = read_final(run_dir)
            return Plan(run, "done", f"final score {final.get('final_score', float('nan')):.1f} at step "
                                     f"{final.get('global_step')}")
    if differ:
        if not args.rerun_mismatched:
            return Plan(run, "mismatched", "; ".join(differ) + " (--rerun-mismatched moves it aside and starts it "
                                                               "again)")
        move_to = failed_name(run_dir, "mismatched")
        return Plan(run, "rerun", f"--rerun-mismatched ({'; '.join(differ)}), moving {run_dir} to {move_to}",
                    total, move_to, "--rerun-mismatched", command)

    record = read_attempts(name)
    history = list(record["history"])
    if record.get("open"):  # the last attempt never reported (killed together with its job or sweep)
        history.append(lost_entry(record["open"], checkpoint_step(run_dir)))
        if not dry_run:
            record["history"], record["open"] = history, None
            write_attempts(name, record)
    last, streak = last_outcome(history), failure_streak(history)
    if last is not None and last["kind"] == "diverged" or streak >= MAX_FAILURES:
        why = describe(last) if last["kind"] == "diverged" else f"failed {streak} times, the last: {describe(last)}"
        if not args.rerun_failed:
            state = "diverged" if last["kind"] == "diverged" else "failed"
            return Plan(run, state, f"{why}; left alone (--rerun-failed starts it again from step 0)")
        move_to = failed_name(run_dir) if run_dir.exists() else None
        return Plan(run, "rerun", f"--rerun-failed after it {why}"
                    + (f", moving {run_dir} to {move_to}" if move_to else ""), total, move_to, "--rerun-failed",
                    command)

    if not run_dir.exists():
        return Plan(run, "new", streak_note(streak, last).lstrip(), total, command=command)
    if not has_final and not has_checkpoint:  # failed before its first checkpoint: nothing to resume
        return Plan(run, "rerun", f"moving the failed {run_dir} to {failed_name(run_dir)}" + streak_note(streak, last),
                    total, command=command)
    changes = free_changes(saved, planned)
    also = f", with {', '.join(changes)}" if changes else ""
    if has_final:
        return Plan(run, "extend", f"from {run_total} to {total} steps{also}" + streak_note(streak, last), total,
                    command=resume_command(command, total, run_dir))
    step = checkpoint_step(run_dir)
    return Plan(run, "resume", f"at step {step if step is not None else '?'} of {total}{also}"
                + streak_note(streak, last), total, command=resume_command(command, total, run_dir))


def streak_note(streak, last):
    if not streak:
        return ""
    times = "once" if streak == 1 else f"{streak} times"
    return f" (failed {times} without progress, the last: {describe(last)}; left alone after {MAX_FAILURES})"


def prepare(entry):
    """Just before a planned run starts: move its folder aside and start its attempt record over if the plan
    says so."""
    if entry.move_to is not None and (RUNS / entry.run.name).exists():
        os.rename(RUNS / entry.run.name, entry.move_to)
    if entry.reset:
        reset_attempts(entry.run.name, entry.reset)


# ---------------------------------------------------------------------------------------------------------------
# Runs already queued or running elsewhere (another sweep, or a Slurm job from an earlier call)


def write_marker(name, executor, job_id):
    (LOGS / f"{name}.job").write_text(json.dumps({"executor": executor, "job_id": job_id,
                                                  "host": socket.gethostname()}))


def live_jobs(names):
    """{name: description} of the runs whose last submitted job is still queued or running."""
    markers = {}
    for name in names:
        try:
            markers[name] = json.loads((LOGS / f"{name}.job").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            pass
    live = {}
    slurm = {n: m["job_id"] for n, m in markers.items() if m["executor"] == "slurm"}
    for name, m in markers.items():
        if m["executor"] == "local" and m["host"] == socket.gethostname() and submitit_alive(int(m["job_id"])):
            live[name] = f"in another sweep on this machine (pid {m['job_id']})"
    if slurm:
        states = slurm_states(sorted(set(slurm.values())))
        for name, job_id in slurm.items():
            if states.get(job_id, "").split(" ")[0] in LIVE_SLURM_STATES:
                live[name] = f"{states[job_id].lower()} on Slurm (job {job_id})"
    return live


def submitit_alive(pid):
    """Whether pid is a live submitit process (a local job's controller), not a later process given its pid."""
    try:
        return b"submitit" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: trust the pid alone
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True


def slurm_states(job_ids):
    """{job_id: sacct State} for array tasks like 1234_5. When sacct does not answer (not installed, accounting
    off, a timeout, an error) the sweep cannot tell which earlier jobs still run, and refuses to guess: a live
    run submitted again would have two jobs writing one folder."""
    command = ["sacct", "-o", "JobID,State", "--parsable2"]
    for array_id in sorted({j.split("_")[0] for j in job_ids}):
        command += ["-j", array_id]
    hint = ("cannot tell whether the Slurm jobs of earlier sweeps still run; rerun when sacct answers "
            "(or delete runs/sweep/NAME.job of jobs known to be over)")
    try:
        proc = subprocess.run(command, capture_output=True, text=True, timeout=60)
    except OSError as e:
        raise UsageError(f"sacct failed ({e.strerror or e}): {hint}") from None
    except subprocess.TimeoutExpired:
        raise UsageError(f"sacct did not answer in 60 s: {hint}") from None
    if proc.returncode != 0:
        said = last_line(proc.stderr) or last_line(proc.stdout) or "no output"
        raise UsageError(f"sacct failed (exit {proc.returncode}: {said}): {hint}")
    # submitit's reader, which expands pending ranges such as 1234_[3-9%2]
    return {job_id: info.get("State", "") for job_id, info in SlurmInfoWatcher().read_info(proc.stdout).items()}


# ---------------------------------------------------------------------------------------------------------------
# Executing


def parse_time(text):
    """Slurm's --time (MM, MM:SS, HH:MM:SS, D-HH, D-HH:MM, D-HH:MM:SS) in whole minutes, at least 1."""
    days, dash, clock = text.partition("-") if "-" in text else ("0", "", text)
    try:
        d, parts = int(days), [int(p) for p in clock.split(":")]
    except ValueError:
        parts = []
    if not 1 <= len(parts) <= 3 or min(parts + [d]) < 0:
        raise UsageError(f"--time {text!r}: give minutes, HH:MM:SS or D-HH:MM:SS")
    if dash:
        h, m, s = (parts + [0, 0])[:3]
    else:
        h, m, s = {1: (0, parts[0], 0), 2: (0, *parts), 3: tuple(parts)}[len(parts)]
    minutes = d * 1440 + h * 60 + m + s // 60
    if minutes < 1:
        raise UsageError(f"--time {text!r} is under a minute")
    return minutes


def make_executor(args):
    folder = LOGS / "submitit"
    if args.executor == "local":
        executor = submitit.AutoExecutor(folder=folder, cluster="local")
        executor.update_parameters(timeout_min=10**7)  # no time limit on this machine
        return executor
    try:
        executor = submitit.AutoExecutor(folder=folder, cluster="slurm", slurm_max_num_timeout=SLURM_MAX_REQUEUES)
    except RuntimeError as e:  # no srun on PATH
        raise UsageError(f"--executor slurm: {e}") from None
    params = dict(name="aeq-sweep", timeout_min=parse_time(args.time), cpus_per_task=args.cpus_per_run,
                  tasks_per_node=1, slurm_signal_delay_s=SLURM_SIGNAL_DELAY_S,
                  slurm_additional_parameters={"requeue": True})  # Slurm may requeue on preemption too
    if args.partition:
        params["slurm_partition"] = args.partition
    if args.gpus_per_run:
        params["gpus_per_node"] = args.gpus_per_run
    if args.array_parallelism:
        params["slurm_array_parallelism"] = args.array_parallelism
    executor.update_parameters(**params)
    return executor


def job_env(args):
    if args.executor == "local":
        threads = max(1, len(os.sched_getaffinity(0)) // args.jobs)  # the cores, split between the runs
        return {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
                "CUDA_VISIBLE_DEVICES": os.environ.get("CUDA_VISIBLE_DEVICES")}
    return {"OMP_NUM_THREADS": str(args.cpus_per_run), "MKL_NUM_THREADS": str(args.cpus_per_run)}


def make_job(entry, args, env):
    run = entry.run
    return RunJob(run.name, run.command(args.checkpoint_frequency, args.extra), Path.cwd(), LOGS / f"{run.name}.log",
                  env, entry.total)


def submit_local(executor, job):
    # the job's processes ignore Ctrl-C (they inherit SIG_IGN): the sweep stops them itself, with a checkpoint
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        submitted = executor.submit(job)
    finally:
        signal.signal(signal.SIGINT, previous)
    write_marker(job.name, "local", submitted.job_id)
    return submitted


def stop_local(names):
    for name in names:
        try:
            os.kill(int(pid_path(name).read_text()), signal.SIGTERM)  # the script writes a checkpoint, exits 75
        except (FileNotFoundError, ValueError, ProcessLookupError):
            pass  # not started yet, or already finished


def outcome(job, name, submitted_at):
    """(status, details) of a finished submitit job: done / stopped / failed; a failure's details are its
    attempt record's entry (kind, exit, message)."""
    if job.exception() is None:
        result = job.result()
        return result["status"], result
    record = read_attempts(name)
    if record.get("open"):  # the job died without closing its attempt
        entry = end_attempt(name, "lost", None, checkpoint_step(RUNS / name), "its job died without a report")
    elif record["history"] and (record["history"][-1].get("ended") or "") >= submitted_at:
        entry = record["history"][-1]
    else:  # it failed before it started the script
        entry = {"kind": "crashed", "exit": None, "message": last_line(str(job.exception()))}
    return "failed", entry


class Progress:
    """One line per finished run, every running run's [status] every status_every seconds and, on a terminal,
    a bar over the runs."""

    def __init__(self, total, status_every=0.0):
        self.bar = tqdm(total=total, unit="run", disable=not sys.stdout.isatty(), dynamic_ncols=True)
        self.results = {}  # name: (how it started, status, details)
        self.status_every, self.last_status = status_every, time.time()

    def finished(self, run, how, status, details):
        if how != "rerun":  # how the last attempt started: a requeued run resumed
            how = details.get("state", how)
        self.results[run.name] = (how, status, details)
        if status == "done":
            line = (f"done     {run.name}  final score {details['final_score']:.1f}  "
                    f"wall {details['wall_time_s']:.0f} s"
                    + {"resume": "  (resumed)", "extend": "  (extended)", "rerun": "  (rerun)"}.get(how, ""))
        elif status == "stopped":
            line = f"stopped  {run.name}  (checkpoint written: rerun the sweep to resume)"
        elif details.get("kind") == "diverged":
            line = (f"diverged {run.name}  {describe(details)}: later sweeps leave it alone (--rerun-failed)  "
                    f"(log: {LOGS / (run.name + '.log')})")
        else:
            line = f"failed   {run.name}  {describe(details)}  (log: {LOGS / (run.name + '.log')})"
        self.bar.write(line)
        self.bar.update(1)

    def status(self, names, force=False):
        """Every running run's step, total and ETA, from the last [status] line of its log."""
        if not names or not (force or self.status_every and time.time() - self.last_status >= self.status_every):
            return
        self.last_status = time.time()
        for name in names:
            self.bar.write(f"status   {name}  {run_status(name) or 'no [status] line in its log yet'}")

    def close(self):
        self.bar.close()


def report_done(jobs, progress):
    """Reports and drops the finished ones of jobs = {name: (entry, submitit job, submitted at)}; returns the
    details of the failures among them."""
    failures = []
    for name in [n for n, (_, job, _) in jobs.items() if job.done()]:
        entry, job, submitted_at = jobs.pop(name)
        status, details = outcome(job, name, submitted_at)
        progress.finished(entry.run, entry.state, status, details)
        if status == "failed":
            failures.append(details)
    return failures


def wait_for(jobs, progress, poll_s=1.0):
    while jobs:
        report_done(jobs, progress)
        progress.status(list(jobs))
        if jobs:
            time.sleep(poll_s)


def now():
    return time.strftime("%Y-%m-%d %H:%M:%S")


def execute_local(args, executor, todo, progress):
    """Runs todo, --jobs at a time; returns (the entries not started, the disk-full message or None)."""
    env = job_env(args)
    pending = list(todo)
    running = {}
    disk_full = None
    try:
        while pending or running:
            while pending and len(running) < args.jobs and disk_full is None:
                entry = pending.pop(0)
                prepare(entry)
                running[entry.run.name] = (entry, submit_local(executor, make_job(entry, args, env)), now())
            for details in report_done(running, progress):
                if details.get("kind") == "disk full" and disk_full is None:
                    disk_full = details.get("message") or "no space left on device"
                    if pending:
                        progress.bar.write(f"disk full ({disk_full}): not starting the {len(pending)} remaining "
                                           "runs; free some space and rerun this command")
            if disk_full is not None and not running:
                break
            progress.status(list(running))
            time.sleep(0.5)
    except KeyboardInterrupt:
        progress.bar.write(f"interrupted: stopping {len(running)} running runs with a checkpoint "
                           f"({len(pending)} not started)")
        stop_local(running)
        wait_for(running, progress)
        return pending, disk_full
    return pending, disk_full


def execute_slurm(args, executor, todo, progress):
    env = job_env(args)
    for entry in todo:
        prepare(entry)
    run_jobs = [make_job(entry, args, env) for entry in todo]
    submitted_at = now()
    with executor.batch():  # one job array
        jobs = [executor.submit(rj) for rj in run_jobs]
    for entry, job in zip(todo, jobs):
        write_marker(entry.run.name, "slurm", job.job_id)
    array_id = jobs[0].job_id.split("_")[0]
    progress.bar.write(f"submitted Slurm job array {array_id} ({len(jobs)} runs); submitit's files in "
                       f"{LOGS / 'submitit'}")
    if args.no_wait:
        return [], None
    try:
        wait_for({entry.run.name: (entry, job, submitted_at) for entry, job in zip(todo, jobs)}, progress)
    except KeyboardInterrupt:
        progress.bar.write(f"stopped waiting: the array {array_id} keeps running; rerun this command to follow it")
    return [], None


# ---------------------------------------------------------------------------------------------------------------


def display(command):
    """A command as a user would type it (python, the script's path from here)."""
    script = Path(command[1])
    shown = ["python", str(script.relative_to(Path.cwd()) if script.is_relative_to(Path.cwd()) else script), *command[2:]]
    return shlex.join(shown)


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 1, as every other bad input
        raise UsageError(message)


def make_parser():
    parser = Parser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="variants: " + ", ".join(f"{n} ({s}{' ' if f else ''}{' '.join(f)})" for n, (s, f) in VARIANTS.items()))
    grid = parser.add_argument_group("the grid")
    grid.add_argument("--table", help="the paper's table: 1, 2 or 3")
    grid.add_argument("--fig", help="the paper's figure: 8 (beta_b and beta_s on HalfCheetah)")
    grid.add_argument("--script", help="aeq_td3.py or aeq_sac.py, with --variants and --env-ids")
    grid.add_argument("--env-ids", nargs="+", help="environments (with --table/--fig: instead of the paper's)")
    grid.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5], help="seeds (default: 1 2 3 4 5)")
    grid.add_argument("--variants", nargs="+", help="the paper's row names (with --table/--fig: a subset of its rows)")
    grid.add_argument("--checkpoint-frequency", type=int, default=50_000,
                      help="each run writes its checkpoint every this many steps (default: 50000)")
    grid.add_argument("--dry-run", action="store_true",
                      help="print each run's state (done, extend, resume at step k of n, new, rerun, mismatched "
                           "and the flags, diverged, failed, running with its step and ETA) and command; run nothing")
    grid.add_argument("--rerun-mismatched", action="store_true",
                      help="move the folders of mismatched runs aside (runs/NAME.mismatched-N) and run them again")
    grid.add_argument("--rerun-failed", action="store_true",
                      help=f"move the folders of diverged runs and of runs that failed {MAX_FAILURES} times aside "
                           "(runs/NAME.failed-N) and run them again from step 0")
    ex = parser.add_argument_group("where the runs go")
    ex.add_argument("--executor", choices=("local", "slurm"), default="local")
    ex.add_argument("--jobs", type=int, default=1, help="local: runs at once; each gets cores / jobs threads")
    ex.add_argument("--status-every", type=float, default=300.0, metavar="SECONDS",
                    help="print every running run's step, total and ETA this often (0: never; default 300)")
    ex.add_argument("--partition", help="slurm: the partition")
    ex.add_argument("--time", help="slurm: each job's time limit; a run that reaches it is requeued and resumes "
                                   "(default 24:00:00)")
    ex.add_argument("--cpus-per-run", type=int, help="slurm: cores (and torch threads) per run (default 1)")
    ex.add_argument("--gpus-per-run", type=int, default=0, help="slurm: GPUs per run")
    ex.add_argument("--array-parallelism", type=int, help="slurm: at most this many runs of the array at once")
    ex.add_argument("--no-wait", action="store_true", help="slurm: submit and return without following the runs")
    return parser


def parse(argv):
    parser = make_parser()
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    else:
        extra = []
    args = parser.parse_args(argv)
    args.extra = extra
    args.sweep_options = set(parser._option_string_actions)
    for name in ("jobs", "cpus_per_run", "checkpoint_frequency", "array_parallelism"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if args.gpus_per_run < 0:
        raise UsageError(f"--gpus-per-run must not be negative, got {args.gpus_per_run}")
    if args.status_every < 0:
        raise UsageError(f"--status-every must not be negative, got {args.status_every}")
    if args.executor == "local":
        used = [f"--{n.replace('_', '-')}" for n in ("partition", "time", "cpus_per_run", "gpus_per_run",
                                                      "array_parallelism", "no_wait")
                if getattr(args, n) not in (None, 0, False)]
        if used:
            raise UsageError(f"{used[0]} is for --executor slurm")
    else:
        args.time = args.time or "24:00:00"
        args.cpus_per_run = args.cpus_per_run or 1
        parse_time(args.time)
    return args


def interrupt(signum, frame):
    raise KeyboardInterrupt


# how each state reads in the counts
STATE_COUNTS = (("done", "done"), ("extend", "to extend"), ("resume", "to resume"), ("new", "new"),
                ("rerun", "to rerun"), ("mismatched", "mismatched"), ("diverged", "diverged"),
                ("failed", f"failed {MAX_FAILURES} times"), ("running", "running elsewhere"))


def state_counts(planned):
    return ", ".join(f"{sum(e.state == s for e in planned)} {words}" for s, words in STATE_COUNTS)


def print_dry_run(planned, args):
    for entry in planned:
        state = "failed 3 times" if entry.state == "failed" else entry.state
        print(f"# {state}: {entry.run.name}" + (f": {entry.note}" if entry.note else ""))
        if entry.state in TO_RUN:
            print(display(entry.command))
    todo = sum(e.state in TO_RUN for e in planned)
    print(f"# {len(planned)} runs: {state_counts(planned)}"
          + (f" (a Slurm array of {todo})" if args.executor == "slurm" and todo else ""))


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = parse(argv)
        runs, not_run = expand(args)
        check_scripts(runs)
        check_extra(args.extra, runs, args.checkpoint_frequency, args.sweep_options)
        planned = plan(runs, args, dry_run=args.dry_run)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    if not_run:
        print(f"# not run: {not_run}")
    if args.dry_run:
        print_dry_run(planned, args)
        return
    todo = [e for e in planned if e.state in TO_RUN]
    for entry in planned:
        if entry.state not in TO_RUN + ("done",):
            state = "failed 3 times" if entry.state == "failed" else entry.state
            print(f"left alone: {entry.run.name} ({state}: {entry.note})")
    LOGS.mkdir(parents=True, exist_ok=True)
    try:
        executor = make_executor(args) if todo else None
    except UsageError as e:
        sys.exit(f"error: {e}")
    progress = Progress(len(todo), args.status_every)
    # a SIGTERM to the sweep (a batch system, `timeout`) stops it as Ctrl-C does: runs keep their checkpoints
    previous = signal.signal(signal.SIGTERM, interrupt)
    not_started, disk_full = [], None
    try:
        if todo:
            execute = execute_local if args.executor == "local" else execute_slurm
            not_started, disk_full = execute(args, executor, todo, progress)
    except KeyboardInterrupt:  # a second Ctrl-C while the runs write their checkpoints
        sys.exit("interrupted again: the stopped runs finish writing their checkpoints on their own")
    finally:
        progress.close()
        signal.signal(signal.SIGTERM, previous)
    summarize(planned, progress.results, not_started, disk_full)
    results = progress.results.values()
    if any(status == "failed" and d.get("kind") != "disk full" for _, status, d in results):
        sys.exit(1)
    if disk_full is not None:
        sys.exit(EXIT_DISK_FULL)
    if not_started or any(status == "stopped" for _, status, _ in results):
        sys.exit(EXIT_REQUEUE)


def summarize(planned, results, not_started, disk_full):
    """One line that counts every run by its state, then the end of each failed run's log."""
    done = [n for n, (_, s, _) in results.items() if s == "done"]
    how = {n: h for n, (h, s, _) in results.items() if s == "done"}
    failed = [n for n, (_, s, d) in results.items() if s == "failed" and d.get("kind") not in ("diverged", "disk full")]
    diverged = [n for n, (_, s, d) in results.items() if s == "failed" and d.get("kind") == "diverged"]
    full = [n for n, (_, s, d) in results.items() if s == "failed" and d.get("kind") == "disk full"]
    stopped = [n for n, (_, s, _) in results.items() if s == "stopped"]
    left = {s: sum(e.state == s for e in planned) for s in ("done", "mismatched", "diverged", "failed", "running")}
    print(f"sweep: {len(planned)} runs: {len(done)} done now ({sum(h == 'extend' for h in how.values())} extended, "
          f"{sum(h == 'resume' for h in how.values())} resumed, {sum(h == 'rerun' for h in how.values())} rerun), "
          f"{left['done']} already done, {len(failed)} failed, {len(diverged)} diverged, {len(full)} out of disk "
          f"space, {len(stopped) + len(not_started)} stopped or not started; left alone: {left['mismatched']} "
          f"mismatched, {left['diverged']} diverged before, {left['failed']} failed {MAX_FAILURES} times, "
          f"{left['running']} running elsewhere")
    for name in failed + diverged + full:
        kind = results[name][2].get("kind")
        print(f"{kind if kind in ('diverged', 'disk full') else 'failed'}: {name} ({describe(results[name][2])}), "
              f"the end of {LOGS / (name + '.log')}:")
        for line in log_tail(LOGS / f"{name}.log"):
            print(f"    {line}")
    if disk_full is not None:
        print(f"disk full: {disk_full}; free some space and rerun the same command")
    elif stopped or not_started:
        print("rerun the same command to resume the stopped runs and start the others")


if __name__ == "__main__":
    main()
