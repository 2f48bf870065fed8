"""Runs a grid of training runs (env ids x seeds x the paper's variants), locally or as a Slurm job array.

Every run gets the folder runs/{env_id}__{variant}__{seed}, so running the same sweep again skips the runs that
finished, resumes the unfinished ones from their checkpoints and reruns the failed ones.

    python scripts/sweep.py --table 1 --dry-run                  # the commands of the paper's Table 1
    python scripts/sweep.py --table 3 --jobs 2                   # two runs at a time on this machine
    python scripts/sweep.py --script aeq_td3.py --env-ids Hopper-v5 --seeds 1 2 --variants AEQ-TD3 TD3 \\
        -- --total-timesteps 100000                              # after --: extra flags for every run
    python scripts/sweep.py --table 2 --executor slurm --partition gpu --time 12:00:00 --gpus-per-run 1
"""
import argparse
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cloudpickle
import submitit
from submitit.core.job_environment import JobEnvironment
from submitit.slurm.slurm import SlurmInfoWatcher
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
RUNS = Path("runs")  # the scripts write runs/{run_name} under the current directory
LOGS = RUNS / "sweep"  # per-run logs (NAME.log), job markers (NAME.job) and submitit's folder
EXIT_REQUEUE = 75  # a script stopped by SIGTERM exits with this after writing its checkpoint
STOP_TIMEOUT_S = 90  # how long a stopped script may take to write its checkpoint
SLURM_SIGNAL_DELAY_S = 120  # Slurm warns the job this long before its time limit (> STOP_TIMEOUT_S)
SLURM_MAX_REQUEUES = 20  # time-limit requeues per run: a 2M-step run may need several --time slots
# sacct states of a job that will still run (PREEMPTED is final: a requeued job shows REQUEUED, then PENDING)
LIVE_SLURM_STATES = {"PENDING", "RUNNING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED", "CONFIGURING", "COMPLETING",
                     "SUSPENDED", "RESIZING", "SIGNALING", "STAGE_OUT"}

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
    """Bad input, reported as one line."""


# ---------------------------------------------------------------------------------------------------------------
# A run's folder: its state, and moving a failed one aside


def run_state(run_dir):
    """done (final.json), resume (a checkpoint, no final.json), rerun (a folder without either) or fresh."""
    run_dir = Path(run_dir)
    if (run_dir / "final.json").exists():
        return "done"
    if (run_dir / "checkpoint.pt").exists():
        return "resume"
    return "rerun" if run_dir.exists() else "fresh"


def failed_name(run_dir):
    """The first free runs/NAME.failed-N, where a failed run's folder is kept."""
    n = 1
    while Path(f"{run_dir}.failed-{n}").exists():
        n += 1
    return Path(f"{run_dir}.failed-{n}")


def with_resume(command, state, run_dir):
    return list(command) + (["--resume", str(run_dir)] if state == "resume" else [])


def read_final(run_dir):
    with open(Path(run_dir) / "final.json") as f:
        return json.load(f)


def pid_path(name):
    """Where a running job keeps its script's pid (the local sweep stops a run through it)."""
    return LOGS / f"{name}.pid"


def log_tail(path, lines=15):
    try:
        with open(path, errors="replace") as f:
            return f.read().splitlines()[-lines:]
    except FileNotFoundError:
        return ["(no log)"]


# ---------------------------------------------------------------------------------------------------------------
# The job: one run of a script, as a subprocess that submitit can checkpoint and requeue


class RunJob(submitit.helpers.Checkpointable):
    """Runs one script command in `cwd`, its output appended to `log`; resumes or moves aside by the folder's state.

    The state is read when the job starts, not when it is submitted, so a job that Slurm requeues (preemption,
    time limit, node failure) resumes from whatever checkpoint the previous attempt left.
    """

    def __init__(self, name, command, cwd, log, env):
        self.name, self.command, self.cwd, self.log, self.env = name, list(command), str(cwd), str(log), dict(env)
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

    def __call__(self):
        os.chdir(self.cwd)
        state = run_state(self.run_dir)
        if state == "done":
            return {"status": "done", "state": state, **read_final(self.run_dir)}
        if state == "rerun":
            os.rename(self.run_dir, failed_name(self.run_dir))  # keep what the failed attempt wrote
        command = with_resume(self.command, state, self.run_dir)
        Path(self.log).parent.mkdir(parents=True, exist_ok=True)
        usr_sig = JobEnvironment._usr_sig()
        with open(self.log, "a") as log:
            threads = self.env.get("OMP_NUM_THREADS")
            log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} on {socket.gethostname()}, {state}, "
                      f"OMP_NUM_THREADS={threads}: {shlex.join(command)}\n")
            log.flush()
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
        if rc == 0 and (self.run_dir / "final.json").exists():
            return {"status": "done", "state": state, **read_final(self.run_dir)}
        if rc == EXIT_REQUEUE:
            if os.environ.get("SUBMITIT_EXECUTOR") == "slurm":
                time.sleep(STOP_TIMEOUT_S)  # stopped by Slurm's SIGTERM: submitit's requeue signal may follow
            return {"status": "stopped", "state": state}
        raise RuntimeError(f"{self.name}: {Path(command[1]).name} exited with {rc}"
                           + (" without writing final.json" if rc == 0 else "") + f" (log: {self.log})")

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
        return submitit.helpers.DelayedSubmission(RunJob(self.name, self.command, self.cwd, self.log, self.env))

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

    def command(self, checkpoint_frequency, extra, state="fresh"):
        """The script's command line; with state "resume", the same plus --resume runs/NAME."""
        script, flags = VARIANTS[self.variant]
        command = [sys.executable, str(ROOT / script), "--run-name", self.name, "--exp-name", self.variant,
                   "--env-id", self.env_id, "--seed", str(self.seed), *flags,
                   "--checkpoint-frequency", str(checkpoint_frequency), *extra]
        return with_resume(command, state, RUNS / self.name)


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


def check_extra(extra, runs):
    """The extra flags must not change a run's identity: its folder, name, env, seed, or its variant's flags
    (--total-timesteps excepted: a budget, which may also grow on resume)."""
    names = {a.split("=", 1)[0] for a in extra if a.startswith("--")}
    for flag in SWEEP_FLAGS:
        if flag in names:
            raise UsageError(f"{flag} is set by the sweep for every run; it cannot be an extra flag")
    for run in runs:
        owned = {f for f in VARIANTS[run.variant][1] if f.startswith("--")} - {"--total-timesteps"}
        if names & owned:
            raise UsageError(f"{sorted(names & owned)[0]} is set by the variant {run.variant}; choose another variant")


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
            live[name] = f"running in another sweep on this machine (pid {m['job_id']})"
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
    """{job_id: sacct State} for array tasks like 1234_5; {} where sacct is not available."""
    command = ["sacct", "-o", "JobID,State", "--parsable2"]
    for array_id in sorted({j.split("_")[0] for j in job_ids}):
        command += ["-j", array_id]
    try:
        out = subprocess.run(command, capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.TimeoutExpired):
        return {}
    # submitit's reader, which expands pending ranges such as 1234_[3-9%2]
    return {job_id: info.get("State", "") for job_id, info in SlurmInfoWatcher().read_info(out).items()}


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


def outcome(job):
    """(status, details) of a finished submitit job: done / stopped / failed."""
    exception = job.exception()
    if exception is not None:
        return "failed", {}
    result = job.result()
    return result["status"], result


class Progress:
    """One line per finished run and, on a terminal, a bar over the runs."""

    def __init__(self, total):
        self.bar = tqdm(total=total, unit="run", disable=not sys.stdout.isatty(), dynamic_ncols=True)
        self.results = {}

    def finished(self, run, how, status, details):
        how = details.get("state", how)  # how the last attempt started: a requeued run resumed
        self.results[run.name] = (how, status)
        if status == "done":
            line = (f"done     {run.name}  final score {details['final_score']:.1f}  "
                    f"wall {details['wall_time_s']:.0f} s" + ("  (resumed)" if how == "resume" else ""))
        elif status == "stopped":
            line = f"stopped  {run.name}  (checkpoint written: rerun the sweep to resume)"
        else:
            line = f"failed   {run.name}  (log: {LOGS / (run.name + '.log')})"
        self.bar.write(line)
        self.bar.update(1)

    def close(self):
        self.bar.close()


def report_done(jobs, progress):
    """Reports and drops the finished ones of jobs = {name: (run, how, submitit job)}."""
    for name in [n for n, (_, _, job) in jobs.items() if job.done()]:
        run, how, job = jobs.pop(name)
        progress.finished(run, how, *outcome(job))


def wait_for(jobs, progress, poll_s=1.0):
    while jobs:
        report_done(jobs, progress)
        if jobs:
            time.sleep(poll_s)


def execute_local(args, executor, todo, progress):
    env = job_env(args)
    pending = list(todo)
    running = {}
    try:
        while pending or running:
            while pending and len(running) < args.jobs:
                run, how = pending.pop(0)
                run_job = RunJob(run.name, run.command(args.checkpoint_frequency, args.extra), Path.cwd(),
                                 LOGS / f"{run.name}.log", env)
                running[run.name] = (run, how, submit_local(executor, run_job))
            report_done(running, progress)
            time.sleep(0.5)
    except KeyboardInterrupt:
        progress.bar.write(f"interrupted: stopping {len(running)} running runs with a checkpoint "
                           f"({len(pending)} not started)")
        stop_local(running)
        wait_for(running, progress)
        return pending
    return []


def execute_slurm(args, executor, todo, progress):
    env = job_env(args)
    run_jobs = [RunJob(run.name, run.command(args.checkpoint_frequency, args.extra), Path.cwd(),
                       LOGS / f"{run.name}.log", env) for run, _ in todo]
    with executor.batch():  # one job array
        jobs = [executor.submit(rj) for rj in run_jobs]
    for (run, _), job in zip(todo, jobs):
        write_marker(run.name, "slurm", job.job_id)
    array_id = jobs[0].job_id.split("_")[0]
    progress.bar.write(f"submitted Slurm job array {array_id} ({len(jobs)} runs); submitit's files in "
                       f"{LOGS / 'submitit'}")
    if args.no_wait:
        return []
    try:
        wait_for({run.name: (run, how, job) for (run, how), job in zip(todo, jobs)}, progress)
    except KeyboardInterrupt:
        progress.bar.write(f"stopped waiting: the array {array_id} keeps running; rerun this command to follow it")
    return []


# ---------------------------------------------------------------------------------------------------------------


def display(command):
    """A command as a user would type it (python, the script's path from here)."""
    script = Path(command[1])
    shown = ["python", str(script.relative_to(Path.cwd()) if script.is_relative_to(Path.cwd()) else script), *command[2:]]
    return shlex.join(shown)


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 1, as every other bad input
        raise UsageError(message)


def parse(argv):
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
    grid.add_argument("--dry-run", action="store_true", help="print each run's state and command, run nothing")
    ex = parser.add_argument_group("where the runs go")
    ex.add_argument("--executor", choices=("local", "slurm"), default="local")
    ex.add_argument("--jobs", type=int, default=1, help="local: runs at once; each gets cores / jobs threads")
    ex.add_argument("--partition", help="slurm: the partition")
    ex.add_argument("--time", help="slurm: each job's time limit; a run that reaches it is requeued and resumes "
                                   "(default 24:00:00)")
    ex.add_argument("--cpus-per-run", type=int, help="slurm: cores (and torch threads) per run (default 1)")
    ex.add_argument("--gpus-per-run", type=int, default=0, help="slurm: GPUs per run")
    ex.add_argument("--array-parallelism", type=int, help="slurm: at most this many runs of the array at once")
    ex.add_argument("--no-wait", action="store_true", help="slurm: submit and return without following the runs")
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    else:
        extra = []
    args = parser.parse_args(argv)
    args.extra = extra
    for name in ("jobs", "cpus_per_run", "checkpoint_frequency", "array_parallelism"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if args.gpus_per_run < 0:
        raise UsageError(f"--gpus-per-run must not be negative, got {args.gpus_per_run}")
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


def plan(runs):
    """[(run, how)], how one of done / resume / rerun / fresh / running (with its description)."""
    live = live_jobs([r.name for r in runs])
    return [(run, live[run.name] if run.name in live else run_state(RUNS / run.name)) for run in runs]


def interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = parse(argv)
        runs, not_run = expand(args)
        check_scripts(runs)
        check_extra(args.extra, runs)
        planned = plan(runs)
    except UsageError as e:
        sys.exit(f"error: {e}")
    if not_run:
        print(f"# not run: {not_run}")
    todo = [(run, how) for run, how in planned if how in ("resume", "rerun", "fresh")]
    already = [run for run, how in planned if how == "done"]
    elsewhere = [(run, how) for run, how in planned if how not in ("done", "resume", "rerun", "fresh")]
    if args.dry_run:
        for run, how in planned:
            if how == "done":
                print(f"# done: {RUNS / run.name} (final score {read_final(RUNS / run.name)['final_score']:.1f})")
            elif how in ("resume", "rerun", "fresh"):
                note = {"resume": "# resume", "fresh": "# new",
                        "rerun": f"# rerun, moving the failed {RUNS / run.name} to {failed_name(RUNS / run.name)}"}
                print(f"{note[how]}: {run.name}\n{display(run.command(args.checkpoint_frequency, args.extra, how))}")
            else:
                print(f"# {how}: {run.name}")
        print(f"# {len(runs)} runs: {len(already)} done, {len(todo)} to run, {len(elsewhere)} queued or running "
              f"elsewhere" + (f" (a Slurm array of {len(todo)})" if args.executor == "slurm" and todo else ""))
        return
    for run, how in elsewhere:
        print(f"left alone: {run.name} ({how})")
    LOGS.mkdir(parents=True, exist_ok=True)
    try:
        executor = make_executor(args) if todo else None
    except UsageError as e:
        sys.exit(f"error: {e}")
    progress = Progress(len(todo))
    # a SIGTERM to the sweep (a batch system, `timeout`) stops it as Ctrl-C does: runs keep their checkpoints
    signal.signal(signal.SIGTERM, interrupt)
    not_started = []
    try:
        if todo:
            execute = execute_local if args.executor == "local" else execute_slurm
            not_started = execute(args, executor, todo, progress)
    except KeyboardInterrupt:  # a second Ctrl-C while the runs write their checkpoints
        sys.exit("interrupted again: the stopped runs finish writing their checkpoints on their own")
    finally:
        progress.close()
    summarize(runs, already, elsewhere, progress.results, not_started)
    if any(status == "failed" for _, status in progress.results.values()):
        sys.exit(1)
    if not_started or any(status == "stopped" for _, status in progress.results.values()):
        sys.exit(EXIT_REQUEUE)


def summarize(runs, already, elsewhere, results, not_started):
    done = [n for n, (_, s) in results.items() if s == "done"]
    resumed = [n for n, (how, s) in results.items() if s == "done" and how == "resume"]
    rerun = [n for n, (how, s) in results.items() if s == "done" and how == "rerun"]
    failed = [n for n, (_, s) in results.items() if s == "failed"]
    stopped = [n for n, (_, s) in results.items() if s == "stopped"]
    print(f"sweep: {len(runs)} runs: {len(done)} done ({len(resumed)} resumed, {len(rerun)} rerun after a failure), "
          f"{len(already)} already done, {len(failed)} failed, {len(stopped) + len(not_started)} stopped or not "
          f"started, {len(elsewhere)} queued or running elsewhere")
    for name in failed:
        print(f"failed: {name}, the end of {LOGS / (name + '.log')}:")
        for line in log_tail(LOGS / f"{name}.log"):
            print(f"    {line}")
    if stopped or not_started:
        print("rerun the same command to resume the stopped runs and start the others")


if __name__ == "__main__":
    main()
