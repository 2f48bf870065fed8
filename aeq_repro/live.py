"""What runs where: the per-run lock a sweep holds from planning a run until it has run (so that two sweeps never
start one run), the markers and heartbeats of the jobs of earlier sweeps, sacct, and the runs' [status] lines."""
import contextlib
import json
import os
import socket
import subprocess
import time
from pathlib import Path

from submitit.slurm.slurm import SlurmInfoWatcher

from aeq_repro.sweep_files import CLOCK_PROBE, SweepFiles
from aeq_utils.console import parse_status_lines
from aeq_utils.errors import UsageError
from aeq_utils.folder_lock import open_lock, try_lock

HEARTBEAT_S, STALE_S = 30, 300  # a running job touches NAME.alive this often; older than STALE_S: dead
# sacct states of a job that will still run (PREEMPTED is final: a requeued job shows REQUEUED, then PENDING)
LIVE_SLURM_STATES = {"PENDING", "RUNNING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED", "CONFIGURING", "COMPLETING",
                     "SUSPENDED", "RESIZING", "SIGNALING", "STAGE_OUT"}


class Locks:
    """The runs this sweep may start: an exclusive flock on runs/sweep/NAME.lock each (fcntl: released when the
    process ends, however it ends; NFS carries it between hosts)."""

    def __init__(self):
        self.held = {}

    def take(self, names, dry_run=False):
        """Locks each run it can; returns the names another sweep holds. A dry run only looks."""
        elsewhere = set()
        for name in names:
            path = SweepFiles(name).planning_lock
            if dry_run and not path.exists():
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            self.held[name] = open_lock(path, "a")  # in held before locking: release() closes it however this ends
            if not try_lock(self.held[name], path):
                self.release([name])
                elsewhere.add(name)
        if dry_run:
            self.release()
        return elsewhere

    def release(self, names=None):
        for name in list(self.held if names is None else names):
            if name in self.held:
                self.held.pop(name).close()


def write_marker(name, executor, job_id):
    SweepFiles(name).marker.write_text(json.dumps({"executor": executor, "job_id": job_id,
                                                   "host": socket.gethostname()}))


def live_jobs(names, locked_elsewhere=(), dry_run=False):
    """{name: description} of the runs another sweep holds, or whose last job still runs: a local job's
    controller by its pid on this host, by its heartbeat on another; a Slurm job by sacct."""
    live = {n: "planned or run by another sweep (it holds runs/sweep/NAME.lock)" for n in locked_elsewhere}
    markers = {}
    for name in set(names) - set(live):
        with contextlib.suppress(FileNotFoundError, ValueError):
            markers[name] = json.loads(SweepFiles(name).marker.read_text())
    slurm = {m["job_id"] for m in markers.values() if m["executor"] == "slurm"}
    states = slurm_states(sorted(slurm)) if slurm else {}
    for name, m in markers.items():
        if m["executor"] == "slurm":
            if states.get(m["job_id"], "").split(" ")[0] in LIVE_SLURM_STATES:
                live[name] = f"{states[m['job_id']].lower()} on Slurm (job {m['job_id']})"
        elif m["host"] == socket.gethostname():
            if submitit_alive(int(m["job_id"])):
                live[name] = f"in another sweep on this machine (pid {m['job_id']})"
        elif (age := heartbeat_age(name, dry_run)) is not None and age < STALE_S:
            live[name] = f"in a sweep on {m['host']} (pid {m['job_id']}, its heartbeat {age:.0f} s ago)"
    return {n: f"{d}: {run_status(n) or 'no [status] line in its log yet'}" for n, d in live.items()}


def heartbeat_age(name, dry_run=False):
    """Seconds since the job's last heartbeat by the filesystem's clock, the one that stamped it (a dry run, which
    writes nothing, by this host's); None without."""
    try:
        beat = SweepFiles(name).heartbeat.stat().st_mtime
    except FileNotFoundError:
        return None
    if dry_run:
        return time.time() - beat
    CLOCK_PROBE.touch()
    return CLOCK_PROBE.stat().st_mtime - beat


def submitit_alive(pid):
    """Whether pid is a live submitit process (a local job's controller), not a later process given its pid."""
    try:
        return b"submitit" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # no such process (where there is no /proc, as on macOS, every pid reads so)
        return False


def slurm_states(job_ids):
    """{job_id: sacct State} for array tasks like 1234_5. When sacct does not answer the sweep cannot tell which
    earlier jobs still run, and refuses to guess: a live run submitted again would have two jobs in one folder."""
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


def last_line(text):
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else ""


def log_tail(path, lines=15):
    try:
        with open(path, errors="replace") as f:
            return f.read().splitlines()[-lines:]
    except FileNotFoundError:
        return ["(no log)"]


def run_status(name, now=None):
    """The last [status] line the script wrote to runs/sweep/NAME.log, its fields joined by commas (with the line's
    age when it is over a minute), or None."""
    path = SweepFiles(name).log
    try:
        with open(path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 65536))  # the end only: a log may be large
            fields = parse_status_lines(f.read().decode(errors="replace"))
        age = (now or time.time()) - path.stat().st_mtime
    except OSError:
        return None
    if fields is None:
        return None
    minutes = int(age // 60)
    ago = (f" ({minutes} min ago)" if minutes < 120 else f" ({minutes // 60} h ago)") if age >= 60 else ""
    return ", ".join(fields) + ago
