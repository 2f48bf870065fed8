"""Every attempt of a run, in runs/sweep/NAME.attempts.jsonl: one JSON line per event (begin, end, reset),
appended, never rewritten; what an attempt's exit means; and the streak of failures that makes the sweep leave a
run alone. An attempt is known by its id, never by its times: hosts' clocks differ."""
import enum
import json
import socket
import time
import uuid

from aeq_utils.errors import (EXIT_BUSY, EXIT_DISK_FULL, EXIT_DIVERGED, EXIT_INTERRUPTED, EXIT_REQUEUE,
                              EXIT_SIGTERM)
from aeq_utils.run_folder import RUNS, is_error_line

LOGS = RUNS / "sweep"  # the sweep's files: NAME.log, NAME.attempts.jsonl, NAME.job, NAME.lock, submitit/
MAX_FAILURES = 3  # attempts in a row that fail without progress before the sweep leaves a run alone


class Outcome(enum.Enum):
    """What became of an attempt: decided once, where its job ends (outcome()), then recorded and shown as is."""
    DONE = "done"
    STOPPED = "stopped"  # with a checkpoint (exit 75, a requeue): the next attempt resumes
    INTERRUPTED = "interrupted"  # Ctrl-C, or the sweep's stop before the script wrote a checkpoint
    BUSY = "busy"  # another process writes the run folder (exit 73): not run
    DISK_FULL = "disk full"
    DIVERGED = "diverged"
    TERMINATED = "terminated"  # SIGTERM without checkpoints
    KILLED = "killed"
    REFUSED = "refused"  # exit 1 with the script's error lines: bad input
    CRASHED = "crashed"
    LOST = "lost"  # began but never ended: its job or sweep was killed


# COUNTED outcomes without progress make a run's streak of failures; NEUTRAL ones neither count nor break it;
# any other (done, progress, a reset by --rerun-*) ends the streak
COUNTED = {Outcome.CRASHED, Outcome.REFUSED, Outcome.KILLED, Outcome.TERMINATED, Outcome.LOST}
NEUTRAL = {Outcome.DISK_FULL, Outcome.INTERRUPTED, Outcome.STOPPED, Outcome.BUSY}
FAILED = COUNTED | {Outcome.DIVERGED}  # what makes the sweep exit 1
BY_EXIT = {EXIT_REQUEUE: Outcome.STOPPED, EXIT_INTERRUPTED: Outcome.INTERRUPTED, EXIT_DIVERGED: Outcome.DIVERGED,
           EXIT_DISK_FULL: Outcome.DISK_FULL, EXIT_SIGTERM: Outcome.TERMINATED, EXIT_BUSY: Outcome.BUSY}


def outcome(exit_code, last_line, finished, stopped):
    """The outcome of a script that ended with exit_code, its output's last line, final.json at its budget or
    not, and whether the sweep had asked it to stop."""
    if exit_code == 0:
        return Outcome.DONE if finished else Outcome.CRASHED
    if stopped and (exit_code == EXIT_SIGTERM or exit_code is not None and exit_code < 0):
        return Outcome.INTERRUPTED  # the sweep stopped it before it could write a checkpoint
    if exit_code in BY_EXIT:
        return BY_EXIT[exit_code]
    if exit_code is not None and exit_code < 0:
        return Outcome.KILLED
    return Outcome.REFUSED if is_error_line(last_line) else Outcome.CRASHED


def path(name):
    return LOGS / f"{name}.attempts.jsonl"


def append(name, **event):
    LOGS.mkdir(parents=True, exist_ok=True)
    event["time"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())  # shown, never compared
    with open(path(name), "a") as f:  # one write of one line: appends of two processes never interleave
        f.write(json.dumps(event) + "\n")


def read(name):
    """(the ended attempts, oldest first; the open ones {id: begin event}). An attempt begun but never ended had
    its process killed with its job or sweep, or is still running."""
    history, open_ = [], {}
    try:
        lines = path(name).read_text().splitlines()
    except FileNotFoundError:
        lines = []
    for line in lines:
        try:
            event = json.loads(line)
        except ValueError:  # a line cut short by a kill
            continue
        if event.get("event") == "begin":
            open_[event["attempt"]] = event
        elif event.get("event") == "end":
            entry = {**open_.pop(event["attempt"], {"start_step": 0}), **event}
            history.append({**entry, "kind": Outcome(entry["kind"])})
        elif event.get("event") == "reset":
            history.append({"kind": "reset", **event})
            open_.clear()
    return history, open_


def begin(name, how, start_step, job):
    """Starts an attempt of the sweep's job `job`; returns its id."""
    attempt = uuid.uuid4().hex[:12]
    append(name, event="begin", attempt=attempt, job=job, how=how, start_step=start_step or 0,
           host=socket.gethostname())
    return attempt


def end(name, attempt, kind, exit_code, end_step, message):
    """kind: the attempt's Outcome."""
    append(name, event="end", attempt=attempt, kind=kind.value, exit=exit_code, end_step=end_step or 0,
           message=message)


def close_lost(name, attempts, end_step, why="ended without a report (its job or sweep was killed)"):
    for attempt in attempts:
        end(name, attempt, Outcome.LOST, None, end_step, why)


def reset(name, why):
    if path(name).exists():
        append(name, event="reset", message=why)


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


def describe(entry):
    """One line for an attempt's outcome: its kind, exit code and the last line its script printed."""
    kind, message = entry["kind"], entry.get("message") or ""
    if kind is Outcome.KILLED:
        return message
    return f"{kind.value} (exit {entry.get('exit')})" + f": {message}" * bool(message)
