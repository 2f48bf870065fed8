"""scripts/sweep.py's command line (tyro, Slurm's settings nested as Hydra's submitit launcher has them), the
planning and following of one call, and its exit code."""
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass, field, fields
from typing import Literal

from tqdm import tqdm

from aeq_repro import jobs, ledger, live
from aeq_repro.grid import VARIANTS, expand
from aeq_repro.ledger import LOGS
from aeq_repro.plan import TO_RUN, State, plan_run, planned_args
from aeq_utils.cli import flag, parse_flags
from aeq_utils.errors import EXIT_DISK_FULL, EXIT_REQUEUE, UsageError


@dataclass
class Slurm:
    partition: str | None = None  # the partition
    timeout_min: int = 1440  # each job's time limit in minutes; a run that reaches it is requeued and resumes
    cpus_per_task: int = 1  # cores (and torch threads) per run
    gpus_per_node: int = 0  # GPUs per run
    array_parallelism: int | None = None  # at most this many runs of the array at once
    signal_delay_s: int = 120  # submitit signals a job this long before its limit (> the 90 s a checkpoint takes)
    max_num_timeout: int = 20  # time-limit requeues per run: a 2M-step run may need several


@dataclass
class Sweep:
    """Runs a grid of training runs (env ids x seeds x the paper's rows), locally or as a Slurm job array.

    Each run (runs/{env_id}__{row}__{seed}) gets a state from its folder against the plan, and the same command
    again does what it says (--dry-run prints them; docs/reproducing.md explains them). The budget and the
    scripts' other flags go after --, to every run: `python scripts/sweep.py --table 1 -- --total-timesteps 100000`.
    A flag a script lacks, a value its check_args refuses or a flag of a run's identity stops the sweep first.

    Exit status: 0 nothing left that this command can do; 1 a run failed or diverged, or bad input; 2 a bad flag
    after --; 74 a full disk stopped it; 75 runs stopped, not started or still on Slurm (rerun the command)."""
    table: str | None = None  # the paper's table: 1, 2 or 3
    fig: str | None = None  # the paper's figure: 8 (beta_b and beta_s on HalfCheetah)
    script: str | None = None  # aeq_td3.py or aeq_sac.py, with --variants and --env-ids
    env_ids: tuple[str, ...] = ()  # environments (with --table/--fig: instead of the paper's)
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)  # seeds
    variants: tuple[str, ...] = ()  # the paper's row names (with --table/--fig: a subset of its rows)
    checkpoint_frequency: int = 50_000  # each run writes its checkpoint every this many steps
    dry_run: bool = False  # print each run's state, why, and its command; run nothing
    rerun_mismatched: bool = False  # move mismatched runs aside (runs/NAME.mismatched-N) and run them again
    rerun_failed: bool = False  # move diverged and given-up runs aside (runs/NAME.failed-N), run them from step 0
    executor: Literal["local", "slurm"] = "local"
    jobs: int = 1  # local: runs at once; each gets cores / jobs threads
    status_every: float = 300.0  # print every running run's step, total and ETA this often, in seconds (0: never)
    no_wait: bool = False  # slurm: submit and return (exit 75) without following the runs
    slurm: Slurm = field(default_factory=Slurm)


Sweep.__doc__ += "\n\n    Rows (--variants): " + ", ".join(VARIANTS) + "."


def check(o):
    for name, value in (("jobs", o.jobs), ("checkpoint-frequency", o.checkpoint_frequency),
                        ("slurm.cpus-per-task", o.slurm.cpus_per_task), ("slurm.timeout-min", o.slurm.timeout_min),
                        ("slurm.array-parallelism", o.slurm.array_parallelism or 1)):
        if value <= 0:
            raise UsageError(f"--{name} must be positive, got {value}")
    if o.slurm.gpus_per_node < 0 or o.status_every < 0:
        raise UsageError("--slurm.gpus-per-node and --status-every must not be negative")
    if o.executor == "local":
        used = [f"--slurm.{flag(f.name)[2:]}" for f in fields(Slurm) if getattr(o.slurm, f.name) != f.default]
        if used or o.no_wait:
            raise UsageError(f"{(used or ['--no-wait'])[0]} is for --executor slurm")


class Progress:
    """One line per finished run, the running runs' [status] every status_every seconds, a bar on a terminal."""

    def __init__(self, total, status_every=0.0):
        self.bar = tqdm(total=total, unit="run", disable=not sys.stdout.isatty(), dynamic_ncols=True)
        self.results = {}  # name: (how it started, done / stopped / failed / diverged / disk full, details)
        self.status_every, self.last_status = status_every, time.time()

    def finished(self, name, how, status, details):
        if how != State.RERUN:  # how the last attempt started: a requeued run resumed
            how = {"resume": State.RESUME, "extend": State.EXTEND}.get(details.get("state"), how)
        if status == "failed" and details.get("kind") in ("diverged", "disk full"):
            status = details["kind"]
        self.results[name] = (how, status, details)
        said, log = ledger.describe(details) if status not in ("done", "stopped") else "", LOGS / f"{name}.log"
        self.bar.write(
            f"done     {name}  final score {details['final_score']:.1f}  wall {details['wall_time_s']:.0f} s"
            + {State.RESUME: "  (resumed)", State.EXTEND: "  (extended)", State.RERUN: "  (rerun)"}.get(how, "")
            if status == "done" else f"stopped  {name}  (rerun the sweep to resume it)" if status == "stopped" else
            f"diverged {name}  {said}: later sweeps leave it alone (--rerun-failed)  (log: {log})"
            if status == "diverged" else f"failed   {name}  {said}  (log: {log})")
        self.bar.update(1)

    def status(self, names, force=False):
        """Every running run's step, total and ETA, from the last [status] line of its log."""
        if names and (force or self.status_every and time.time() - self.last_status >= self.status_every):
            self.last_status = time.time()
            for name in names:
                self.bar.write(f"status   {name}  {live.run_status(name) or 'no [status] line in its log yet'}")


def follow(running, progress, locks, until_one=False):
    """Reports the finished ones of running = {name: (plan, submitit job, RunJob)} until none is left (or, with
    until_one, after one round); returns the names reported."""
    reported = []
    while running:
        for name in [n for n, (_, job, _) in running.items() if job.done()]:
            plan, job, run_job = running.pop(name)
            locks.release([name])
            progress.finished(name, plan.state, *jobs.outcome(job, run_job))
            reported.append(name)
        progress.status(list(running))
        if until_one:
            break
        time.sleep(0.5)
    return reported


def execute_local(o, todo, extra, progress, locks):
    """Runs todo, --jobs at a time; returns (the names not started, the disk-full message or None)."""
    executor, env = jobs.make_executor(o), jobs.job_env(o)
    pending, running, disk_full = list(todo), {}, None
    try:
        while pending and disk_full is None or running:
            while pending and len(running) < o.jobs and disk_full is None:
                plan = pending.pop(0)
                run_job = jobs.make_job(plan, o.checkpoint_frequency, extra, env)
                # the job's processes ignore Ctrl-C (they inherit SIG_IGN): the sweep stops them, with a checkpoint
                previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
                try:
                    running[plan.run.name] = (plan, executor.submit(run_job), run_job)
                finally:
                    signal.signal(signal.SIGINT, previous)
                live.write_marker(plan.run.name, "local", running[plan.run.name][1].job_id)
            for name in follow(running, progress, locks, until_one=True):
                _, status, details = progress.results[name]
                if status == "disk full" and disk_full is None:
                    disk_full = details.get("message") or "no space left on device"
                    if pending:
                        progress.bar.write(f"disk full ({disk_full}): not starting the {len(pending)} remaining "
                                           "runs; free some space and rerun this command")
            time.sleep(0.5)
    except KeyboardInterrupt:
        progress.bar.write(f"interrupted: stopping {len(running)} running runs with a checkpoint "
                           f"({len(pending)} not started)")
        jobs.stop_local(running)
        follow(running, progress, locks)
    return [p.run.name for p in pending], disk_full


def execute_slurm(o, todo, extra, progress, locks):
    """Submits todo as one job array and follows it; returns (the names still queued or running, None)."""
    executor, env, running = jobs.make_executor(o), jobs.job_env(o), {}
    with executor.batch():  # one job array; the job ids exist once the batch is submitted
        run_jobs = [jobs.make_job(plan, o.checkpoint_frequency, extra, env) for plan in todo]
        submitted = [executor.submit(rj) for rj in run_jobs]
    for plan, job, run_job in zip(todo, submitted, run_jobs):
        live.write_marker(plan.run.name, "slurm", job.job_id)
        running[plan.run.name] = (plan, job, run_job)
    array = submitted[0].job_id.split("_")[0]
    progress.bar.write(f"submitted Slurm job array {array} ({len(submitted)} runs); submitit's files in "
                       f"{LOGS / 'submitit'}")
    try:
        if not o.no_wait:
            follow(running, progress, locks)
    except KeyboardInterrupt:
        progress.bar.write(f"stopped following: the array {array} keeps running; rerun this command to follow it")
    return list(running), None


def interrupt(signum, frame):
    raise KeyboardInterrupt


def prepare(argv, locks):
    """(the options, the flags after --, each run's Plan, the paper's rows not run); UsageError on bad input."""
    k = argv.index("--") if "--" in argv else len(argv)
    o, extra = parse_flags(Sweep, argv[:k]), argv[k + 1:]
    check(o)
    runs, not_run = expand(o.table, o.fig, o.script, o.env_ids, o.variants, o.seeds)
    planned = planned_args(runs, o.checkpoint_frequency, extra, {flag(f.name) for f in fields(Sweep)})
    names = [r.name for r in runs]
    running = live.live_jobs(names, locks.take(names, o.dry_run))
    return o, extra, [plan_run(r, planned[r.name], r.command(o.checkpoint_frequency, extra), running.get(r.name),
                               o.rerun_mismatched, o.rerun_failed, o.dry_run) for r in runs], not_run


def main(argv=None):
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    locks = live.Locks()
    try:
        try:
            o, extra, plans, not_run = prepare(argv, locks)
        except UsageError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(e.exit_code)
        return run_plans(o, plans, not_run, extra, locks)
    finally:
        locks.release()


def run_plans(o, plans, not_run, extra, locks):
    if not_run:
        print(f"# not run: {not_run}")
    todo, states = [p for p in plans if p.state in TO_RUN], Counter(p.state for p in plans)
    locks.release([p.run.name for p in plans if p not in todo])
    if o.dry_run:
        for p in plans:
            print(f"# {p.state}: {p.run.name}" + (f": {p.note}" if p.note else ""))
            if p in todo:
                print(jobs.display(p.command))
        print(f"# {len(plans)} runs: " + ", ".join(f"{states[s]} {s.value}" for s in State)
              + (f" (a Slurm array of {len(todo)})" if o.executor == "slurm" and todo else ""))
        return
    for p in plans:
        if p.state not in (*TO_RUN, State.DONE):
            print(f"left alone: {p.run.name} ({p.state}: {p.note})")
    LOGS.mkdir(parents=True, exist_ok=True)
    progress = Progress(len(todo), o.status_every)
    # a SIGTERM to the sweep (a batch system, `timeout`) stops it as Ctrl-C does: runs keep their checkpoints
    previous = signal.signal(signal.SIGTERM, interrupt)
    outstanding, disk_full = [], None
    try:
        if todo:
            execute = execute_local if o.executor == "local" else execute_slurm
            outstanding, disk_full = execute(o, todo, extra, progress, locks)
    except UsageError as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt:  # a second Ctrl-C while the runs write their checkpoints
        sys.exit("interrupted again: the stopped runs finish writing their checkpoints on their own")
    finally:
        progress.bar.close()
        signal.signal(signal.SIGTERM, previous)
    ended = Counter(status for _, status, _ in progress.results.values())
    summarize(len(plans), states, progress.results, ended, outstanding, o.executor == "slurm")
    if disk_full is not None:
        print(f"disk full: {disk_full}; free some space and rerun the same command")
    elif outstanding or ended["stopped"]:
        print("rerun the same command to resume the stopped runs, start the others, or follow those on Slurm")
    if ended["failed"] or ended["diverged"]:
        sys.exit(1)
    if disk_full is not None:
        sys.exit(EXIT_DISK_FULL)
    if outstanding or ended["stopped"]:
        sys.exit(EXIT_REQUEUE)


def summarize(total, states, results, ended, outstanding, slurm):
    """One line that counts every run by its state, then the end of each failed run's log."""
    how = Counter(h for h, status, _ in results.values() if status == "done")
    waiting = (f"{ended['stopped'] + len(outstanding) * (not slurm)} stopped or not started"  # local: not started
               + f", {len(outstanding)} still on Slurm" * slurm)
    print(f"sweep: {total} runs: {ended['done']} done now ({how[State.EXTEND]} extended, {how[State.RESUME]} resumed, "
          f"{how[State.RERUN]} rerun), {states[State.DONE]} already done, {ended['failed']} failed, "
          f"{ended['diverged']} diverged, {ended['disk full']} out of disk space, {waiting}; left alone: "
          f"{states[State.MISMATCHED]} mismatched, {states[State.DIVERGED]} diverged before, {states[State.FAILED]} "
          f"{State.FAILED.value}, {states[State.RUNNING]} running elsewhere")
    for name, (_, status, details) in results.items():
        if status not in ("done", "stopped"):
            print(f"{status}: {name} ({ledger.describe(details)}), the end of {LOGS / (name + '.log')}:")
            for line in live.log_tail(LOGS / f"{name}.log"):
                print(f"    {line}")
