"""The checks of a run's flags that both scripts share, made before anything is written, the last of them that
its env makes (gym.make with its Python warnings held back, each shown once in a line)."""
import math
import os
import re
import warnings
from dataclasses import fields

import gymnasium as gym

from aeq_utils.console import warn
from aeq_utils.errors import UsageError
from aeq_utils.flags import flag
from aeq_utils.sim_state import has_sim_state

MAX_SEED = 2**32 - 1 - 100


def check_run_args(args, positive, non_negative):
    """The problems (one line each) the checks of the flags both scripts share find; each script adds its own and
    check_env raises them all together."""
    value = {f.name: getattr(args, f.name) for f in fields(args)}
    problems = [f"{flag(k)} must be finite, got {v}" for k, v in value.items()
                if isinstance(v, float) and not math.isfinite(v)]
    problems += [f"{flag(k)} must be positive, got {value[k]}" for k in positive if value[k] <= 0]
    problems += [f"{flag(k)} must not be negative, got {value[k]}" for k in non_negative if value[k] < 0]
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
        warn(text, source)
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


