"""A run's flags: parsed by tyro (a flag it cannot parse in one line, a mistyped one with the closest flags of the
Args themselves), and, on --resume, taken from the run's args.json under the command line's, where those may
change it (FREE_ON_RESUME, contradictions: the scripts' resume and scripts/sweep.py's plan both ask). No torch."""
import contextlib
import dataclasses
import difflib
import io
import os
import sys
from dataclasses import replace

import tyro

from aeq_utils.errors import RunFileError, UsageError
from aeq_utils.run_folder import ARGS, RunFolder

# the flags a resumed run may change, since they do not change what it learns (--total-timesteps only grows)
FREE_ON_RESUME = ("total_timesteps", "checkpoint_frequency", "save_model", "track", "wandb_project_name",
                  "wandb_entity")


def contradictions(saved, given, folder):
    """[(field, the folder's value, the given value)] where `given` (Args) contradicts `saved` (the folder's Args,
    its args.json with the defaults of fields it lacks): any field but resume, except that total_timesteps may
    grow, the other FREE_ON_RESUME fields may change, and run_name may name the folder."""
    out = []
    for f in dataclasses.fields(saved):
        old, new = getattr(saved, f.name), getattr(given, f.name)
        if f.name == "resume" or new == old or (f.name == "total_timesteps" and new > old):
            continue
        if (f.name in FREE_ON_RESUME and f.name != "total_timesteps") or (f.name == "run_name" and new == folder):
            continue
        out.append((f.name, old, new))
    return out


RULE = set("-\u2500\u2501")
UNKNOWN = "Unrecognized options: "  # how tyro's message of a flag it does not know begins


def flag(name):
    return f"--{name.replace('_', '-')}"


def flags_of(args_class, prefix=""):
    """{flag: field} of every flag tyro makes of a dataclass: --name, --no-name for a bool, --outer.inner for the
    fields of a nested dataclass (the sweep's --slurm.partition)."""
    out = {}
    for f in dataclasses.fields(args_class):
        if dataclasses.is_dataclass(f.type):
            out |= flags_of(f.type, f"{prefix}{f.name}.")
            continue
        out[flag(prefix + f.name)] = prefix + f.name
        if f.type in (bool, "bool"):
            out[flag(f"{prefix}no-{f.name}")] = prefix + f.name
    return out


def parse_flags(args_class, argv=None, default=None):
    """tyro.cli(args_class); a flag it cannot parse raises UsageError (exit 2) with tyro's message as one line."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            parsed = tyro.cli(args_class, args=argv, default=default)
    except SystemExit as e:
        if not e.code:  # --help
            raise
        message = tyro_message(captured.getvalue())
        if message.startswith(UNKNOWN):
            message = unknown_flags_message(message.removeprefix(UNKNOWN).split(", "), flags_of(args_class))
        raise UsageError(message, e.code) from None  # tyro exits 2 (EXIT_USAGE)
    sys.stderr.write(captured.getvalue())  # a warning tyro printed on a good parse still reaches the user
    return parsed


def tyro_message(text):
    """The first paragraph of tyro's boxed (or, off a terminal, ruled) error, on one line."""
    message = []
    for line in [line.strip(" \u2502\u256d\u256e\u2570\u256f") for line in text.splitlines()[1:]]:  # [0]: title
        if not line or set(line) <= RULE:  # the paragraph ends at a rule or the blank before "For full helptext"
            if message:
                break
            continue
        message.append(line)
    return " ".join(message) or text.strip()


def unknown_flags_message(given, known):
    """The flags tyro did not know (not their values), each with the closest of `known` (difflib)."""
    unknown = [a.split("=", 1)[0] for a in given if a.startswith("-")]
    hints = {a: sorted(difflib.get_close_matches(a, known, n=3, cutoff=0.8)) for a in unknown}
    return f"unrecognized option{'s' if len(unknown) > 1 else ''} " + ", ".join(
        f"{a} (did you mean {' or '.join(hints[a])}?)" if hints[a] else a for a in unknown)


def saved_args(args_class, run_dir, script):
    """The Args of a run folder's args.json (the defaults for fields it lacks); UsageError when there is none or
    another script made it."""
    try:
        saved = RunFolder(run_dir).read_args()
    except RunFileError as e:
        raise UsageError(f"--resume {run_dir}: {e}") from None
    if saved.script != script:
        raise UsageError(f"--resume {run_dir}: the run was made by {saved.script}, not {script}")
    try:
        # JSON turns tuples (--track-indices) into lists
        return args_class(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.args.items()})
    except TypeError as e:
        raise UsageError(f"--resume {run_dir}: its {ARGS} does not fit {script}'s flags ({e})") from None


def resume_args(args, argv, script):
    """The resumed run's Args: its args.json under the command line's flags, refused where they contradict it
    (contradictions: --total-timesteps may only grow, the other FREE_ON_RESUME flags may change;
    --run-name may be given if it names the folder)."""
    args_class, run_dir = type(args), args.resume
    saved = saved_args(args_class, run_dir, script)
    given = parse_flags(args_class, argv, default=replace(saved, resume=run_dir))  # absent flags keep saved values
    folder = os.path.basename(os.path.normpath(run_dir))
    contradicted = contradictions(saved, given, folder)
    if contradicted:
        name, old, new = contradicted[0]
        raise UsageError(f"{flag(name)} {new} contradicts the run's {old} (in {RunFolder(run_dir).args_file}); "
                         "a resumed run keeps its flags, except --total-timesteps, which may grow, and the flags "
                         f"that do not change the learning ({', '.join(flag(n) for n in FREE_ON_RESUME[1:])})")
    if given.run_name == folder:
        given.run_name = saved.run_name
    return given
