"""The tables `python -m theory` prints: each row a setting, what was measured, the tolerance, a verdict.

A table is a dict {"title", "columns", "rows"} with each row a dict keyed by column, so the same
object prints as text and dumps as JSON. `quick=True` shrinks the sample sizes and buffers (for the
tests) but keeps every table's rows and columns.
"""

import numpy as np

from theory import bias, familiarity

# Familiarity checks allow a drop of E[F] or a deviation of E[c] of this many standard errors
# (about 20 checkpoints per tracked transition, so a Bonferroni-style margin).
Z_TOLERANCE = 4.0
# Orderings and signs need a margin of this many standard errors to count as established.
ORDER_MARGIN = 3.0

THEOREM1_SETTINGS = (
    # Fig. 4's regime scaled down: the buffer never fills within the run.
    dict(capacity=10_000, batch_size=32, learning_starts=0, steps=10_000,
         tracked=(0, 1000, 2000, 3000, 4000)),
    # The buffer fills at step 999; transitions from 1000 on enter a full buffer.
    dict(capacity=1000, batch_size=32, learning_starts=0, steps=5000,
         tracked=(0, 500, 1000, 2000, 3000)),
    # Sampling starts late, as in the authors' code (random steps first).
    dict(capacity=2000, batch_size=32, learning_starts=500, steps=6000,
         tracked=(0, 250, 499, 1000, 2000)),
)

_THEOREM2_SETTINGS = (
    # (n_critics, n_actions, sigma, beta_b, beta_s)
    (2, 1, 1.0, 0.5, 0.5), (2, 4, 1.0, 0.5, 0.5), (2, 16, 1.0, 0.5, 0.5),
    (10, 1, 1.0, 0.5, 0.5), (10, 4, 1.0, 0.5, 0.5), (10, 16, 1.0, 0.5, 0.5),
    (10, 16, 0.1, 0.5, 0.5), (10, 64, 1.0, 0.5, 0.5), (10, 4, 1.0, 0.1, 0.5),
)

_EQ5_SETTINGS = ((1, 1.0), (2, 1.0), (3, 1.0), (4, 1.0), (10, 1.0), (10, 0.1), (10, 10.0), (100, 1.0))

_EQ9_SETTINGS = ((10, 1), (10, 10), (10, 30), (2, 1), (2, 4))
_EQ9_SIGMAS = (1.0, 0.3, 0.1)


def _shrink(setting):
    """The quick version of a Theorem 1 setting: every length divided by 5."""
    return dict(setting, capacity=setting["capacity"] // 5, steps=setting["steps"] // 5,
                learning_starts=setting["learning_starts"] // 5,
                tracked=tuple(i // 5 for i in setting["tracked"]))


def _ordering(values, labels):
    """Means over runs of values [runs, k] and whether they decrease left to right.

    Consecutive columns are compared by the paired per-run difference; a gap counts only beyond
    ORDER_MARGIN standard errors. Returns (means, verdict).
    """
    means = [float(np.nanmean(values[:, j])) for j in range(values.shape[1])]
    for j in range(values.shape[1] - 1):
        diff = values[:, j] - values[:, j + 1]
        diff = diff[~np.isnan(diff)]
        if diff.size < 2 or diff.mean() <= ORDER_MARGIN * diff.std(ddof=1) / np.sqrt(diff.size):
            return means, f"stops holding ({labels[j]} vs {labels[j + 1]})"
    return means, "holds"


def _theorem1_rows(setting, runs):
    tracked = np.array(setting["tracked"])
    capacity, steps = setting["capacity"], setting["steps"]
    familiarity_runs, count_runs = familiarity.simulate_familiarity(
        capacity, setting["batch_size"], steps, tracked, setting["learning_starts"], runs=runs)
    base = dict(capacity=capacity, batch=setting["batch_size"], start=setting["learning_starts"],
                steps=steps, runs=runs)
    rows = []

    low, high = float(np.nanmin(familiarity_runs)), float(np.nanmax(familiarity_runs))
    rows.append(dict(base, claim="0 <= F < 1", measured=[low, high], tolerance="exact",
                     verdict="holds" if 0.0 <= low and high < 1.0 else "fails"))

    worst = familiarity.worst_drop_of_mean(familiarity_runs)
    rows.append(dict(base, claim="E[F_i] non-decreasing (worst z)", measured=worst,
                     tolerance=f"z >= -{Z_TOLERANCE:g}",
                     verdict="holds" if worst >= -Z_TOLERANCE else "fails"))

    expected, variance = familiarity.expected_count(
        capacity, setting["batch_size"], steps, tracked, setting["learning_starts"])
    last = np.minimum(tracked + capacity - 1, steps - 1)
    grid = np.linspace(tracked, last, 20).round().astype(int)  # [checkpoint, tracked]
    columns = np.arange(tracked.size)
    simulated = np.nanmean(count_runs[:, columns, grid], axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):  # no draws yet: variance 0
        z = (simulated - expected[columns, grid]) / np.sqrt(variance[columns, grid] / runs)
    worst_z = float(np.nanmax(np.abs(np.where(variance[columns, grid] > 0, z, 0.0))))
    rows.append(dict(base, claim="E[c_i] = closed form (max |z|)", measured=worst_z,
                     tolerance=f"|z| <= {Z_TOLERANCE:g}",
                     verdict="holds" if worst_z <= Z_TOLERANCE else "fails"))

    labels = [str(i) for i in tracked]
    end_of_life = familiarity_runs[:, columns, last]
    means, verdict = _ordering(end_of_life, labels)
    rows.append(dict(base, claim="earlier ends higher: E[F] at end of life/run, i = "
                     + ", ".join(labels), measured=means,
                     tolerance=f"gaps > {ORDER_MARGIN:g} SE", verdict=verdict))

    age = int((last - tracked).min()) // 2
    same_age = familiarity_runs[:, columns, tracked + age]
    means, verdict = _ordering(same_age, labels)
    rows.append(dict(base, claim=f"earlier faster: E[F] at age {age}", measured=means,
                     tolerance=f"gaps > {ORDER_MARGIN:g} SE", verdict=verdict))
    return rows


def theorem1_table(quick=False):
    """Theorem 1 (0 <= F < 1, E[F] non-decreasing), the count's closed form and Fig. 4's ordering."""
    settings = [_shrink(s) for s in THEOREM1_SETTINGS] if quick else THEOREM1_SETTINGS
    runs = 40 if quick else 200
    rows = [row for setting in settings for row in _theorem1_rows(setting, runs)]
    return dict(title="Theorem 1 and Fig. 4: Eq. 10 familiarity in a FIFO buffer",
                columns=["capacity", "batch", "start", "steps", "runs", "claim", "measured",
                         "tolerance", "verdict"],
                rows=rows)


def theorem2_table(quick=False):
    """Theorem 2: F0 with zero AEQ bias, its Eq. 13 approximation, and the bias around it."""
    samples = 5000 if quick else 100_000
    rows = []
    for n_critics, n_actions, sigma, beta_b, beta_s in _THEOREM2_SETTINGS:
        betas = dict(beta_b=beta_b, beta_s=beta_s)
        root = bias.zero_bias_familiarity(n_critics, n_actions, sigma, samples=samples, seed=0,
                                          **betas)
        # Independent draws (seed 1) test the root found on seed 0's draws.
        familiarities = np.array([0.0, root.familiarity, 1.0])
        z, se = bias.aeq_bias_curve(n_critics, n_actions, sigma, familiarities, samples=samples,
                                    seed=1, **betas)
        at_zero, at_root, at_one = z
        slope = at_one - at_zero  # secant over [0, 1]: converts F0's error into a bias error
        tolerance = ORDER_MARGIN * float(np.hypot(se[1], slope * root.stderr))
        order = np.argsort(familiarities)
        problems = []
        if abs(at_root) > tolerance:
            problems.append("bias at F0 not 0")
        if not np.all(np.diff(z[order]) < 0):
            problems.append("not decreasing in F")
        if (at_zero > 0 > at_one) != root.in_unit_interval:
            problems.append("sign change on [0,1) disagrees with F0")
        if root.familiarity < root.eq13 - ORDER_MARGIN * root.stderr:
            problems.append("below the Eq. 13 bound")
        rows.append(dict(N=n_critics, actions=n_actions, sigma=sigma, beta_b=beta_b, beta_s=beta_s,
                         F0=root.familiarity, F0_se=root.stderr, eq13_F0=root.eq13,
                         F0_in_0_1=root.in_unit_interval, bias_F_0=at_zero, bias_F0=at_root,
                         bias_F_1=at_one, tolerance=tolerance,
                         verdict="holds" if not problems else "fails: " + "; ".join(problems)))
    return dict(title="Theorem 2 and Eq. 13: familiarity F0 with zero AEQ bias (Eq. 12), "
                      f"{samples} samples, bias columns on independent draws",
                columns=["N", "actions", "sigma", "beta_b", "beta_s", "F0", "F0_se", "eq13_F0",
                         "F0_in_0_1", "bias_F_0", "bias_F0", "bias_F_1", "tolerance", "verdict"],
                rows=rows)


def _sign_verdict(estimate):
    if estimate.mean < -ORDER_MARGIN * estimate.stderr:
        return "holds"
    if estimate.mean > ORDER_MARGIN * estimate.stderr:
        return "stops holding"
    return "undecided"


def eq5_table(quick=False):
    """Eq. 5: clipped double Q (N = 2) underestimates, in TD3's order and in Eq. 5's printed order."""
    samples = 5000 if quick else 100_000
    rows = []
    for n_actions, sigma in _EQ5_SETTINGS:
        td3 = bias.update_bias("min", 2, n_actions, sigma, samples=samples)
        printed = bias.update_bias("min_of_max", 2, n_actions, sigma, samples=samples)
        rows.append(dict(N=2, actions=n_actions, sigma=sigma, bias_max_min=td3.mean,
                         se_max_min=td3.stderr, bias_min_max=printed.mean,
                         se_min_max=printed.stderr, tolerance=f"{ORDER_MARGIN:g} SE",
                         verdict_max_min=_sign_verdict(td3), verdict_min_max=_sign_verdict(printed)))
    return dict(title="Eq. 5: E[Z_2] < 0 for clipped double Q (max_a min_i as TD3; min_i max_a as "
                      f"printed), gamma 0.99, {samples} samples",
                columns=["N", "actions", "sigma", "bias_max_min", "se_max_min", "bias_min_max",
                         "se_min_max", "tolerance", "verdict_max_min", "verdict_min_max"],
                rows=rows)


def eq9_table(quick=False):
    """Eq. 9: with a constant beta the bias rises as the critics' spread sigma shrinks."""
    samples = 5000 if quick else 100_000
    rows = []
    for n_critics, n_actions in _EQ9_SETTINGS:
        estimates = [bias.update_bias("nf", n_critics, n_actions, sigma, beta_b=0.5, samples=samples)
                     for sigma in _EQ9_SIGMAS]
        # Same seed, so the draws are the same up to the factor sigma: the rise's SE follows.
        rise = estimates[-1].mean - estimates[0].mean
        tolerance = ORDER_MARGIN * abs(estimates[0].stderr - estimates[-1].stderr)
        verdict = ("holds" if rise > tolerance else
                   "stops holding (falls)" if rise < -tolerance else "undecided")
        row = dict(N=n_critics, actions=n_actions, beta=0.5)
        row.update({f"bias_sigma_{sigma:g}": e.mean for sigma, e in zip(_EQ9_SIGMAS, estimates)})
        row.update(rise=rise, tolerance=tolerance, verdict=verdict)
        rows.append(row)
    return dict(title="Eq. 9: constant-beta penalty (NF, beta 0.5): bias as sigma shrinks "
                      f"{_EQ9_SIGMAS[0]:g} -> {_EQ9_SIGMAS[-1]:g}, gamma 0.99, {samples} samples",
                columns=["N", "actions", "beta"] + [f"bias_sigma_{s:g}" for s in _EQ9_SIGMAS]
                        + ["rise", "tolerance", "verdict"],
                rows=rows)


def all_tables(quick=False):
    return [theorem1_table(quick), theorem2_table(quick), eq5_table(quick), eq9_table(quick)]


def _cell(value):
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return ", ".join(f"{v:.3g}" for v in value)
    return str(value)


def format_table(table):
    """Plain aligned text: the title, a header line, one line per row."""
    cells = [[_cell(row[c]) for c in table["columns"]] for row in table["rows"]]
    widths = [max(len(c), *(len(r[k]) for r in cells)) for k, c in enumerate(table["columns"])]
    lines = [table["title"], "  ".join(c.ljust(w) for c, w in zip(table["columns"], widths))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in cells]
    return "\n".join(line.rstrip() for line in lines)
