"""One sweep call's runs after planning: run locally (--jobs at a time) or submitted as a Slurm job array,
followed with a line per run as its job ends and the running runs' [status], then the summary and the exit code.
Each job's Attempt (jobs.py) carries its outcome here as data."""
import signal
import sys
import time
from collections import Counter

from tqdm import tqdm

from aeq_repro import estimate, jobs, live
from aeq_repro.ledger import FAILED, RERUN_LATER, TO_RUN, Outcome, State
from aeq_repro.sweep_files import FOLDER, SUBMITIT, SweepFiles
from aeq_utils.console import warn
from aeq_utils.errors import EXIT_DISK_FULL, EXIT_ERROR, EXIT_REQUEUE


class Progress:
    """One line per finished run, the running runs' [status] every status_every seconds, a bar on a terminal."""

    def __init__(self, total, status_every=0.0):
        self.bar = tqdm(total=total, unit="run", disable=not sys.stdout.isatty(), dynamic_ncols=True)
        self.results = {}  # name: (how it started, its Attempt)
        self.status_every, self.last_status_time = status_every, time.time()

    def report(self, name, planned, attempt):
        """One run's ended job, in a line; planned: its state when the sweep planned it (a requeued job's own
        plan says how it went on)."""
        how = planned if planned is State.RERUN or attempt.how is None else attempt.how
        self.results[name] = (how, attempt)
        outcome, log = attempt.outcome, SweepFiles(name).log
        if outcome is Outcome.DONE:
            again = {State.RESUME: "  (resumed)", State.EXTEND: "  (extended)", State.RERUN: "  (rerun)"}.get(how, "")
            line = (f"done     {name}  final score {attempt.final.final_score:.1f}  wall "
                    f"{attempt.final.wall_time_s:.0f} s{again}")
        elif outcome is Outcome.BUSY:
            line = f"busy     {name}  not run: {attempt.message}; rerun the sweep once it has ended"
        elif outcome in RERUN_LATER:
            line = f"stopped  {name}  (rerun the sweep to resume it)"
        elif outcome is Outcome.DIVERGED:
            line = f"diverged {name}  {attempt.describe()}: later sweeps leave it alone (--rerun-failed)  (log: {log})"
        else:
            line = f"{outcome.value:<8} {name}  {attempt.describe()}  (log: {log})"
        self.bar.write(line)
        self.bar.update(1)

    def status(self, names):
        """Every status_every seconds, every running run's step, total and ETA, from the last [status] line of its
        log."""
        if names and self.status_every and time.time() - self.last_status_time >= self.status_every:
            self.last_status_time = time.time()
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
            progress.report(name, plan.state, jobs.ended(job, run_job))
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
                attempt = progress.results[name][1]
                if attempt.outcome is Outcome.DISK_FULL and disk_full is None:
                    disk_full = attempt.message or "no space left on device"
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
                       f"{SUBMITIT}")
    try:
        if o.wait:
            follow(running, progress, locks)
    except KeyboardInterrupt:
        progress.bar.write(f"stopped following: the array {array} keeps running; rerun this command to follow it")
    return list(running), None


def run_plans(o, plans, not_run, extra, locks):
    if not_run:
        print(f"# not run: {not_run}")
    todo, states = [p for p in plans if p.state in TO_RUN], Counter(p.state for p in plans)
    locks.release([p.run.name for p in plans if p not in todo])
    if o.dry_run:
        threads = int(jobs.job_env(o)["OMP_NUM_THREADS"])
        expected = estimate.estimate(plans, threads)
        for p in plans:
            print(f"# {p.state}: {p.run.name}" + (f": {p.note}" if p.note else ""))
            if p in todo:
                print(jobs.display(p.command))
                print(f"#   expected {estimate.seconds(expected[p.run.name][0])} ({expected[p.run.name][1]})")
        print(f"# {len(plans)} runs: " + ", ".join(f"{states[s]} {s.value}" for s in State)
              + (f" (a Slurm array of {len(todo)})" if o.executor == "slurm" and todo else ""))
        if todo:
            slots = o.jobs if o.executor == "local" else o.slurm.array_parallelism or len(todo)
            at_once = f"--jobs {o.jobs}" if o.executor == "local" else f"{slots} at a time"
            wall = estimate.makespan([t for t, _ in expected.values()], slots)
            print(f"# expected wall time {estimate.seconds(wall)} with {at_once}: each configuration's steps measured "
                  f"here for about a second, with {threads} torch thread{'s' if threads != 1 else ''} as each run "
                  "gets, on the CPU; evaluations and bias measurements not counted")
        for line in estimate.warnings(plans, o.checkpoint_frequency):
            warn(line)
        return
    for p in plans:
        if p.state not in (*TO_RUN, State.DONE):
            print(f"left alone: {p.run.name} ({p.state}: {p.note})")
    FOLDER.mkdir(parents=True, exist_ok=True)
    progress = Progress(len(todo), o.status_every)
    # a SIGTERM to the sweep (a batch system, `timeout`) stops it as Ctrl-C does: runs keep their checkpoints
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    outstanding, disk_full = [], None
    try:
        if todo:
            execute = execute_local if o.executor == "local" else execute_slurm
            outstanding, disk_full = execute(o, todo, extra, progress, locks)
    except KeyboardInterrupt:  # a second Ctrl-C while the runs write their checkpoints
        sys.exit("interrupted again: the stopped runs finish writing their checkpoints on their own")
    finally:
        progress.bar.close()
        signal.signal(signal.SIGTERM, previous)
    ended = Counter(attempt.outcome for _, attempt in progress.results.values())
    summarize(len(plans), states, progress.results, ended, outstanding, o.executor == "slurm")
    later = outstanding or any(ended[o] for o in RERUN_LATER)
    if disk_full is not None:
        print(f"disk full: {disk_full}; free some space and rerun the same command")
    elif later:
        print("rerun the same command to resume the stopped runs, start the others, or follow those on Slurm")
    if any(ended[o] for o in FAILED):
        sys.exit(EXIT_ERROR)
    if disk_full is not None:
        sys.exit(EXIT_DISK_FULL)
    if later:
        sys.exit(EXIT_REQUEUE)


def summarize(total, states, results, ended, outstanding, slurm):
    """One line that counts every run by its state and outcome, then the end of each failed run's log."""
    how = Counter(h for h, attempt in results.values() if attempt.outcome is Outcome.DONE)
    not_started = 0 if slurm else len(outstanding)  # on Slurm they are queued or running, not unstarted
    waiting = (f"{ended[Outcome.STOPPED] + ended[Outcome.INTERRUPTED] + not_started} stopped or not started"
               + (f", {len(outstanding)} still on Slurm" if slurm else ""))
    failed = sum(n for o, n in ended.items() if o in FAILED - {Outcome.DIVERGED})
    print(f"sweep: {total} runs: {ended[Outcome.DONE]} done now ({how[State.EXTEND]} extended, {how[State.RESUME]} "
          f"resumed, {how[State.RERUN]} rerun), {states[State.DONE]} already done, {failed} failed, "
          f"{ended[Outcome.DIVERGED]} diverged, {ended[Outcome.DISK_FULL]} out of disk space, {ended[Outcome.BUSY]} "
          f"busy, {waiting}; left alone: {states[State.MISMATCHED]} mismatched, {states[State.DIVERGED]} diverged "
          f"before, {states[State.FAILED]} {State.FAILED.value}, {states[State.RUNNING]} running elsewhere")
    for name, (_, attempt) in results.items():
        if attempt.outcome not in (Outcome.DONE, *RERUN_LATER):
            print(f"{attempt.outcome.value}: {name} ({attempt.describe()}), the end of {SweepFiles(name).log}:")
            for line in live.log_tail(SweepFiles(name).log):
                print(f"    {line}")
