"""Monte-Carlo update bias of ensemble target operators (Eq. 3-5, 9, 12; Theorem 2, Eq. 13).

Model (Eq. 3): every one of `n_actions` actions has the same true value, taken as 0, and critic i's
estimate of action a is Q^i(a) = e^i_a with e^i_a i.i.d. N(0, sigma^2) over critics and actions.
The update bias (Eq. 4) is Z_N = gamma * (f({Q^i}) - 0), with f one of

- "mean":       max_a mean_i Q^i(a)                                    (Eq. 6, TD3-Mean)
- "min":        max_a min_i Q^i(a)        clipped double Q as TD3 computes it: min at the target action
- "min_of_max": min_i max_a Q^i(a)        Eq. 5 as printed (each critic maximised, then the min)
- "redq":       max_a min_{i in M} Q^i(a) one random subset M of num_min critics per sample, shared by
                                          all actions, since REDQ draws one subset per update
- "nf":         max_a (mean - beta_b * std)                            (Eq. 8 / Eq. 9)
- "aeq":        max_a (mean - (beta_b + beta_s * F) * std)             (Eq. 11 / Eq. 12)

with std the N - 1 sample standard deviation (Eq. 7). Because the true values are equal and every
operator is positively homogeneous, E[Z_N] is exactly proportional to sigma: sigma sets the scale,
never the sign. All operators read the same error draws for a given seed (common random numbers).
"""

from typing import NamedTuple

import numpy as np
from scipy import integrate, optimize, special, stats

TARGETS = ("mean", "min", "min_of_max", "redq", "nf", "aeq")
_STD_TARGETS = ("nf", "aeq")
# Error draws are generated in chunks of about this many numbers to bound memory.
_CHUNK_ELEMENTS = 1 << 21


class BiasEstimate(NamedTuple):
    mean: float
    stderr: float


class ZeroBiasFamiliarity(NamedTuple):
    familiarity: float  # F0 with E[Z_N](F0) = 0 on this seed's draws
    stderr: float  # Monte-Carlo standard error of F0 (delta method)
    in_unit_interval: bool  # 0 <= F0 < 1: familiarity can actually reach zero bias
    eq13: float  # Eq. 13 with expected statistics, see eq13_zero_bias_familiarity


def _check(n_critics, n_actions, sigma, samples, needs_std):
    if n_critics < (2 if needs_std else 1):
        raise ValueError(f"need n_critics >= {2 if needs_std else 1}, got {n_critics}")
    if n_actions < 1 or samples < 2 or not sigma > 0:
        raise ValueError("need n_actions >= 1, samples >= 2 and sigma > 0")


def _error_chunks(n_critics, n_actions, sigma, samples, seed):
    """Yield (errors [chunk, n_actions, n_critics], subset_rng); the errors depend on seed only."""
    error_seed, subset_seed = np.random.SeedSequence(seed).spawn(2)
    error_rng, subset_rng = np.random.default_rng(error_seed), np.random.default_rng(subset_seed)
    chunk = max(1, _CHUNK_ELEMENTS // (n_actions * n_critics))
    for start in range(0, samples, chunk):
        size = min(chunk, samples - start)
        yield sigma * error_rng.standard_normal((size, n_actions, n_critics)), subset_rng


def _mean_and_std(errors):
    """Eq. 6 and Eq. 7 over the critic axis, per sample and action."""
    return errors.mean(axis=-1), errors.std(axis=-1, ddof=1)


def _operator_values(target, errors, subset_rng, beta_b, beta_s, familiarity, num_min):
    if target == "mean":
        return errors.mean(axis=-1).max(axis=-1)
    if target == "min":
        return errors.min(axis=-1).max(axis=-1)
    if target == "min_of_max":
        return errors.max(axis=1).min(axis=-1)
    if target == "redq":
        n_critics = errors.shape[-1]
        subset = np.argsort(subset_rng.random((errors.shape[0], n_critics)), axis=1)[:, :num_min]
        chosen = np.take_along_axis(errors, subset[:, None, :], axis=2)
        return chosen.min(axis=-1).max(axis=-1)
    mean, std = _mean_and_std(errors)
    weight = beta_b if target == "nf" else beta_b + beta_s * familiarity
    return (mean - weight * std).max(axis=-1)


def _monte_carlo(values_of, n_critics, n_actions, sigma, gamma, samples, seed):
    """Mean and standard error over samples of gamma * values_of(errors, subset_rng) (axis 0)."""
    total = total_sq = 0.0
    for errors, subset_rng in _error_chunks(n_critics, n_actions, sigma, samples, seed):
        z = gamma * values_of(errors, subset_rng)
        total = total + z.sum(axis=0)
        total_sq = total_sq + np.square(z).sum(axis=0)
    mean = total / samples
    variance = np.maximum(total_sq / samples - mean**2, 0.0) * samples / (samples - 1)
    return mean, np.sqrt(variance / samples)


def update_bias(target, n_critics, n_actions, sigma, *, beta_b=0.5, beta_s=0.5, familiarity=0.0,
                num_min=2, gamma=0.99, samples=100_000, seed=0):
    """Monte-Carlo E[Z_N] (Eq. 4, 9, 12) of `target` (see the module docstring) and its standard error.

    Returns BiasEstimate(mean, stderr), a tuple. The same seed gives the same answer.
    """
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    _check(n_critics, n_actions, sigma, samples, target in _STD_TARGETS)
    if target == "redq" and not 1 <= num_min <= n_critics:
        raise ValueError(f"need 1 <= num_min <= n_critics, got {num_min}")
    mean, stderr = _monte_carlo(
        lambda errors, subset_rng: _operator_values(
            target, errors, subset_rng, beta_b, beta_s, familiarity, num_min),
        n_critics, n_actions, sigma, gamma, samples, seed,
    )
    return BiasEstimate(float(mean), float(stderr))


def aeq_bias_curve(n_critics, n_actions, sigma, familiarities, *, beta_b=0.5, beta_s=0.5, gamma=0.99,
                   samples=100_000, seed=0):
    """E[Z_N] of "aeq" (Eq. 12) at each of `familiarities`, all on the same draws as update_bias.

    Returns (means, stderrs), arrays shaped like familiarities; entry j equals
    update_bias("aeq", ..., familiarity=familiarities[j], seed=seed) up to rounding.
    """
    _check(n_critics, n_actions, sigma, samples, needs_std=True)
    weights = beta_b + beta_s * np.asarray(familiarities, dtype=float).reshape(-1)

    def values_of(errors, _):
        mean, std = _mean_and_std(errors)
        return (mean[..., None] - weights * std[..., None]).max(axis=1)

    mean, stderr = _monte_carlo(values_of, n_critics, n_actions, sigma, gamma, samples, seed)
    shape = np.shape(familiarities)
    return mean.reshape(shape), stderr.reshape(shape)


def expected_max_std_normal(n):
    """E[max of n i.i.d. N(0, 1)] = integral of x * n * phi(x) * Phi(x)^(n-1) dx (0 for n = 1)."""
    value, _ = integrate.quad(
        lambda x: x * n * stats.norm.pdf(x) * stats.norm.cdf(x) ** (n - 1), -np.inf, np.inf
    )
    return value


def c4(n):
    """E[sample std with N - 1 denominator] / sigma for n Gaussian draws."""
    return float(np.sqrt(2.0 / (n - 1)) * np.exp(special.gammaln(n / 2) - special.gammaln((n - 1) / 2)))


def eq13_zero_bias_familiarity(n_critics, n_actions, beta_b=0.5, beta_s=0.5):
    """Eq. 13, F0 ~ (ebar - beta_b * sigma(e)) / (beta_s * sigma(e)), with expected statistics.

    The max over actions acts on the mean term, so ebar is read as E[max_a ebar_a]
    = sigma * E[max of n_actions N(0,1)] / sqrt(N) and sigma(e) as E[std] = sigma * c4(N); sigma
    cancels. For one action this is exactly -beta_b / beta_s. For Gaussian errors it is a lower
    bound on the true F0: with a* = argmax_a ebar_a, max_a (ebar_a - k std_a) >= ebar_a* - k std_a*,
    and std_a* is independent of a* (sample mean and std of Gaussians are independent), so
    E[Z_N] >= gamma * (E[max_a ebar_a] - k E[std]) for every penalty weight k.
    """
    ratio = expected_max_std_normal(n_actions) / (np.sqrt(n_critics) * c4(n_critics))
    return float((ratio - beta_b) / beta_s)


def zero_bias_familiarity(n_critics, n_actions, sigma, *, beta_b=0.5, beta_s=0.5, samples=100_000,
                          seed=0):
    """F0 with E[Z_N](F0) = 0 for "aeq" (Theorem 2), solved on fixed draws (common random numbers).

    On fixed draws the estimate mean_k max_a (ebar_ka - (beta_b + beta_s F) std_ka) is continuous
    and strictly decreasing in F over the whole real line, so its root is unique; it is found with
    brentq in the penalty weight k = beta_b + beta_s F after widening a bracket. The draws are those
    update_bias uses for the same seed, so update_bias("aeq", familiarity=F0, seed=seed) is 0 up to
    the solver tolerance. gamma > 0 only scales E[Z_N] and does not move F0.
    """
    _check(n_critics, n_actions, sigma, samples, needs_std=True)
    if not beta_s > 0:
        raise ValueError("beta_s must be > 0 for familiarity to move the bias")
    means, stds = [], []
    for errors, _ in _error_chunks(n_critics, n_actions, sigma, samples, seed):
        mean, std = _mean_and_std(errors)
        means.append(mean)
        stds.append(std)
    mean, std = np.concatenate(means), np.concatenate(stds)

    def mean_bias(weight):
        return (mean - weight * std).max(axis=1).mean()

    low, high, width = beta_b - 1.0, beta_b + 1.0, 1.0
    while mean_bias(low) < 0:
        width *= 2
        low -= width
    while mean_bias(high) > 0:
        width *= 2
        high += width
    weight = optimize.brentq(mean_bias, low, high, xtol=1e-12, rtol=1e-12)
    f0 = (weight - beta_b) / beta_s

    # Delta method: Var(F0) = Var(mean bias at the root) / (d mean bias / dF)^2.
    penalised = mean - weight * std
    best = penalised.argmax(axis=1)
    per_sample = penalised[np.arange(samples), best]
    slope = beta_s * std[np.arange(samples), best].mean()
    stderr = per_sample.std(ddof=1) / np.sqrt(samples) / slope
    return ZeroBiasFamiliarity(
        float(f0), float(stderr), bool(0.0 <= f0 < 1.0),
        eq13_zero_bias_familiarity(n_critics, n_actions, beta_b, beta_s),
    )
