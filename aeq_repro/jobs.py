"""The job that runs one script command (submitit can checkpoint and requeue it) and returns its Attempt, and the
local and Slurm executors."""
import os
import shlex
import signal
import socket
import subprocess
import time
import uuid
from dataclasses import replace
from pathlib import Path

import submitit
from submitit.core.job_environment import JobEnvironment

from aeq_repro import ledger
from aeq_repro.grid import ROOT
from aeq_repro.ledger import TO_RUN, Attempt, Outcome, State
from aeq_repro.live import HEARTBEAT_S, last_line
from aeq_repro.plan import plan_run
from aeq_repro.sweep_files import SUBMITIT, SweepFiles
from aeq_utils.errors import EXIT_BUSY, UsageError
from aeq_utils.folder_lock import LOCK_FD
from aeq_utils.run_folder import RUNS, RunFolder

STOP_TIMEOUT_S = 90  # how long a stopped script may take to write its checkpoint
REQUEUE_WAIT_S = 90  # after Slurm's SIGTERM stopped the script: the wait for submitit's requeue signal


class RunJob(submitit.helpers.Checkpointable):
    """Runs a script command in `cwd`, its output appended to `log`, holding the run folder's lock (RunFolder.hold)
    from before any rename until the script has ended, and handing it to the script. The run's state is planned
    again when the job starts (plan_run(), as the sweep's planner does), so a job that Slurm requeues resumes from
    the last checkpoint."""

    def __init__(self, run, command, cwd, log, env, planned, move_aside=None, job=None):
        self.run, self.name, self.command, self.cwd, self.log = run, run.name, list(command), str(cwd), str(log)
        self.env, self.folder = dict(env), RunFolder(RUNS / run.name)  # relative: in cwd, where the job runs
        self.planned, self.move_aside = planned, move_aside  # move_aside: on the first start only
        self.job = job or uuid.uuid4().hex[:12]  # the attempt record's name for this job, requeued or not
        self._proc = None

    def __call__(self):
        os.chdir(self.cwd)
        try:
            lock = self.folder.hold()
        except UsageError as e:
            if e.exit_code != EXIT_BUSY:
                raise
            step = self.folder.checkpoint_step()
            return ledger.end(self.name, ledger.begin(self.name, None, step, self.job), Outcome.BUSY, EXIT_BUSY,
                              step, str(e))
        with lock:
            return self.attempt(lock)

    def start_over(self):
        """--rerun-mismatched / --rerun-failed, on the job's first start: the folder aside, the record reset."""
        if self.move_aside is not None:
            if self.folder.path.exists():
                os.rename(self.folder.path, self.folder.aside(self.move_aside))
            ledger.reset(self.name, f"--rerun-{self.move_aside}")
            self.move_aside = None

    def attempt(self, lock):
        self.start_over()
        plan = plan_run(self.run, self.planned, self.command)
        if plan.state is State.DONE:
            return Attempt(Outcome.DONE, plan.state, exit=0, message=plan.note, final=self.folder.final())
        if plan.state not in TO_RUN:  # it changed since the sweep planned it: mismatched, say
            return Attempt(Outcome.REFUSED, plan.state, message=f"found {plan.state} when its job started: {plan.note}")
        if plan.state is State.RERUN:
            os.rename(self.folder.path, self.folder.aside("failed"))  # keep what the failed attempt wrote
        if SweepFiles(self.name).stop_request.exists():  # the sweep was stopped before this job started its script
            return Attempt(Outcome.STOPPED, plan.state, message="stopped before its script started")
        begun = ledger.begin(self.name, plan.state, self.folder.checkpoint_step(), self.job)
        rc, message, stopped = self.run_script(plan.command, plan.state, lock)
        outcome = ledger.outcome(rc, message, self.folder.finished(self.planned.total_timesteps), stopped)
        ended = ledger.end(self.name, begun, outcome, rc, self.folder.checkpoint_step(), message)
        if outcome in (Outcome.STOPPED, Outcome.INTERRUPTED) and os.environ.get("SUBMITIT_EXECUTOR") == "slurm":
            time.sleep(REQUEUE_WAIT_S)  # stopped by Slurm's SIGTERM: submitit's requeue signal may follow
        return replace(ended, final=self.folder.final()) if outcome is Outcome.DONE else ended

    def run_script(self, command, how, lock):
        """(exit code, the last line of its output, whether the sweep asked it to stop)."""
        usr_sig = getattr(signal, "SIG" + JobEnvironment.USR_SIG)  # submitit's timeout and preemption signal
        stop_file, alive = SweepFiles(self.name).stop_request, SweepFiles(self.name).heartbeat
        with open(self.log, "a") as log:
            log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} on {socket.gethostname()}, {how}, "
                      f"OMP_NUM_THREADS={self.env.get('OMP_NUM_THREADS')}: {shlex.join(command)}\n")
            log.flush()
            start = log.tell()
            # the script ignores submitit's signal (its default action would kill it without a checkpoint):
            # checkpoint() below stops it with SIGTERM instead. A None in self.env unsets the variable (the local
            # executor hides the GPUs otherwise); the script takes over the folder's lock by LOCK_FD.
            env = {k: v for k, v in {**os.environ, **self.env, "PYTHONUNBUFFERED": "1",
                                     LOCK_FD: str(lock.fileno())}.items() if v is not None}
            self._proc = subprocess.Popen(command, cwd=self.cwd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                          pass_fds=(lock.fileno(),),
                                          preexec_fn=lambda: signal.signal(usr_sig, signal.SIG_IGN))
            stopped, beat = False, 0.0
            try:
                # poll rather than wait(): submitit's signal handler (checkpoint) must be able to reap the child
                while (rc := self._proc.poll()) is None:
                    if not stopped and stop_file.exists():  # the local sweep's Ctrl-C (stop_local)
                        stopped = True
                        self._proc.send_signal(signal.SIGTERM)
                    if time.monotonic() - beat >= HEARTBEAT_S:
                        alive.touch()
                        beat = time.monotonic()
                    time.sleep(0.5)
                stopped = stopped or stop_file.exists()
            finally:
                alive.unlink(missing_ok=True)
            log.write(f"=== exit {rc}\n")
        with open(self.log, errors="replace") as f:
            f.seek(start)
            message = last_line(f.read().rsplit("=== exit", 1)[0])
        if rc < 0:
            message = f"killed by {signal.Signals(-rc).name}" if -rc in signal.valid_signals() else f"killed ({rc})"
        return rc, message, stopped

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
        rc = None if proc is None else proc.returncode
        with open(self.log, "a") as log:
            log.write(f"=== exit {rc}, requeued by submitit\n")
        _, open_ = ledger.read(self.name)
        for begun in (a for a in open_.values() if a.job == self.job):
            ledger.end(self.name, begun, Outcome.STOPPED, rc, self.folder.checkpoint_step(), "requeued by submitit")
        return submitit.helpers.DelayedSubmission(RunJob(self.run, self.command, self.cwd, self.log, self.env,
                                                         self.planned, None, self.job))

    def __getstate__(self):
        return {**self.__dict__, "_proc": None}  # a live Popen does not pickle


def ended(job, run_job):
    """The Attempt of a finished submitit job: what it returned, or, when the job itself died, its attempt's
    record (found by the job's id; closed as lost if it never ended)."""
    if job.exception() is None:
        return job.result()
    history, open_ = ledger.read(run_job.name)
    history += ledger.close_lost(run_job.name, [a for a in open_.values() if a.job == run_job.job],
                                 run_job.folder.checkpoint_step(), "its job died without a report")
    recorded = next((a for a in reversed(history) if a.job == run_job.job), None)
    if recorded is None:
        return Attempt(Outcome.CRASHED, None, message=last_line(str(job.exception())))
    # the how of its plan, not the record's: as a job that returned its Attempt; it died after its report if done
    return replace(recorded, how=None, final=run_job.folder.final() if recorded.outcome is Outcome.DONE else None)


def stop_local(names):
    """Asks each run's job to stop its script (SIGTERM: a checkpoint, then exit 75), or not to start it."""
    for name in names:
        SweepFiles(name).stop_request.touch()


def make_job(plan, checkpoint_frequency, extra, env):
    files = SweepFiles(plan.run.name)
    files.stop_request.unlink(missing_ok=True)  # a stop asked of an earlier sweep's job
    return RunJob(plan.run, plan.run.command(checkpoint_frequency, extra), Path.cwd(), files.log, env, plan.planned,
                  plan.move_aside)


def display(command):
    """A command as a user would type it (python, the script's path from here)."""
    script = Path(command[1])
    shown = script.relative_to(Path.cwd()) if script.is_relative_to(Path.cwd()) else script
    return shlex.join(["python", str(shown), *command[2:]])


def job_env(options):
    if options.executor == "local":
        threads = max(1, len(os.sched_getaffinity(0)) // options.jobs)  # the cores, split between the runs
        return {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
                "CUDA_VISIBLE_DEVICES": os.environ.get("CUDA_VISIBLE_DEVICES")}
    threads = str(options.slurm.cpus_per_task)
    return {"OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}


def make_executor(options):
    # the job processes unpickle RunJob and the scripts' Args: they import aeq_repro and the scripts from ROOT
    path = os.environ.get("PYTHONPATH", "")
    if str(ROOT) not in path.split(os.pathsep):
        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), path) if p)
    if options.executor == "local":
        executor = submitit.AutoExecutor(folder=SUBMITIT, cluster="local")
        executor.update_parameters(timeout_min=10**7)  # no time limit on this machine
        return executor
    s = options.slurm
    try:
        executor = submitit.AutoExecutor(folder=SUBMITIT, cluster="slurm", slurm_max_num_timeout=s.max_num_timeout)
    except RuntimeError as e:  # no srun on PATH
        raise UsageError(f"--executor slurm: {e}") from None
    optional = {"slurm_partition": s.partition, "gpus_per_node": s.gpus_per_node,
                "slurm_array_parallelism": s.array_parallelism}
    executor.update_parameters(
        name="aeq-sweep", timeout_min=s.timeout_min, cpus_per_task=s.cpus_per_task, tasks_per_node=1,
        slurm_signal_delay_s=s.signal_delay_s, slurm_additional_parameters={"requeue": True},
        slurm_setup=[f"export PYTHONPATH={shlex.quote(str(ROOT))}${{PYTHONPATH:+:$PYTHONPATH}}"],
        **{key: value for key, value in optional.items() if value})
    return executor
