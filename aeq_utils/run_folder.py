"""The run folder, runs/NAME/, as one contract: the names of its files, the layouts of args.json, final.json and the
CSVs, the score, when a run is finished, where a moved-aside attempt goes, which folders are runs, the lines a
script prints that other programs read ([status], error:), and the lock that keeps one writer in a folder. The
scripts write it (aeq_utils/runs.py), scripts/sweep.py plans from it, scripts/report.py reads it: each through
here. No torch at import (the report's --help stays fast); checkpoint_step imports it when called."""
import contextlib
import csv
import datetime
import errno
import fcntl
import importlib.metadata
import io
import itertools
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from aeq_utils.errors import EXIT_BUSY, DiskFull, UsageError

RUNS = Path("runs")  # the scripts make runs/{run_name} under the current folder
ARGS, EVALUATIONS, FINAL, CHECKPOINT = "args.json", "evaluations.csv", "final.json", "checkpoint.pt"
BIAS, FAMILIARITY, MUJOCO_WARNINGS, VIDEOS = "bias.csv", "familiarity.csv", "mujoco_warnings.txt", "videos"
TENSORBOARD_EVENTS = "events.out.tfevents.*"  # a glob: TensorBoard names its files itself
EVALUATION_COLUMNS = ("global_step", "return_mean", "return_std", "length_mean")
BIAS_COLUMNS = ("global_step", "q_mean", "mc_return_mean", "bias_mean", "bias_std", "normalized_bias_mean",
                "normalized_bias_std")
FAMILIARITY_COLUMNS = ("global_step", "index", "transition", "count", "familiarity")
SCORE_WINDOW = 10  # the paper's score: the mean of a run's last 10 evaluations
MOVED_ASIDE = ("failed", "mismatched")  # scripts/sweep.py keeps an earlier attempt as runs/NAME.{kind}-N
NO_SPACE = (errno.ENOSPC, errno.EDQUOT)  # the errnos of a full disk or quota
NUMERIC_LIBRARIES = ("torch", "gymnasium", "mujoco", "numpy")  # what computes a run's numbers (pinned)
LOCK_FD = "AEQ_RUN_LOCK_FD"  # a sweep's job hands its lock on the folder to the script it starts by this variable
STATUS, ERROR = "[status] ", "error: "  # the starts of the lines a script prints for other programs


class RunFileError(ValueError):
    """A run folder's file that is missing or unreadable; the message says which and why."""


def warn(message):
    print(f"warning: {message}", file=sys.stderr)


def model_file(exp_name):
    return f"{exp_name}.cleanrl_model"  # --save-model's file, CleanRL's name


def default_name(env_id, exp_name, seed):
    return f"{env_id}__{exp_name}__{seed}__{int(time.time())}"


def default_name_time(name):
    """The unix time in a default run name (with make_folder's -N suffix), or None in a name of another form."""
    found = re.fullmatch(r".+__.+__.+__(\d+)(-\d+)?", name)
    return int(found[1]) if found else None


def score(returns):
    return float(np.mean(list(returns)[-SCORE_WINDOW:]))


def score_steps(steps):
    """'steps a to b' (or 'step a'): the evaluations the score averages."""
    window = list(steps)[-SCORE_WINDOW:]
    return f"step {window[0]}" if len(window) == 1 else f"steps {window[0]} to {window[-1]}"


# ---- writing files that a kill at any instant leaves whole

def out_of_space(e):
    """Whether a full disk caused `e`: torch.save reports one as a RuntimeError ("unexpected pos") raised while
    handling the write's ENOSPC."""
    while e is not None:
        if isinstance(e, OSError) and e.errno in NO_SPACE:
            return True
        e = e.__cause__ or e.__context__
    return False


def write_atomically(path, write, size=0):
    """write(f) into a temporary file, fsync, rename over `path`: a kill at any instant leaves the old file whole.
    If the disk fills up, the temporary file is removed and DiskFull says how much `size` (bytes) needs."""
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    except BaseException as e:  # a second Ctrl-C too: the old file stays, the temporary one goes
        with contextlib.suppress(OSError):
            os.remove(tmp)
        free = shutil.disk_usage(os.path.dirname(os.path.abspath(path))).free
        if isinstance(e, Exception) and (out_of_space(e) or free < size):
            raise DiskFull(path, size, free) from None
        raise
    os.replace(tmp, path)
    dir_fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself survives a crash
    finally:
        os.close(dir_fd)


def write_json(path, obj):
    text = json.dumps(obj, indent=1).encode()
    write_atomically(path, lambda f: f.write(text), len(text))


def read_json(path):
    """A run file's JSON object; RunFileError when it is missing, unreadable or no object."""
    try:
        saved = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RunFileError(f"no {Path(path).name} there (not a run folder)") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise RunFileError(f"its {Path(path).name} cannot be read ({e})") from None
    if not isinstance(saved, dict):
        raise RunFileError(f"its {Path(path).name} holds no JSON object")
    return saved


def utc_now():
    """args.json's "started": when a run started fresh, in UTC (the report keeps the newest of a seed's tries)."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat()


def write_args(run_dir, script, args, versions, started):
    """args.json: the script's name, its Args as a dict, the versions and machine it ran under (one entry per
    resume under other ones) and when it started (None: a run made before it was recorded)."""
    saved = {"script": script, "args": args, "versions": versions}
    write_json(Path(run_dir) / ARGS, saved | ({"started": started} if started else {}))


def read_args(run_dir):
    """args.json as {"script", "args": {field: value}, "versions": [...], "started"} ("versions" absent in early
    runs, "started" in runs before 2026-12)."""
    if not Path(run_dir).is_dir():
        raise RunFileError("no such folder")
    saved = read_json(Path(run_dir) / ARGS)
    if not isinstance(saved.get("args"), dict):
        raise RunFileError(f"its {ARGS} holds no flags")
    return saved


def code_versions():
    """The versions of what computed a run: the numeric libraries, and the git commit of this code (with
    "-dirty" where files differ from it; None outside a git checkout). A same-seed rerun needs the same ones."""
    versions = {}
    for name in NUMERIC_LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        commit = subprocess.run(["git", "-C", repo, "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", repo, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        ok = commit.returncode == 0 and dirty.returncode == 0
        versions["commit"] = commit.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "") if ok else None
    except (OSError, subprocess.TimeoutExpired):
        versions["commit"] = None
    return versions


def recorded_versions(run_dir, computed_on, resumed_at=None):
    """args.json's "versions": [{"from_step": 0, ...}, ...], one entry more when a resume (at step resumed_at)
    runs under other versions (warned: the steps after it are not those the first versions give) or on another
    machine (`computed_on`: aeq_utils.device.machine's; the checkpoint's resume warns of a device change)."""
    history = []
    if resumed_at is not None:  # its args.json was read and checked by cli.resume_args
        history = read_args(run_dir).get("versions", [])  # none in a run made before versions were recorded
    now = code_versions() | computed_on
    if history:
        before = {k: v for k, v in history[-1].items() if k != "from_step"}
        changed = [f"{k} {before.get(k)} -> {now[k]}" for k in NUMERIC_LIBRARIES if before.get(k) != now[k]]
        if changed:
            warn(f"resumed at step {resumed_at} under other versions ({', '.join(changed)}): the steps from here on "
                 "are not the ones the run would have taken")
        if before == now:
            return history
    return [*history, {"from_step": resumed_at or 0, **now}]


def libraries(versions):
    """The numeric libraries' versions of a run's "versions" (several where a resume changed them); () unrecorded."""
    return tuple(sorted({", ".join(f"{k} {entry.get(k)}" for k in sorted(NUMERIC_LIBRARIES))
                         for entry in versions or []}))


def machines(versions):
    """The machines of a run's "versions" ("cpu on AMD EPYC (AVX2, 1 torch thread)"; several where a resume moved
    it); () where unrecorded (runs before 2026-12)."""
    return tuple(sorted({f"{entry['device']} on {entry['cpu']} ({entry['cpu_capability']}, {entry['torch_threads']} "
                         f"torch thread{'s' if entry['torch_threads'] != 1 else ''})"
                         for entry in versions or [] if "device" in entry}))


def write_final(run_dir, final_score, global_step, wall_time_s):
    """final.json, the last thing a run writes: its presence marks the run finished (a resume removes it first)."""
    write_json(Path(run_dir) / FINAL, {"final_score": final_score, "global_step": global_step,
                                       "wall_time_s": wall_time_s})


def read_final(run_dir):
    """final.json ({"final_score", "global_step", "wall_time_s"}), or None when the run has none."""
    return read_json(Path(run_dir) / FINAL) if (Path(run_dir) / FINAL).exists() else None


def finished(run_dir, total_timesteps):
    """Whether the run finished at its budget: it wrote final.json at step total_timesteps (args.json's). The
    sweep (done or not) and the report (counted or not) both decide by this; RunFileError if final.json is bad."""
    final = read_final(run_dir)
    return final is not None and final.get("global_step") == total_timesteps


def checkpoint_step(run_dir):
    """The global step of the folder's checkpoint (memory-mapped: cheap even for a large buffer); None without
    one, or when it cannot be read (a resume says why)."""
    path = Path(run_dir) / CHECKPOINT
    if not path.exists():
        return None
    import torch
    try:
        return int(torch.load(path, map_location="cpu", weights_only=True, mmap=True)["global_step"])
    except Exception:
        return None


def aside(run_dir, kind):
    """The first free runs/NAME.{kind}-N (kind: one of MOVED_ASIDE), where an earlier attempt's folder is kept."""
    assert kind in MOVED_ASIDE
    return next(p for n in itertools.count(1) if not (p := Path(f"{run_dir}.{kind}-{n}")).exists())


def is_moved_aside(run_dir):
    return re.search(rf"\.({'|'.join(MOVED_ASIDE)})-\d+$", Path(run_dir).name) is not None


# ---- the CSVs: rows appended while the run goes; a row cut short by a kill is dropped when read

class CsvLog:
    """Rows appended to a CSV file, the header first when the file is empty. The file is opened for each write (a
    measurement's few rows), so that no handle outlives the run however it ends (a refused resume, an error)."""

    def __init__(self, path, columns, rows=None):
        """rows: the file is rewritten to the header and these (a resume keeps the rows up to its checkpoint)."""
        self.path = path
        if rows is not None:
            text = io.StringIO()
            csv.writer(text).writerows([columns, *rows])
            data = text.getvalue().encode()
            write_atomically(path, lambda f: f.write(data), len(data))
        elif not os.path.exists(path) or os.path.getsize(path) == 0:
            self.write([columns])

    def write(self, rows):
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerows(rows)


def read_rows(path):
    """(header, rows, dropped) of a CSV: a row with another number of fields than the header (cut short by a kill)
    is dropped and counted."""
    with open(path, newline="") as f:
        header, *lines = list(csv.reader(f)) or [[]]
    rows = [line for line in lines if len(line) == len(header)]
    return header, rows, len(lines) - len(rows)


def keep_rows_through(path, step):
    """Rewrites the CSV at `path` (if any) without its rows after global step `step`, which a resume recomputes."""
    if os.path.exists(path):
        header, rows, _ = read_rows(path)
        CsvLog(path, header, [r for r in rows if int(r[0]) <= step])


# ---- reading finished and unfinished folders (scripts/report.py): a damaged file is warned about, never a traceback

def numbers(fields, at):
    """The floats at positions `at` of a CSV row, or None when one is no number."""
    try:
        return [float(fields[i]) for i in at]
    except ValueError:
        return None


def read_columns(path, columns):
    """{column: float array} of a CSV's rows, or None when it lacks a column or cannot be read. A row cut short
    (read_rows) or holding a non-number is dropped with a warning naming the file."""
    try:
        header, lines, dropped = read_rows(path)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        warn(f"{path}: unreadable ({e})")
        return None
    missing = [c for c in columns if c not in header]
    if missing:
        warn(f"{path}: no column {', '.join(missing)}" if header else f"{path}: empty file")
        return None
    at = [header.index(c) for c in columns]
    kept = [row for row in (numbers(line, at) for line in lines) if row is not None]
    dropped += len(lines) - len(kept)
    if dropped:
        warn(f"{path}: dropped {dropped} truncated or malformed row{'s' if dropped > 1 else ''}")
    table = np.array(kept, dtype=float).reshape(-1, len(columns))
    return dict(zip(columns, table.T))


def read_scalars(run_dir, tags):
    """{tag: (steps, values)} of the TensorBoard scalars among `tags` in the folder's event files."""
    if not any(Path(run_dir).glob(TENSORBOARD_EVENTS)):
        return {}
    from tensorboard.backend.event_processing import event_accumulator

    # size_guidance 0 keeps every point: the default keeps a random sample, a different one per run
    acc = event_accumulator.EventAccumulator(str(run_dir), size_guidance={event_accumulator.SCALARS: 0})
    try:
        acc.Reload()
        return {tag: tuple(np.array([(e.step, e.value) for e in acc.Scalars(tag)], dtype=float).T)
                for tag in tags if tag in acc.Tags().get("scalars", [])}
    except Exception as e:  # the reader's errors on a damaged file are not documented: warn, never a traceback
        warn(f"{run_dir}: TensorBoard events unreadable ({type(e).__name__}: {e})")
        return {}


def run_folders(runs_dir):
    """runs_dir itself and every folder below it with args.json; folders with evaluations.csv or TensorBoard
    events but no args.json are no runs (warned), nor are the earlier attempts scripts/sweep.py moved aside
    (NAME.failed-N, NAME.mismatched-N: the same seed again)."""
    runs = []
    for d in [runs_dir, *sorted(p for p in runs_dir.rglob("*") if p.is_dir())]:
        if not (d / ARGS).exists():
            if (d / EVALUATIONS).exists() or any(d.glob(TENSORBOARD_EVENTS)):
                warn(f"{d}: no {ARGS}: not a run, skipped")
        elif d != runs_dir and is_moved_aside(d):
            warn(f"{d}: an earlier attempt that scripts/sweep.py moved aside: skipped")
        else:
            runs.append(d)
    return runs


# ---- what a script prints for other programs

def status_line(step, total, steps_per_s, eta_basis, last_eval):
    """What a run without a terminal prints, e.g. "[status] step 12000/50000 (24%)  38.2 steps/s  ETA 0:16:35
    (learning phase)  last eval 1234.5 at step 10000"; fields apart by two spaces (last_status reads them)."""
    eta = datetime.timedelta(seconds=round((total - step) / steps_per_s)) if steps_per_s > 0 else "-"
    evaluation = f"{last_eval[1]:.1f} at step {last_eval[0]}" if last_eval else "-"
    return (f"{STATUS}step {step}/{total} ({100 * step // total}%)  {steps_per_s:.1f} steps/s  ETA {eta} "
            f"({eta_basis})  last eval {evaluation}")


def last_status(text):
    """The fields of the last [status] line in a script's output, or None."""
    found = [line.split(STATUS, 1)[1].strip() for line in text.splitlines() if STATUS in line]
    return found[-1].split("  ") if found else None


def error_lines(message):
    """Each problem of one refusal on its own line, as the scripts print it (the sweep's ledger reads them)."""
    return "\n".join(ERROR + line for line in str(message).splitlines())


def is_error_line(line):
    return line.startswith(ERROR)


# ---- one writer per run folder

def lock_path(run_dir):
    """runs/NAME.lock, beside the folder rather than in it: a sweep's job renames folders aside while it holds it."""
    return Path(run_dir).parent / f"{Path(run_dir).name}.lock"


def open_lock(path, mode="a+"):
    """The lock file at `path`, opened (made if missing); a path that is no file, or one this user may not open,
    is a UsageError naming it."""
    try:
        return open(path, mode)
    except IsADirectoryError:
        raise UsageError(f"the lock file {path} is a folder: remove it (it holds nothing a run needs)") from None
    except OSError as e:  # PermissionError, a dangling link into a missing folder
        raise UsageError(f"cannot open the lock file {path} ({e.strerror}): make it writable or remove it") from None


def try_lock(f, path):
    """flock(f), exclusive, not waiting: True, or False when another process holds it. A filesystem without file
    locks stops the program: nothing would keep two writers apart."""
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as e:  # Lustre mounted without -o flock, say
        raise UsageError(f"cannot lock {path} ({e.strerror}): run from a folder whose filesystem has file locks "
                         "(flock; Lustre: mounted with -o flock)") from None


def inherited_lock(path):
    """The lock on `path` that a sweep's job holds and handed to this process (LOCK_FD), or None."""
    with contextlib.suppress(KeyError, ValueError, OSError):
        fd = int(os.environ[LOCK_FD])
        if os.path.samestat(os.fstat(fd), os.stat(path)):
            return os.fdopen(fd, "a+")
    return None


def hold(run_dir):
    """Locks the folder for this process (or takes over its job's lock): the open lock file, to close when done.
    flock goes with its process, however it ends (SIGKILL too), so a dead holder never leaves a folder locked.
    A folder another process holds is a UsageError of exit 73 naming the holder."""
    path = lock_path(run_dir)
    f = inherited_lock(path) or open_lock(path)
    try:
        locked = try_lock(f, path)
        f.seek(0)
        holder = f.read().strip()
        if not locked:
            raise UsageError(f"{run_dir} is being written by {holder or 'another process'} (it holds {path}): "
                             "wait until it ends, or stop it, then run this again", EXIT_BUSY)
        f.truncate(0)
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        return f
    except BaseException:
        f.close()
        raise


def taken(run_dir):
    step = checkpoint_step(run_dir)
    hint = f"; it holds a checkpoint at step {step}: --resume {run_dir} continues it" if step is not None else ""
    return UsageError(f"{run_dir} already exists{hint} (or choose another --run-name)")


def make_folder(run_name, default):
    """(name, runs/{name}, its lock): made and locked, never shared with another run. A taken --run-name is an
    error (saying when --resume would continue it); a taken default name gets a suffix -2, -3, ..."""
    RUNS.mkdir(exist_ok=True)
    if run_name and (RUNS / run_name).exists():  # before the lock: a refused run leaves nothing
        raise taken(RUNS / run_name)
    for n in itertools.count(1):
        name = (run_name or default) + (f"-{n}" if n > 1 else "")
        try:
            lock = hold(RUNS / name)
        except UsageError as e:
            if e.exit_code != EXIT_BUSY or run_name:
                raise
            continue  # another run is making this default name
        try:
            (RUNS / name).mkdir()  # atomic: of two runs making one folder, exactly one succeeds
            return name, RUNS / name, lock
        except FileExistsError:  # never write into another run's logs
            lock.close()
            if run_name:
                raise taken(RUNS / name) from None
