"""The report's runs: every run folder under RUNS_DIR (its flags, evaluations, and where they exist its bias and
familiarity measurements and the TensorBoard scalars of Fig. 5, each read through its RunFolder), grouped into
configurations: the rows of the table."""
import contextlib
import datetime
import itertools
import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aeq_repro.run_files import read_columns, read_scalars
from aeq_utils import versions
from aeq_utils.console import warn
from aeq_utils.errors import RunFileError, UsageError
from aeq_utils.flags import FREE_ON_RESUME
from aeq_utils.run_folder import ARGS, EVALUATIONS, FAMILIARITY_COLUMNS, default_name_time, run_folders, score

# the instruments' files: {name: (the RunFolder's file, the columns the report reads)}
OPTIONAL_CSVS = {
    "bias": (lambda folder: folder.bias_file, ["global_step", "bias_mean", "normalized_bias_mean"]),
    "familiarity": (lambda folder: folder.familiarity_file, list(FAMILIARITY_COLUMNS))}
FIG5_TAGS = {"aeq/penalty": "penalty (Q̄ − target)", "aeq/ensemble_mean_q": "ensemble mean Q"}
# the Args fields a cell does not compare (every other field is the configuration): the folder's, and the
# flags a resume may change without changing the learning, except the budget (a 100k trial is no 2M run)
NOT_CONFIGURATION = {"seed", "run_name", "resume"} | (set(FREE_ON_RESUME) - {"total_timesteps"})


@dataclass
class RunResult:
    """What the report read from one run folder."""
    folder: Path
    env_id: str
    exp_name: str
    seed: int | None
    total_timesteps: int | None
    config: dict  # the Args fields a cell compares, and "script"
    steps: np.ndarray  # the global_step of each evaluation
    returns: np.ndarray  # the return_mean of each evaluation
    finished: bool
    optional: dict = field(default_factory=dict)  # "bias", "familiarity": {column: array}; "scalars": {tag: (x, y)}
    versions: list | None = None  # SavedArgs.versions: the libraries, commit and machine, per resume
    started: str | None = None  # SavedArgs.started (UTC), None in runs made before it was recorded

    @property
    def score(self):
        return score(self.returns)

    @property
    def last_step(self):
        return int(self.steps[-1])


@dataclass
class Group:
    """The runs of one configuration: one row of the table."""
    env_id: str
    exp_name: str
    config: dict  # its runs' configuration
    runs: list  # every run of the configuration, by seed
    label: str = ""  # the row's name: exp_name, and the flags where it differs from the row's other configurations
    differs: dict = field(default_factory=dict)  # those flags
    counted: list = field(default_factory=list)  # the runs in the numbers (finished ones, unless --include-unfinished)

    # the numeric libraries' versions and the machines of its counted runs (versions.libraries, .machines)
    libraries = property(lambda self: sorted({x for r in self.counted for x in versions.libraries(r.versions)}))
    machines = property(lambda self: sorted({x for r in self.counted for x in versions.machines(r.versions)}))


def read_run(folder, optional):
    """The RunResult of a RunFolder with saved flags, or None (warned) when its flags or evaluations are unusable
    or hold no evaluation; with optional=True also its bias and familiarity CSVs and Fig. 5 scalars."""
    try:
        saved = folder.read_args()
        args = saved.args
        env_id, exp_name, seed = str(args["env_id"]), str(args["exp_name"]), args["seed"]
    except (RunFileError, KeyError) as e:
        warn(f"{folder}: {ARGS} unusable ({e}): skipped")
        return None
    if not folder.evaluations_file.exists():
        warn(f"{folder}: no {EVALUATIONS}: skipped")
        return None
    evaluations = read_columns(folder.evaluations_file, ["global_step", "return_mean"])
    if evaluations is None or len(evaluations["global_step"]) == 0:
        warn(f"{folder}: {EVALUATIONS + ' unusable' if evaluations is None else 'no evaluations yet'}: skipped")
        return None
    nonfinite = np.flatnonzero(~np.isfinite(evaluations["return_mean"]))
    if len(nonfinite):  # a mean or a figure with it would be nan or inf throughout
        first = nonfinite[0]
        warn(f"{folder}: {EVALUATIONS} holds a return of {evaluations['return_mean'][first]} (step "
             f"{int(evaluations['global_step'][first])}): left out of its cell and the figures")
        return None
    total = args.get("total_timesteps")
    finished = folder.finished(total)  # the sweep's done, by the same rule
    config = {k: v for k, v in args.items() if k not in NOT_CONFIGURATION} | {"script": saved.script}
    run = RunResult(folder.path, env_id, exp_name, seed, total, config, evaluations["global_step"],
                    evaluations["return_mean"], finished, versions=saved.versions, started=saved.started)
    if optional:
        tables = {name: read_columns(file(folder), columns) for name, (file, columns) in OPTIONAL_CSVS.items()
                  if file(folder).exists()}
        run.optional = {name: t for name, t in tables.items() if t is not None and len(t["global_step"])}
        if scalars := read_scalars(folder, FIG5_TAGS):
            run.optional["scalars"] = scalars
    return run


def load_runs(runs_dir, optional=False):
    """The runs under runs_dir that have at least one evaluation (read_run). Every folder skipped gets a warning."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        raise UsageError(f"{runs_dir} is not a folder")
    runs = [run for folder in run_folders(runs_dir) if (run := read_run(folder, optional)) is not None]
    if not runs:
        raise UsageError(f"no run with evaluations under {runs_dir}/")
    return runs


def config_value(value):
    """A configuration's value in a row's label (a list's items apart by commas)."""
    return (",".join(map(str, value)) or "()") if isinstance(value, list) else str(value)


def by_row(groups):
    """[[Group, ...], ...]: the configurations under one row name (exp_name) in one env, each list in label
    order (the figures' line styles)."""
    rows = defaultdict(list)
    for g in sorted(groups, key=lambda g: g.label):
        rows[g.env_id, g.exp_name].append(g)
    return list(rows.values())


def start_time(run):
    """A run's start as a unix time: SavedArgs.started, else, in a run made before it was recorded, the time
    in its default folder name; None when neither holds one."""
    with contextlib.suppress(TypeError, ValueError):  # absent, or edited into no time
        return datetime.datetime.fromisoformat(run.started).timestamp()
    return default_name_time(run.folder.name)


def newest(tries, include_unfinished):
    """(the try of one seed that its row keeps, the rule that chose it): the newest of those the row would count
    (finished ones, unless include_unfinished; of all when none is) by start_time; the last by path if one has
    no start time."""
    countable = [r for r in tries if include_unfinished or r.finished] or tries
    times = [start_time(r) for r in countable]
    if None in times:
        return max(countable, key=lambda r: str(r.folder)), "the last folder by path (one has no start time)"
    if all(r.started for r in countable):
        rule = f"{ARGS}'s start time"
    else:
        rule = f"start time ({ARGS}'s, or the folder name's where {ARGS} has none)"
    return countable[max(range(len(countable)), key=times.__getitem__)], rule


def group_runs(runs, include_unfinished=False, strict=False):
    """[Group] sorted by env, exp_name and label: one per configuration. Of the tries of a seed that occurs more
    than once in a configuration, the row keeps the newest (newest()), in a warning that names them all; with
    `strict`, a UsageError."""
    configurations = defaultdict(list)
    for run in runs:
        configurations[run.env_id, run.exp_name, json.dumps(run.config, sort_keys=True)].append(run)
    groups = []
    for (env_id, exp_name, _), members in configurations.items():
        members.sort(key=lambda r: (r.seed is None, r.seed or 0, str(r.folder)))
        for seed, tries in itertools.groupby(list(members), key=lambda r: r.seed):
            if len(tries := list(tries)) == 1:
                continue
            if strict:
                raise UsageError(f"{' and '.join(str(r.folder) for r in tries)} are all seed {seed} of one "
                                 f"configuration ({env_id}, {exp_name}): a cell counts each seed once; move all but "
                                 "one of them out of the folder reported")
            kept, rule = newest(tries, include_unfinished)
            left_out = [r for r in tries if r is not kept]
            warn(f"seed {seed} of {env_id} {exp_name} was run {len(tries)} times: the row keeps {kept.folder}, the "
                 f"newest by {rule}, and leaves out {' and '.join(str(r.folder) for r in left_out)} (--strict "
                 "refuses)")
            members = [r for r in members if r.seed != seed or r is kept]
        counted = members if include_unfinished else [r for r in members if r.finished]
        groups.append(Group(env_id, exp_name, members[0].config, members, counted=counted))
    # two configurations under one row name: label each by the flags where they differ
    for row in by_row(groups):
        varying = sorted({k for g in row for k in g.config
                          if len({json.dumps(h.config.get(k), sort_keys=True) for h in row}) > 1})
        for g in row:
            g.differs = {k: g.config.get(k, "(absent)") for k in varying}
            g.label = g.exp_name + (f" [{', '.join(f'{k}={config_value(v)}' for k, v in g.differs.items())}]"
                                    if varying else "")
    for g in groups:
        for r in g.runs:
            if not r.finished:
                warn(f"{r.folder}: unfinished (last evaluation at step {r.last_step} of {r.total_timesteps}): "
                     + ("counted (--include-unfinished)" if include_unfinished
                        else "left out (--include-unfinished counts it)"))
        # pooled, as the seeds of one configuration; said, since a same-seed rerun needs each run's own versions
        # and machine (the same seed gives other numbers on each)
        for made, found in (("under different library versions", g.libraries), ("on different machines", g.machines)):
            if len(found) > 1:
                warn(f"{g.env_id} {g.label or g.exp_name}: its runs were made {made} ({' | '.join(found)}); "
                     f"{ARGS}'s \"versions\" says which run used which")
    return sorted(groups, key=lambda g: (g.env_id, g.exp_name, g.label))
