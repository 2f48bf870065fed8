"""What a sweep's runs will cost here, for --dry-run: each distinct configuration's step times measured for about
a second on this machine, with the scripts' own agent, buffer and env (benchmarks/speed.py's runners) and the
torch threads each of its jobs will get; each run's expected wall time from its steps left, and the total for
--jobs N; and the warnings of a plan that defeats itself (no checkpoint before the end, too few evaluations)."""
import datetime
import heapq
import time
from dataclasses import asdict

import torch

from aeq_repro.ledger import TO_RUN, State
from aeq_utils.mujoco_warnings import mujoco_warnings_held
from aeq_utils.run_folder import RUNS, SCORE_WINDOW, RunFolder

RANDOM_PROBE_STEPS = 200  # random-phase steps timed per configuration
LEARNING_PROBE_S, LEARNING_PROBE_STEPS = 1.0, 50  # learning steps timed until either is reached, after one untimed
PROBE_BUFFER = 10_000  # the probe's buffer: sample() costs the same at any size (docs/speed.md)
# the fields that do not change a step's cost: runs that differ only in these share one measurement
NOT_COST = {"seed", "run_name", "exp_name", "resume", "total_timesteps", "learning_starts", "checkpoint_frequency",
            "eval_frequency", "eval_episodes", "bias_eval_frequency", "bias_eval_states", "bias_alpha", "track_indices",
            "track_frequency", "save_model", "track", "wandb_project_name", "wandb_entity", "capture_video"}


def step_times(planned, threads):
    """(seconds per random-phase step, seconds per learning-phase step) of the planned Args' configuration, on
    the CPU with `threads` torch threads (the device and threads each job gets; a GPU run is not measured)."""
    from benchmarks.speed import RUNNERS

    fields = {k: v for k, v in asdict(planned).items() if k not in NOT_COST | {"num_q", "buffer_size", "cuda"}}
    runner_class, script_fields = RUNNERS[type(planned).__module__]
    given = {k: fields.pop(k) for k in script_fields}
    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with mujoco_warnings_held():
            runner = runner_class("ensemble", planned.num_q, *given.values(), torch.device("cpu"), planned.seed,
                                  prefill=RANDOM_PROBE_STEPS, buffer_size=min(planned.buffer_size, PROBE_BUFFER),
                                  **fields)
            runner.run(1)  # the first step allocates what the later ones reuse
            steps, start = 0, time.perf_counter()
            while steps < LEARNING_PROBE_STEPS and time.perf_counter() - start < LEARNING_PROBE_S:
                runner.run(1)
                steps += 1
            runner.env.close()
    finally:
        torch.set_num_threads(threads_before)
    return runner.random_step_s, (time.perf_counter() - start) / steps


def steps_left(plan):
    """(random-phase steps, learning-phase steps) that the plan's run has still to take."""
    resumed = plan.state in (State.RESUME, State.EXTEND)
    start = (RunFolder(RUNS / plan.run.name).checkpoint_step() or 0) if resumed else 0
    total, starts = plan.planned.total_timesteps, plan.planned.learning_starts
    return max(starts - start, 0), total - max(start, starts)


def seconds(s):
    return str(datetime.timedelta(seconds=round(s)))


def makespan(durations, slots):
    """The wall time of running `durations` in order, `slots` at a time, each started as a slot frees (as the
    local executor does)."""
    ends = [0.0] * min(slots, len(durations) or 1)
    for d in durations:
        heapq.heappush(ends, heapq.heappop(ends) + d)
    return max(ends)


def estimate(plans, threads):
    """{run name: (expected seconds, what it is made of)} of the plans that run, measured once per configuration."""
    measured, expected = {}, {}
    for p in (p for p in plans if p.state in TO_RUN):
        config = (p.run.script, p.run.env_id, *sorted((k, repr(v)) for k, v in asdict(p.planned).items()
                                                      if k not in NOT_COST))
        if config not in measured:
            measured[config] = step_times(p.planned, threads)
        (random_s, learning_s), (random, learning) = measured[config], steps_left(p)
        expected[p.run.name] = (random * random_s + learning * learning_s,
                                f"{random} random steps at {random_s * 1e3:.2f} ms, {learning} learning steps at "
                                f"{learning_s * 1e3:.1f} ms")
    return expected


def warnings(plans, checkpoint_frequency):
    """One line per kind of plan that defeats itself: no checkpoint before a run ends, or fewer evaluations than
    the score averages."""
    runs = [p.planned for p in plans if p.state in TO_RUN]
    lines = []
    if short := sorted({a.total_timesteps for a in runs if a.total_timesteps <= checkpoint_frequency}):
        lines.append(f"--checkpoint-frequency {checkpoint_frequency} is not below the budget of "
                     f"{len([a for a in runs if a.total_timesteps in short])} run(s) (--total-timesteps "
                     f"{', '.join(map(str, short))}): they write no checkpoint before their end, so a stop loses "
                     "them whole")
    few = sorted({(a.total_timesteps // a.eval_frequency, a.eval_frequency, a.total_timesteps) for a in runs
                  if a.total_timesteps // a.eval_frequency < SCORE_WINDOW})
    for count, every, total in few:
        lines.append(f"--eval-frequency {every} gives {count} evaluations in {total} steps, and the score averages "
                     f"the last {SCORE_WINDOW}: --eval-frequency {total // SCORE_WINDOW} or less gives {SCORE_WINDOW}")
    return lines
