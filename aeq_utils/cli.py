"""The command line: flags in (tyro, with its errors in one line), the shared flag checks, a resumed run's flags,
and main()'s exit codes out (aeq_utils.errors lists them)."""
import contextlib
import io
import math
import os
import re
import shutil
import signal
import sys
import warnings
from dataclasses import fields, replace

import gymnasium as gym
import tyro

from aeq_utils.checkpoint import Stop
from aeq_utils.errors import (EXIT_DISK_FULL, EXIT_DIVERGED, EXIT_ERROR, EXIT_INTERRUPTED, DiskFull, Stopped,
                              TrainingDiverged, UsageError)
from aeq_utils.mujoco_warnings import mujoco_warnings_held
from aeq_utils.run_flags import FREE_ON_RESUME, contradictions
from aeq_utils.run_folder import ARGS, NO_SPACE, RunFileError, error_lines, read_args
from aeq_utils.sim_state import has_sim_state

MAX_SEED = 2**32 - 1 - 100


def parse_flags(args_class, argv=None, default=None):
    """tyro.cli(args_class); a flag it cannot parse raises UsageError (exit 2) with tyro's message as one line."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            parsed = tyro.cli(args_class, args=argv, default=default)
    except SystemExit as e:
        if not e.code:  # --help
            raise
        raise UsageError(tyro_message(captured.getvalue()), e.code) from None
    sys.stderr.write(captured.getvalue())  # a warning tyro printed on a good parse still reaches the user
    return parsed


RULE = set("-\u2500\u2501")


def tyro_message(text):
    """The message in tyro's boxed (or, off a terminal, ruled) error, on one line. For a mistyped flag: the flags
    alone (not their values), each with the flags tyro finds similar ("did you mean ...?")."""
    lines = [line.strip(" \u2502\u256d\u256e\u2570\u256f") for line in text.splitlines()[1:]]  # [0]: title
    message, end = [], len(lines)
    for k, line in enumerate(lines):  # the first paragraph, up to a rule or the blank before "For full helptext"
        if not line or set(line) <= RULE:
            if message:
                end = k
                break
            continue
        message.append(line)
    message = " ".join(message) or text.strip()
    if not message.startswith("Unrecognized options: "):
        return message
    unknown = [a for a in message.removeprefix("Unrecognized options: ").split(", ") if a.startswith("-")]
    similar, to = {}, unknown[0] if len(unknown) == 1 else None  # "Perhaps you meant:" when one is unknown
    for line in lines[end:]:
        if line.startswith("Arguments similar to "):
            to = line.removeprefix("Arguments similar to ").rstrip(":")
        elif line.startswith("--") and not set(line) <= RULE and to is not None:
            similar.setdefault(to, []).append(line.split()[0].rstrip(","))
    return f"unrecognized option{'s' * (len(unknown) > 1)} " + ", ".join(
        f"{a} (did you mean {' or '.join(similar[a])}?)" if a in similar else a for a in unknown)


def flag(name):
    return f"--{name.replace('_', '-')}"


def check_run_args(args, positive, non_negative):
    """The problems (one line each) the checks of the flags both scripts share find; each script adds its own and
    check_env raises them all together."""
    problems = []
    for f in fields(args):
        value = getattr(args, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            problems.append(f"{flag(f.name)} must be finite, got {value}")
    for name in positive:
        if getattr(args, name) <= 0:
            problems.append(f"{flag(name)} must be positive, got {getattr(args, name)}")
    for name in non_negative:
        if getattr(args, name) < 0:
            problems.append(f"{flag(name)} must not be negative, got {getattr(args, name)}")
    if not 0 <= args.seed <= MAX_SEED:  # numpy's global seed takes [0, 2**32); the eval env uses seed + 100
        problems.append(f"--seed must lie in [0, {MAX_SEED}], got {args.seed}")
    if args.run_name is not None and (not args.run_name or os.sep in args.run_name or args.run_name in (".", "..")):
        problems.append(f"--run-name {args.run_name!r} must be a plain folder name (no {os.sep!r})")
    if not 0 < args.gamma <= 1:
        problems.append(f"--gamma must lie in (0, 1], got {args.gamma}")
    if args.tau > 1:
        problems.append(f"--tau must lie in (0, 1], got {args.tau}")
    if args.batch_size > args.buffer_size:
        problems.append(f"--batch-size {args.batch_size} is larger than --buffer-size {args.buffer_size}")
    if args.learning_starts >= args.total_timesteps:
        problems.append(f"--learning-starts {args.learning_starts} is not before the last step "
                        f"(--total-timesteps {args.total_timesteps}): nothing would be learned")
    for name, what in (("eval_frequency", "the run would never be evaluated"),
                       ("bias_eval_frequency", "the bias would never be measured")):
        if getattr(args, name) > args.total_timesteps:
            problems.append(f"{flag(name)} {getattr(args, name)} exceeds --total-timesteps "
                            f"{args.total_timesteps}: {what}")
    for index in args.track_indices:
        if not 0 <= index < args.buffer_size:
            problems.append(f"--track-indices {index} is not a slot of the buffer (0 .. --buffer-size - 1 = "
                            f"{args.buffer_size - 1})")
    if args.capture_video and args.checkpoint_frequency > 0:  # a resumed RecordVideo would restart its episode count
        problems.append("--capture-video cannot be checkpointed: drop it or --checkpoint-frequency")
    if args.track:
        try:
            import wandb  # noqa: F401
        except ImportError:
            problems.append("--track needs wandb: pip install wandb")
    return problems


ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;]*m")


def make_env_quietly(env_id):
    """gym.make(env_id) with the Python warnings it gives held back: none before a one-line error, and each one
    once, as one line naming its source, when the env makes (gymnasium's "Hopper-v4 is out of date" is one a user
    can act on); the later makes of the same id then give it no more."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(env_id)  # on an error, the warnings caught are dropped with it
    for w in caught:
        source = w.filename.split("site-packages" + os.sep)[-1].split(os.sep)[0]
        text = ANSI_ESCAPE.sub("", str(w.message)).removeprefix("WARN: ")
        print(f"warning ({source}): {text}", file=sys.stderr)
        warnings.filterwarnings("ignore", message=re.escape(str(w.message)))
    return env


def check_env(args, algorithm, problems=()):
    """The last of the flag checks: refuses an env id that does not make, or whose spaces the scripts cannot use,
    with the `problems` the other checks found, all in one UsageError (a line each)."""
    problems = list(problems)
    try:
        env = make_env_quietly(args.env_id)
    except (gym.error.Error, ImportError) as e:  # ImportError: an id "module:Env" naming a missing module
        env = None
        problems.append(f"--env-id {args.env_id}: {e}")
    if env is not None:
        if not isinstance(env.action_space, gym.spaces.Box):
            problems.append(f"--env-id {args.env_id} has {type(env.action_space).__name__} actions; {algorithm} "
                            "needs continuous (Box) actions")
        if not isinstance(env.observation_space, gym.spaces.Box):
            problems.append(f"--env-id {args.env_id} has {type(env.observation_space).__name__} observations; "
                            f"{algorithm} needs flat (Box) observations")
        if args.bias_eval_frequency and not has_sim_state(env):
            problems.append(f"--bias-eval-frequency needs a MuJoCo env (it restores simulator states); --env-id "
                            f"{args.env_id} has none")
        env.close()
    if problems:
        raise UsageError("\n".join(problems))


def saved_args(args_class, run_dir, script):
    """The Args of a run folder's args.json (the defaults for fields it lacks); UsageError when there is none or
    another script made it."""
    try:
        saved = read_args(run_dir)
    except RunFileError as e:
        raise UsageError(f"--resume {run_dir}: {e}") from None
    if saved.get("script") != script:
        raise UsageError(f"--resume {run_dir}: the run was made by {saved.get('script')}, not {script}")
    try:
        # JSON turns tuples (--track-indices) into lists
        return args_class(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved["args"].items()})
    except TypeError as e:
        raise UsageError(f"--resume {run_dir}: its {ARGS} does not fit {script}'s flags ({e})") from None


def resume_args(args, argv, script):
    """The resumed run's Args: its args.json under the command line's flags, refused where they contradict it
    (run_flags.contradictions: --total-timesteps may only grow, the other FREE_ON_RESUME flags may change;
    --run-name may be given if it names the folder)."""
    args_class, run_dir = type(args), args.resume
    saved = saved_args(args_class, run_dir, script)
    given = parse_flags(args_class, argv, default=replace(saved, resume=run_dir))  # absent flags keep saved values
    folder = os.path.basename(os.path.normpath(run_dir))
    contradicted = contradictions(saved, given, folder)
    if contradicted:
        name, old, new = contradicted[0]
        raise UsageError(f"{flag(name)} {new} contradicts the run's {old} (in {os.path.join(run_dir, ARGS)}); "
                         "a resumed run keeps its flags, except --total-timesteps, which may grow, and the flags "
                         f"that do not change the learning ({', '.join(flag(n) for n in FREE_ON_RESUME[1:])})")
    if given.run_name == folder:
        given.run_name = saved.run_name
    return given


@contextlib.contextmanager
def exit_codes():
    """main()'s endings, one line each: bad input 1 (each problem on its own line), divergence 65, a folder another
    process writes 73, a full disk 74, SIGTERM 75 after a checkpoint (143 without one), Ctrl-C 130; the files
    written so far are kept. Installs the handlers of SIGTERM and Ctrl-C that the loop reads (not Ctrl-C's where
    it is ignored: a sweep's job stops its script by SIGTERM), and holds MuJoCo's warnings for the run folder
    (aeq_utils/mujoco_warnings.py), so none prints before them."""
    Stop.requested = Stop.folder = Stop.resume = None
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    signal.signal(signal.SIGTERM, Stop.handle)
    if previous[signal.SIGINT] is signal.default_int_handler:
        signal.signal(signal.SIGINT, Stop.handle)
    try:
        with mujoco_warnings_held():
            yield
    except UsageError as e:  # exit 1; a flag tyro cannot parse, 2; a folder another process writes, 73
        if e.exit_code == EXIT_ERROR:
            sys.exit(error_lines(e))
        print(error_lines(e), file=sys.stderr)
        sys.exit(e.exit_code)
    except TrainingDiverged as e:
        print(error_lines(e), file=sys.stderr)
        sys.exit(EXIT_DIVERGED)
    except DiskFull as e:
        print(error_lines(e), file=sys.stderr)
        sys.exit(EXIT_DISK_FULL)
    except OSError as e:
        if e.errno not in NO_SPACE:
            raise
        where = os.path.dirname(os.path.abspath(e.filename)) if e.filename else os.getcwd()
        print(error_lines(f"no space left on the disk of {where} ({shutil.disk_usage(where).free / 1e6:.1f} MB "
                          "free): free some space; the files written so far are kept"), file=sys.stderr)
        sys.exit(EXIT_DISK_FULL)
    except Stopped as e:
        print(e, file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        print(Stop.interrupted(), file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
