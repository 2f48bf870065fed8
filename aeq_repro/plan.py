"""Each run's planned Args (the script's own tyro Args and check_args), the checks of the flags after --, and
plan_run(): a run's state from its folder and attempt record, which the sweep's planner and the job both call."""
import importlib
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

from aeq_repro import ledger
from aeq_repro.grid import ROOT, VARIANTS
from aeq_repro.ledger import State
from aeq_utils.errors import EXIT_USAGE, UsageError
from aeq_utils.flags import FREE_ON_RESUME, contradictions, flag, flags_of, parse_flags, saved_args
from aeq_utils.mujoco_warnings import mujoco_warnings_held
from aeq_utils.run_folder import CHECKPOINT, RUNS, RunFolder

SWEEP_FIELDS = ("run_name", "exp_name", "env_id", "seed", "resume", "checkpoint_frequency")  # set per run


def script_module(script):
    """aeq_td3 / aeq_sac imported from the repository root (importing a script has no side effects)."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    return importlib.import_module(Path(script).stem)


def fields_named(extra, script, sweep_flags=()):
    """The Args fields the flags in `extra` set, in any spelling tyro takes (--num-q, --num_q, --num-q=3,
    --no-save-model); UsageError (exit 2) for a flag the script lacks (a hint if the sweep has it)."""
    known, named = flags_of(script_module(script).Args), {}
    for given in (a.split("=", 1)[0] for a in extra if a.startswith("--")):
        name = known.get(flag(given[2:]))  # --num_q is --num-q
        if name is None:
            hint = " (a flag of the sweep: put it before --)" if flag(given[2:]) in sweep_flags else ""
            raise UsageError(f"{given} after --: {script} has no such flag{hint}", EXIT_USAGE)
        named[name] = given
    return named


def variant_args(run, checkpoint_frequency, extra, sweep_flags=()):
    """The Args of the run's variant with the flags after --, refused (UsageError) where those set a run's
    identity (its folder, name, env, seed, its variant's flags; --total-timesteps excepted: a budget), where the
    script lacks one, or where they do not parse."""
    own = set(fields_named(VARIANTS[run.variant].flags, run.script)) - {"total_timesteps"}
    for name, given in fields_named(extra, run.script, sweep_flags).items():
        if name in SWEEP_FIELDS:
            raise UsageError(f"{given} is set by the sweep for every run; it cannot be an extra flag")
        if name in own:
            raise UsageError(f"{given} is set by the variant {run.variant}; choose another variant")
    try:
        return parse_flags(script_module(run.script).Args, run.command(checkpoint_frequency, extra)[2:])
    except UsageError as e:
        raise UsageError(f"the flags after -- do not parse for {run.script} ({run.variant}): {e}",
                         EXIT_USAGE) from None


def planned_args(runs, checkpoint_frequency, extra, sweep_flags=()):
    """{run name: the Args its planned command means}, each checked by the script's own check_args (once per
    variant and env, and once per seed): UsageError for the first refused, before anything starts."""
    by_variant, checked, planned = {}, set(), {}
    # check_args makes the env: MuJoCo's warnings about it (HalfCheetah's deprecated settotalmass) are held and
    # dropped here, as main() drops them at a bad input; each run writes its own into its folder
    with mujoco_warnings_held():
        for run in runs:
            if run.variant not in by_variant:
                by_variant[run.variant] = variant_args(run, checkpoint_frequency, extra, sweep_flags)
            args = replace(by_variant[run.variant], env_id=run.env_id, seed=run.seed, run_name=run.name)
            for key in {(run.variant, run.env_id), run.seed} - checked:
                checked.add(key)
                try:
                    script_module(run.script).check_args(args)
                except UsageError as e:  # each of its problems on its own line
                    raise UsageError("\n".join(f"{run.script} refuses the planned run {run.name}: {problem}"
                                                for problem in str(e).splitlines()), EXIT_USAGE) from None
            planned[run.name] = args
    return planned


def flag_value(value):
    """A flag's value as given on a command line (a tuple's items apart by spaces)."""
    return " ".join(map(str, value)) or "(none)" if isinstance(value, (list, tuple)) else str(value)


def folder_state(folder, planned):
    """(state, note) of the RunFolder against the planned Args: new, rerun, mismatched, done, extend or resume."""
    run_dir = folder.path
    if not run_dir.exists():
        return State.NEW, ""
    if folder.left_nothing():
        return State.RERUN, f"moving the failed {run_dir} to {folder.aside('failed')}"
    try:
        saved = saved_args(type(planned), run_dir, type(planned).__module__)  # the script's name: aeq_td3
    except UsageError as e:
        return State.MISMATCHED, str(e)
    has_checkpoint = folder.checkpoint_file.exists()
    differ = [f"{flag(k)} {flag_value(old)} in the run, {flag_value(new)} planned"
              + (" (a run's budget only grows)" if k == "total_timesteps" else "")
              for k, old, new in contradictions(saved, planned, run_dir.name)]
    total, run_total = planned.total_timesteps, saved.total_timesteps
    done = folder.finished(run_total)  # an unreadable final.json is not: the checkpoint, if any, resumes the run
    if not differ and done and total > run_total and not has_checkpoint:
        differ = [f"--total-timesteps {run_total} in the run, {total} planned, and no {CHECKPOINT} to extend it from"]
    if differ:
        return State.MISMATCHED, "; ".join(differ)
    if done and total == run_total:
        final = folder.final()
        return State.DONE, f"final score {final.final_score:.1f} at step {final.global_step}"
    if not done and not has_checkpoint:
        return State.RERUN, f"moving the unfinished {run_dir} (no {CHECKPOINT}) to {folder.aside('failed')}"
    changes = [f"{flag(k)} {flag_value(getattr(planned, k))} (was {flag_value(getattr(saved, k))})"
               for k in FREE_ON_RESUME[1:] if getattr(saved, k) != getattr(planned, k)]
    also = f", with {', '.join(changes)}" if changes else ""
    if done:
        return State.EXTEND, f"from {run_total} to {total} steps{also}"
    step = folder.checkpoint_step()
    return State.RESUME, f"at step {step if step is not None else '?'} of {total}{also}"


@dataclass
class Plan:
    """A run's state and what is shown beside its name; for the states that run: the command, and the kind of
    folder its job first moves the run's folder aside to (--rerun-mismatched/-failed)."""
    run: object  # the GridRun
    state: State
    note: str = ""
    planned: object = None  # the run's Args
    command: list = field(default_factory=list)
    move_aside: str | None = None  # "mismatched" or "failed"


def plan_run(run, planned, command, live=None, rerun_mismatched=False, rerun_failed=False, dry_run=False):
    """The run's state, in this order: running (`live`: a description, or None); done or mismatched (the folder
    against the plan); diverged or failed 3 times (its attempt record); extend, resume, rerun or new. The
    sweep's planner calls it, and each run's job again when it starts (a requeued job resumes)."""
    folder = RunFolder(RUNS / run.name)
    run_dir = folder.path
    if live is not None:
        return Plan(run, State.RUNNING, live)
    state, note = folder_state(folder, planned)
    if state is State.DONE:
        return Plan(run, state, note)
    if state is State.MISMATCHED:
        if not rerun_mismatched:
            return Plan(run, state, note + " (--rerun-mismatched moves it aside and starts it again)")
        return Plan(run, State.RERUN, f"--rerun-mismatched ({note}), moving {run_dir} to "
                                      f"{folder.aside('mismatched')}", planned, command, "mismatched")
    history, open_ = ledger.read(run.name)
    if open_:  # never reported, and not live: killed together with its job or sweep
        history += ledger.close_lost(run.name, open_.values(), folder.checkpoint_step(), record=not dry_run)
    last, streak = ledger.last_outcome(history), ledger.failure_streak(history)
    if last is not None and last.outcome is ledger.Outcome.DIVERGED or streak >= ledger.MAX_FAILURES:
        diverged = last.outcome is ledger.Outcome.DIVERGED
        why = last.describe() if diverged else f"failed {streak} times, the last: {last.describe()}"
        if not rerun_failed:
            return Plan(run, State.DIVERGED if diverged else State.FAILED,
                        f"{why}; left alone (--rerun-failed starts it again from step 0)")
        moving = f", moving {run_dir} to {folder.aside('failed')}" if run_dir.exists() else ""
        return Plan(run, State.RERUN, f"--rerun-failed after it {why}{moving}", planned, command, "failed")
    if streak:
        note += (f" (failed {'once' if streak == 1 else f'{streak} times'} without progress, the last: "
                 f"{last.describe()}; left alone after {ledger.MAX_FAILURES})")
    if state in (State.EXTEND, State.RESUME):
        # the budget given explicitly: on --resume an absent flag keeps the run's
        given = any(a == "--total-timesteps" or a.startswith("--total-timesteps=") for a in command)
        command = [*command, *([] if given else ["--total-timesteps", str(planned.total_timesteps)]),
                   "--resume", str(run_dir)]
    return Plan(run, state, note.lstrip(), planned, command)
