"""Every attempt of a run, in runs/sweep/NAME.attempts.jsonl: one JSON line per event (begin, end, reset),
appended, never rewritten; what an attempt's exit means; and the streak of failures that makes the sweep leave a
run alone. An attempt is known by its id, never by its times: hosts' clocks differ."""
import json
import re
import socket
import time
import uuid
from pathlib import Path

from aeq_utils.errors import EXIT_DISK_FULL, EXIT_DIVERGED, EXIT_INTERRUPTED, EXIT_REQUEUE, EXIT_SIGTERM

RUNS = Path("runs")  # the scripts write runs/{run_name} under the current directory
LOGS = RUNS / "sweep"  # the sweep's files: NAME.log, NAME.attempts.jsonl, NAME.job, NAME.lock, submitit/
MAX_FAILURES = 3  # attempts in a row that fail without progress before the sweep leaves a run alone
# What an attempt's exit means. COUNTED ones without progress make a run's streak of failures; NEUTRAL ones
# neither count nor break it; anything else (done, progress, a reset by --rerun-*) ends the streak.
COUNTED = ("crashed", "refused", "killed", "terminated", "lost")
NEUTRAL = ("disk full", "interrupted", "stopped")
DIVERGED_LINE = re.compile(r"training diverged by step (\d+)")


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
            history.append({**open_.pop(event["attempt"], {"start_step": 0}), **event})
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
    append(name, event="end", attempt=attempt, kind=kind, exit=exit_code, end_step=end_step or 0, message=message)


def close_lost(name, attempts, end_step, why="ended without a report (its job or sweep was killed)"):
    for attempt in attempts:
        end(name, attempt, "lost", None, end_step, why)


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


def classify(exit_code, message, finished):
    """What an attempt's exit code and last line of output mean (the scripts before and after their exit codes
    were split: a divergence or a full disk also showed as exit 1 with its message)."""
    if exit_code == 0:
        return "done" if finished else "crashed"
    if exit_code == EXIT_REQUEUE:
        return "stopped"
    if exit_code == EXIT_INTERRUPTED:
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
    return message if kind == "killed" else f"{kind} (exit {entry.get('exit')})" + f": {message}" * bool(message)
