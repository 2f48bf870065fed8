"""scripts/sweep.py's command line (tyro, Slurm's settings nested as Hydra's submitit launcher has them) and the
planning of one call; execute.py runs what it planned."""
import sys
from dataclasses import dataclass, field, fields
from typing import Literal

from aeq_repro import live
from aeq_repro.execute import run_plans
from aeq_repro.grid import VARIANTS, expand
from aeq_repro.plan import plan_run, planned_args
from aeq_utils.errors import UsageError
from aeq_utils.flags import flag, parse_flags


@dataclass
class Slurm:
    partition: str | None = None  # the partition
    timeout_min: int = 1440  # each job's time limit in minutes; a run that reaches it is requeued and resumes
    cpus_per_task: int = 1  # cores (and torch threads) per run
    gpus_per_node: int = 0  # GPUs per run
    array_parallelism: int | None = None  # at most this many runs of the array at once
    signal_delay_s: int = 120  # submitit signals a job this long before its limit (> the 90 s a checkpoint takes)
    max_num_timeout: int = 20  # time-limit requeues per run: a 2M-step run may need several


@dataclass
class Sweep:
    """Runs a grid of training runs (env ids x seeds x the paper's rows), locally or as a Slurm job array.

    Each run (runs/{env_id}__{row}__{seed}) gets a state from its folder against the plan, and the same command
    again does what it says (--dry-run prints them; docs/reproducing.md explains them). The budget and the
    scripts' other flags go after --, to every run: `python scripts/sweep.py --table 1 -- --total-timesteps 100000`.
    A flag a script lacks, a value its check_args refuses or a flag of a run's identity stops the sweep first.

    Exit status: 0 nothing left that this command can do; 1 a run failed or diverged, or bad input; 2 a bad flag
    after --; 74 a full disk stopped it; 75 runs stopped, not started or still on Slurm (rerun the command)."""
    table: str | None = None  # the paper's table: 1, 2 or 3
    fig: str | None = None  # the paper's figure: 8 (beta_b and beta_s on HalfCheetah)
    script: str | None = None  # aeq_td3.py or aeq_sac.py, with --variants and --env-ids
    env_ids: tuple[str, ...] = ()  # environments (with --table/--fig: instead of the paper's)
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)  # seeds
    variants: tuple[str, ...] = ()  # the paper's row names (with --table/--fig: a subset of its rows)
    checkpoint_frequency: int = 50_000  # each run writes its checkpoint every this many steps
    dry_run: bool = False  # print each run's state, why, and its command; run nothing
    rerun_mismatched: bool = False  # move mismatched runs aside (runs/NAME.mismatched-N) and run them again
    rerun_failed: bool = False  # move diverged and given-up runs aside (runs/NAME.failed-N), run them from step 0
    executor: Literal["local", "slurm"] = "local"
    jobs: int = 1  # local: runs at once; each gets cores / jobs threads
    status_every: float = 300.0  # print every running run's step, total and ETA this often, in seconds (0: never)
    wait: bool = True  # slurm: follow the runs until they end (--no-wait: submit and return, exit 75)
    slurm: Slurm = field(default_factory=Slurm)


Sweep.__doc__ += "\n\n    Rows (--variants): " + ", ".join(VARIANTS) + "."


def check(o):
    for name, value in (("jobs", o.jobs), ("checkpoint-frequency", o.checkpoint_frequency),
                        ("slurm.cpus-per-task", o.slurm.cpus_per_task), ("slurm.timeout-min", o.slurm.timeout_min),
                        ("slurm.array-parallelism", o.slurm.array_parallelism or 1)):
        if value <= 0:
            raise UsageError(f"--{name} must be positive, got {value}")
    if o.slurm.gpus_per_node < 0 or o.status_every < 0:
        raise UsageError("--slurm.gpus-per-node and --status-every must not be negative")
    if o.executor == "local":
        used = [f"--slurm.{flag(f.name)[2:]}" for f in fields(Slurm) if getattr(o.slurm, f.name) != f.default]
        if used or not o.wait:
            raise UsageError(f"{(used or ['--no-wait'])[0]} is for --executor slurm")


def prepare(argv, locks):
    """(the options, the flags after --, each run's Plan, the paper's rows not run); UsageError on bad input."""
    k = argv.index("--") if "--" in argv else len(argv)
    o, extra = parse_flags(Sweep, argv[:k]), argv[k + 1:]
    check(o)
    runs, not_run = expand(o.table, o.fig, o.script, o.env_ids, o.variants, o.seeds)
    planned = planned_args(runs, o.checkpoint_frequency, extra, {flag(f.name) for f in fields(Sweep)})
    names = [r.name for r in runs]
    running = live.live_jobs(names, locks.take(names, o.dry_run), o.dry_run)
    return o, extra, [plan_run(r, planned[r.name], r.command(o.checkpoint_frequency, extra), running.get(r.name),
                               o.rerun_mismatched, o.rerun_failed, o.dry_run) for r in runs], not_run


def main(argv=None):
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    locks = live.Locks()
    try:
        o, extra, plans, not_run = prepare(argv, locks)
        return run_plans(o, plans, not_run, extra, locks)
    except UsageError as e:  # bad input, or an executor that cannot start (no srun, sacct failing)
        print(e.lines(), file=sys.stderr)
        sys.exit(e.exit_code)
    finally:
        locks.release()
