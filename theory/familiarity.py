"""Eq. 10 familiarity in a simulated FIFO replay buffer (Theorem 1, Section 5.3 / Fig. 4).

Step convention, used by the simulation and by the closed forms alike. Steps are numbered
t = 0, 1, ..., steps - 1 and transition i is the one stored at step t = i. At step t:

1. transition t enters the buffer (slot t mod capacity), evicting transition t - capacity;
2. if t >= learning_starts, batch_size rows are drawn uniformly with replacement from the
   min(t + 1, capacity) stored transitions, the new one included (Algorithm 1 stores, then samples);
3. every draw adds 1 to its row's count c (a row drawn twice gets +2), and c_max, the largest count
   ever reached (kept after eviction), is updated from the drawn rows;
4. F is recorded after the increments: F_i(t) = (c_i(t) - 1) / c_max(t) (Eq. 10).

So transition i lives in the buffer at steps i .. i + capacity - 1, and F_i(t) is defined at those
steps once c_i(t) >= 1; elsewhere it is NaN.
"""

import numpy as np

# Uniform draws are generated for several steps at once, about this many numbers per call.
_DRAWS_PER_BLOCK = 1 << 20


def _check_setting(capacity, batch_size, steps, tracked, learning_starts):
    if capacity < 1 or batch_size < 1 or steps < 1 or learning_starts < 0:
        raise ValueError("capacity, batch_size and steps must be >= 1 and learning_starts >= 0")
    tracked = np.asarray(tracked, dtype=np.int64).reshape(-1)
    if tracked.size and (tracked.min() < 0 or tracked.max() >= steps):
        raise ValueError("tracked transitions must be entry steps in [0, steps)")
    return tracked


def _lifetime_mask(capacity, steps, tracked):
    """[len(tracked), steps]: True where transition i is in the buffer (i <= t < i + capacity)."""
    t = np.arange(steps)
    return (t >= tracked[:, None]) & (t < tracked[:, None] + capacity)


def simulate_familiarity(capacity, batch_size, steps, tracked, learning_starts=0, runs=1, seed=0):
    """Simulate `runs` independent buffers and record the tracked transitions' F and count.

    Returns (familiarity, count), both float arrays [runs, len(tracked), steps]. count is c_i(t)
    while transition i is in the buffer and NaN outside its lifetime; familiarity is Eq. 10's F,
    NaN also while c_i = 0. Time O(steps * runs * batch_size) in numpy, with one Python iteration
    per step; memory O(runs * (capacity + len(tracked) * steps)).
    """
    tracked = _check_setting(capacity, batch_size, steps, tracked, learning_starts)
    rng = np.random.default_rng(seed)
    counts = np.zeros(runs * capacity, dtype=np.int64)  # run r's slot s at r * capacity + s
    run_offset = (np.arange(runs) * capacity)[:, None]
    c_max = np.zeros(runs, dtype=np.int64)
    tracked_slots = run_offset + tracked % capacity
    tracked_count = np.zeros((steps, runs, tracked.size), dtype=np.int64)
    c_max_at = np.zeros((steps, runs), dtype=np.int64)

    block = max(1, _DRAWS_PER_BLOCK // (runs * batch_size))
    uniforms = None
    for t in range(steps):
        counts[run_offset[:, 0] + t % capacity] = 0
        if t >= learning_starts:
            k = (t - learning_starts) % block
            if k == 0:
                uniforms = rng.random((block, runs, batch_size))
            drawn = run_offset + (uniforms[k] * min(t + 1, capacity)).astype(np.int64)
            np.add.at(counts, drawn.ravel(), 1)
            np.maximum(c_max, counts[drawn].max(axis=1), out=c_max)
        tracked_count[t] = counts[tracked_slots]
        c_max_at[t] = c_max

    count = tracked_count.transpose(1, 2, 0).astype(float)
    count[:, ~_lifetime_mask(capacity, steps, tracked)] = np.nan
    with np.errstate(invalid="ignore", divide="ignore"):
        familiarity = (count - 1.0) / c_max_at.T[:, None, :]
    familiarity[~(count >= 1)] = np.nan
    return familiarity, count


def familiarity_trajectories(capacity, batch_size, steps, tracked, learning_starts=0, seed=0):
    """F of the tracked transitions in one simulated buffer, [len(tracked), steps] (NaN where undefined).

    `tracked` are entry steps; see the module docstring for the step convention.
    """
    familiarity, _ = simulate_familiarity(
        capacity, batch_size, steps, tracked, learning_starts, runs=1, seed=seed
    )
    return familiarity[0]


def _per_step_draw_probability(capacity, steps, learning_starts):
    """Chance that one draw at step u picks a given stored transition: 1 / min(u + 1, capacity)."""
    u = np.arange(steps)
    return np.where(u >= learning_starts, 1.0 / np.minimum(u + 1, capacity), 0.0)


def expected_count(capacity, batch_size, steps, tracked, learning_starts=0):
    """Closed-form E[c_i(t)] and Var[c_i(t)] under uniform sampling, each [len(tracked), steps].

    With q_u = 1 / min(u + 1, capacity) the chance that one draw at step u hits a stored
    transition, the count is a sum of independent Bernoulli(q_u) draws, batch_size per sampling
    step u in i .. t (u >= learning_starts):
        E[c_i(t)]   = batch_size * sum_u q_u,
        Var[c_i(t)] = batch_size * sum_u q_u (1 - q_u).
    NaN outside the transition's lifetime.
    """
    tracked = _check_setting(capacity, batch_size, steps, tracked, learning_starts)
    q = _per_step_draw_probability(capacity, steps, learning_starts)
    mean_upto = np.concatenate([[0.0], np.cumsum(batch_size * q)])
    var_upto = np.concatenate([[0.0], np.cumsum(batch_size * q * (1.0 - q))])
    t = np.arange(steps)
    mean = mean_upto[t + 1][None, :] - mean_upto[tracked][:, None]
    var = var_upto[t + 1][None, :] - var_upto[tracked][:, None]
    alive = _lifetime_mask(capacity, steps, tracked)
    mean[~alive] = np.nan
    var[~alive] = np.nan
    return mean, var


def expected_final_count(capacity, batch_size, entry, learning_starts=0):
    """E[c_i] at eviction (step i + capacity - 1): batch_size * sum of q_u over the lifetime.

    Without a learning start it is batch_size * (H_C - H_i + i / C) for i < C (H the harmonic
    numbers): strictly decreasing in i, so earlier transitions end higher, and batch_size for every
    i >= C - 1, so once the buffer is full all transitions end equal.
    """
    entry = np.asarray(entry, dtype=np.int64)
    last = entry + capacity - 1
    mean, _ = expected_count(capacity, batch_size, int(last.max()) + 1, entry, learning_starts)
    return mean[np.arange(entry.size), last]


def worst_drop_of_mean(familiarity, checkpoints=20):
    """Smallest standardised change of E[F_i] between consecutive checkpoints of each lifetime.

    familiarity is [runs, len(tracked), steps] as from simulate_familiarity. For each tracked
    transition, `checkpoints` evenly spaced steps from the first to the last step where any run has
    F defined are compared in order. Over the runs where F is defined at the earlier checkpoint,
    z = mean(F(t2) - F(t1)) / its standard error, paired across runs so the shared c_max noise
    cancels. Theorem 1 predicts z >= 0 up to noise. Returns min z over all pairs (z = 0 where all
    differences of a pair are zero; NaN where no pair has data).
    """
    n_tracked = familiarity.shape[1]
    worst = np.nan
    for j in range(n_tracked):
        defined = np.flatnonzero(~np.isnan(familiarity[:, j, :]).all(axis=0))
        if defined.size < 2:
            continue
        grid = np.unique(np.linspace(defined[0], defined[-1], checkpoints).round().astype(int))
        before, after = familiarity[:, j, grid[:-1]], familiarity[:, j, grid[1:]]
        diff = np.where(np.isnan(before), np.nan, after - before)
        n = (~np.isnan(diff)).sum(axis=0)
        usable = n >= 2
        if not usable.any():
            continue
        mean = np.nanmean(diff[:, usable], axis=0)
        se = np.nanstd(diff[:, usable], axis=0, ddof=1) / np.sqrt(n[usable])
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(se > 0, mean / se, np.where(mean < 0, -np.inf, 0.0))
        worst = float(np.fmin(worst, z.min()))
    return worst
