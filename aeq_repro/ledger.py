"""Every attempt of a run, in its attempt record (runs/sweep/NAME.attempts.jsonl): one JSON line per event (begin,
end, reset), appended, never rewritten, and read back as Attempts; the one vocabulary of a run's states and an
attempt's outcomes, with their groups; and the streak of failures that makes the sweep leave a run alone. An
attempt is known by its id, never by its times: hosts' clocks differ."""
import enum
import json
import socket
import time
import uuid
from dataclasses import dataclass, replace

from aeq_repro.sweep_files import FOLDER, SweepFiles
from aeq_utils.console import ERROR
from aeq_utils.errors import (EXIT_BUSY, EXIT_DISK_FULL, EXIT_DIVERGED, EXIT_INTERRUPTED, EXIT_REQUEUE,
                              EXIT_SIGTERM)
from aeq_utils.run_folder import Final

MAX_FAILURES = 3  # attempts in a row that fail without progress before the sweep leaves a run alone
LOST = "ended without a report (its job or sweep was killed)"


class State(enum.Enum):
    """A run's state when the sweep plans it (or its job starts), as the counts name it."""
    DONE = "done"
    EXTEND = "to extend"
    RESUME = "to resume"
    NEW = "new"
    RERUN = "to rerun"
    MISMATCHED = "mismatched"
    DIVERGED = "diverged"
    FAILED = f"failed {MAX_FAILURES} times"
    RUNNING = "running elsewhere"

    def __str__(self):  # the name shown beside a run: done, extend, ..., failed 3 times, running
        return self.value.removeprefix("to ") if self is not State.RUNNING else "running"


TO_RUN = (State.EXTEND, State.RESUME, State.NEW, State.RERUN)
STATES_BY_NAME = {str(s): s for s in State}  # how the record stores an attempt's starting state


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
RERUN_LATER = (Outcome.STOPPED, Outcome.INTERRUPTED, Outcome.BUSY)  # the same command again goes on with them
BY_EXIT = {EXIT_REQUEUE: Outcome.STOPPED, EXIT_INTERRUPTED: Outcome.INTERRUPTED, EXIT_DIVERGED: Outcome.DIVERGED,
           EXIT_DISK_FULL: Outcome.DISK_FULL, EXIT_SIGTERM: Outcome.TERMINATED, EXIT_BUSY: Outcome.BUSY}


@dataclass(frozen=True)
class Attempt:
    """One start of a run's job: begun (outcome None) or ended, as the record stores it; the progress lines and
    the summary show it as it is."""
    outcome: Outcome | None
    how: State | None  # the run's state when the job started (None: it did not look)
    id: str = ""  # "": an attempt that never started its script, so none is recorded
    job: str | None = None  # the sweep's job that made it, requeued or not
    start_step: int = 0
    end_step: int = 0
    exit: int | None = None
    message: str = ""  # the script's last line of output, or why it did not run
    host: str | None = None
    final: Final | None = None  # a done run's final.json (read from its folder, not recorded)

    def describe(self):
        """One line for the outcome: its name, exit code and the last line its script printed."""
        if self.outcome is Outcome.KILLED:
            return self.message
        return f"{self.outcome.value} (exit {self.exit})" + (f": {self.message}" if self.message else "")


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
    return Outcome.REFUSED if last_line.startswith(ERROR) else Outcome.CRASHED


def append(name, **event):
    FOLDER.mkdir(parents=True, exist_ok=True)
    event["time"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())  # shown, never compared
    with open(SweepFiles(name).attempts, "a") as f:  # one write of one line: appends never interleave
        f.write(json.dumps(event) + "\n")


def read(name):
    """(the ended attempts since the last reset, oldest first; the open ones {id: Attempt}). An attempt begun but
    never ended had its process killed with its job or sweep, or is still running."""
    ended, open_ = [], {}
    try:
        lines = SweepFiles(name).attempts.read_text().splitlines()
    except FileNotFoundError:
        lines = []
    for line in lines:
        try:
            event = json.loads(line)
        except ValueError:  # a line cut short by a kill
            continue
        if event.get("event") == "begin":
            open_[event["attempt"]] = Attempt(None, STATES_BY_NAME.get(event.get("how")), event["attempt"],
                                              event.get("job"), event.get("start_step") or 0, host=event.get("host"))
        elif event.get("event") == "end":
            begun = open_.pop(event["attempt"], None) or Attempt(None, None, event["attempt"])
            recorded = event.get("kind", event.get("outcome"))  # "outcome": the records of d43df62 to b91c6c3
            ended.append(replace(begun, outcome=Outcome(recorded), exit=event.get("exit"),
                                 end_step=event.get("end_step") or 0, message=event.get("message") or ""))
        elif event.get("event") == "reset":  # --rerun-*: the run starts over, and so does its streak
            ended, open_ = [], {}
    return ended, open_


def begin(name, how, start_step, job):
    """Starts an attempt of the sweep's job `job` from the run's state `how`; returns it."""
    attempt = Attempt(None, how, uuid.uuid4().hex[:12], job, start_step or 0, host=socket.gethostname())
    append(name, event="begin", attempt=attempt.id, job=job, how=how and str(how), start_step=attempt.start_step,
           host=attempt.host)
    return attempt


def end(name, begun, outcome, exit_code, end_step, message):
    """Ends the attempt `begun` with its Outcome; returns the ended Attempt."""
    ended = replace(begun, outcome=outcome, exit=exit_code, end_step=end_step or 0, message=message)
    # the record's key is "kind", as in every record already written
    append(name, event="end", attempt=ended.id, kind=outcome.value, exit=exit_code, end_step=ended.end_step,
           message=message)
    return ended


def close_lost(name, attempts, end_step, why=LOST, record=True):
    """The Attempts of those begun and never ended (their process was killed with its job or sweep), ended as
    lost; recorded so unless `record` is False (a dry run writes nothing)."""
    if record:
        return [end(name, begun, Outcome.LOST, None, end_step, why) for begun in attempts]
    return [replace(begun, outcome=Outcome.LOST, exit=None, end_step=end_step or 0, message=why) for begun in attempts]


def reset(name, why):
    if SweepFiles(name).attempts.exists():
        append(name, event="reset", message=why)


def failure_streak(history):
    """The attempts at the end of history that failed without getting past the step they started from."""
    n = 0
    for attempt in reversed(history):
        progressed = attempt.end_step > attempt.start_step
        if attempt.outcome in COUNTED and not progressed:
            n += 1
        elif not (attempt.outcome in NEUTRAL and not progressed):
            break
    return n


def last_outcome(history):
    """The last attempt that was not neutral (None if none)."""
    return next((a for a in reversed(history) if a.outcome not in NEUTRAL), None)
