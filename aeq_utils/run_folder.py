"""One run folder, runs/NAME/, as one object (RunFolder, after submitit's JobPaths): a property per file, the
layouts of args.json and final.json, when the run is finished, its checkpoint's step, where an earlier attempt
goes aside and its lock; with the run names' pattern, the score, and which folders under a path are runs. The
scripts write a folder, scripts/sweep.py plans from it, scripts/report.py reads it, each through here. No torch
at import (the report's --help stays fast)."""
import datetime
import itertools
import re
import time
from collections import namedtuple
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aeq_utils.atomic_files import CsvLog, keep_rows_through, read_json, write_json
from aeq_utils.console import warn
from aeq_utils.errors import EXIT_BUSY, RunFileError, UsageError
from aeq_utils.folder_lock import hold
from aeq_utils.versions import recorded_versions

RUNS = Path("runs")  # the scripts make runs/{run_name} under the current folder
ARGS, EVALUATIONS, FINAL, CHECKPOINT = "args.json", "evaluations.csv", "final.json", "checkpoint.pt"
BIAS, FAMILIARITY, MUJOCO_WARNINGS, VIDEOS = "bias.csv", "familiarity.csv", "mujoco_warnings.txt", "videos"
TENSORBOARD_EVENTS = "events.out.tfevents.*"  # a glob: TensorBoard names its files itself
EVALUATION_COLUMNS = ("global_step", "return_mean", "return_std", "length_mean")
BIAS_COLUMNS = ("global_step", "q_mean", "mc_return_mean", "bias_mean", "bias_std", "normalized_bias_mean",
                "normalized_bias_std")
FAMILIARITY_COLUMNS = ("global_step", "index", "transition", "count", "familiarity")
SCORE_WINDOW = 10  # the paper's score: the mean of a run's last 10 evaluations
MOVED_ASIDE = ("failed", "mismatched")  # scripts/sweep.py keeps an earlier attempt as runs/NAME.{reason}-N

Evaluation = namedtuple("Evaluation", EVALUATION_COLUMNS)  # one row of evaluations.csv


@dataclass(frozen=True)
class SavedArgs:
    """args.json: the script's name, its Args as a dict, the versions and machine it ran under (one entry per
    resume under other ones; None in early runs) and when it started (UTC; None in runs before 2026-12)."""
    script: str | None
    args: dict
    versions: list | None
    started: str | None = None


@dataclass(frozen=True)
class Final:
    """final.json, the last thing a run writes: its presence at the budget marks the run finished."""
    final_score: float
    global_step: int
    wall_time_s: float


def run_name(env_id, exp_name, seed):
    return f"{env_id}__{exp_name}__{seed}"  # scripts/sweep.py's names; a script's default adds its start time


def default_name(env_id, exp_name, seed):
    return f"{run_name(env_id, exp_name, seed)}__{int(time.time())}"


def default_name_time(name):
    """The unix time in a default run name (with make()'s -N suffix), or None in a name of another form."""
    found = re.fullmatch(r".+__.+__.+__(\d+)(-\d+)?", name)
    return int(found[1]) if found else None


def score(returns):
    return float(np.mean(list(returns)[-SCORE_WINDOW:]))


def score_steps(steps):
    """'steps a to b' (or 'step a'): the evaluations the score averages."""
    window = list(steps)[-SCORE_WINDOW:]
    return f"step {window[0]}" if len(window) == 1 else f"steps {window[0]} to {window[-1]}"


class RunFolder:
    """runs/NAME/ (any path): its files, and their readers and writers."""

    def __init__(self, path):
        self.path = Path(path)

    def __str__(self):
        return str(self.path)

    name = property(lambda self: self.path.name)
    args_file = property(lambda self: self.path / ARGS)
    evaluations_file = property(lambda self: self.path / EVALUATIONS)
    final_file = property(lambda self: self.path / FINAL)
    checkpoint_file = property(lambda self: self.path / CHECKPOINT)
    bias_file = property(lambda self: self.path / BIAS)
    familiarity_file = property(lambda self: self.path / FAMILIARITY)
    mujoco_warnings_file = property(lambda self: self.path / MUJOCO_WARNINGS)
    videos = property(lambda self: self.path / VIDEOS)  # --capture-video's folder
    # beside the folder rather than in it: a sweep's job renames folders aside while it holds the lock
    lock_file = property(lambda self: self.path.parent / f"{self.path.name}.lock")

    def model_file(self, exp_name):
        return self.path / f"{exp_name}.cleanrl_model"  # --save-model's file, CleanRL's name

    def has_events(self):
        return any(self.path.glob(TENSORBOARD_EVENTS))

    def write_args(self, script, args, computed_on, resumed_at=None):
        """args.json of a run starting fresh, or resumed at step resumed_at: its versions with one entry more where
        the resume runs under others (versions.recorded_versions), its start time (UTC) kept."""
        saved = self.read_args() if resumed_at is not None else None
        started = saved.started if saved else datetime.datetime.now(datetime.timezone.utc).isoformat()
        versions = recorded_versions((saved.versions or []) if saved else [], computed_on, resumed_at)
        write_json(self.args_file, {"script": script, "args": args, "versions": versions}
                   | ({"started": started} if started else {}))

    def read_args(self):
        """args.json as SavedArgs; RunFileError when there is no folder or args.json is missing or unusable."""
        if not self.path.is_dir():
            raise RunFileError("no such folder")
        saved = read_json(self.args_file)
        if not isinstance(saved.get("args"), dict):
            raise RunFileError(f"its {ARGS} holds no flags")
        return SavedArgs(saved.get("script"), saved["args"], saved.get("versions"), saved.get("started"))

    def evaluations_log(self, rows):
        """evaluations.csv, rewritten to `rows` (Evaluation) and appended to as the run goes."""
        return CsvLog(self.evaluations_file, EVALUATION_COLUMNS, [e._asdict() for e in rows])

    def keep_instrument_rows_through(self, step):
        """bias.csv and familiarity.csv without their rows after `step`, which a resume recomputes."""
        for path in (self.bias_file, self.familiarity_file):
            keep_rows_through(path, step)

    def write_final(self, final):
        write_json(self.final_file, asdict(final))

    def final(self):
        """final.json as Final, or None when the run has none; RunFileError when it is unreadable."""
        if not self.final_file.exists():
            return None
        saved = read_json(self.final_file)
        try:
            return Final(**saved)
        except TypeError:
            raise RunFileError(f"its {FINAL} holds other keys than {', '.join(Final.__dataclass_fields__)}") from None

    def finished(self, total_timesteps=None):
        """Whether the run finished at its budget (args.json's, unless a planned one is given): it wrote final.json
        at that step. The sweep (done or not) and the report (counted or not) both decide by this; an unreadable
        final.json or args.json is unfinished, warned."""
        try:
            final = self.final()
            if total_timesteps is None and final is not None:
                total_timesteps = self.read_args().args.get("total_timesteps")
        except RunFileError as e:
            warn(f"{self.path}: {e}: taken as unfinished")
            return False
        return final is not None and final.global_step == total_timesteps

    def left_nothing(self):
        """Whether the run ended before its first checkpoint and did not finish: nothing to resume or report."""
        return not self.checkpoint_file.exists() and not self.final_file.exists()

    def checkpoint_step(self):
        """The global step of the folder's checkpoint; None without one, or when it cannot be read (a resume says
        why)."""
        if not self.checkpoint_file.exists():
            return None
        from aeq_utils.checkpoint import saved_step  # torch: imported when needed

        return saved_step(self.checkpoint_file)

    def aside(self, reason):
        """The first free runs/NAME.{reason}-N (one of MOVED_ASIDE), where an earlier attempt's folder is kept."""
        assert reason in MOVED_ASIDE
        return next(p for n in itertools.count(1) if not (p := Path(f"{self.path}.{reason}-{n}")).exists())

    def is_moved_aside(self):
        return re.search(rf"\.({'|'.join(MOVED_ASIDE)})-\d+$", self.path.name) is not None

    def hold(self):
        """Locks the folder for this process (folder_lock.hold): the open lock file, to close when done."""
        return hold(self.lock_file, self.path)

    def exists_error(self):
        """The UsageError of a --run-name whose folder exists, saying when --resume would continue it."""
        step = self.checkpoint_step()
        hint = f"; it holds a checkpoint at step {step}: --resume {self.path} continues it" if step is not None else ""
        return UsageError(f"{self.path} already exists{hint} (or choose another --run-name)")

    @classmethod
    def make(cls, run_name, default):
        """(runs/{name}, its lock): made and locked, never shared with another run. A taken --run-name is an
        error (saying when --resume would continue it); a taken default name gets a suffix -2, -3, ..."""
        RUNS.mkdir(exist_ok=True)
        if run_name and (RUNS / run_name).exists():  # before the lock: a refused run leaves nothing
            raise cls(RUNS / run_name).exists_error()
        for n in itertools.count(1):
            folder = cls(RUNS / ((run_name or default) + (f"-{n}" if n > 1 else "")))
            try:
                lock = folder.hold()
            except UsageError as e:
                if e.exit_code != EXIT_BUSY or run_name:
                    raise
                continue  # another run is making this default name
            try:
                folder.path.mkdir()  # atomic: of two runs making one folder, exactly one succeeds
                return folder, lock
            except FileExistsError:  # never write into another run's logs
                lock.close()
                if run_name:
                    raise folder.exists_error() from None


def run_folders(runs_dir):
    """[RunFolder] of runs_dir itself and every folder below it with args.json; folders with evaluations.csv or
    TensorBoard events but no args.json are no runs (warned), nor are the earlier attempts scripts/sweep.py moved
    aside (NAME.failed-N, NAME.mismatched-N: the same seed again)."""
    runs = []
    for folder in map(RunFolder, [runs_dir, *sorted(p for p in Path(runs_dir).rglob("*") if p.is_dir())]):
        if not folder.args_file.exists():
            if folder.evaluations_file.exists() or folder.has_events():
                warn(f"{folder}: no {ARGS}: not a run, skipped")
        elif folder.path != Path(runs_dir) and folder.is_moved_aside():
            warn(f"{folder}: an earlier attempt that scripts/sweep.py moved aside: skipped")
        else:
            runs.append(folder)
    return runs
