"""Monte-Carlo update bias: Eq. 4, 5, 9, 12, Theorem 2 and Eq. 13 against derived closed forms."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, optimize, special, stats

from theory.bias import (
    TARGETS,
    aeq_bias_curve,
    c4,
    expected_max_std_normal,
    update_bias,
    zero_bias_familiarity,
)
from theory.tables import ORDER_MARGIN, eq5_table, eq9_table

# Known answers must lie within this many Monte-Carlo standard errors.
Z = 4.0
SAMPLES = 20_000

n_critics = st.integers(2, 10)
n_actions = st.integers(1, 12)
sigmas = st.floats(0.05, 5.0)
betas = st.floats(0.05, 1.0)


def assert_within(estimate, expected, stderr=None):
    assert abs(estimate.mean - expected) < Z * (estimate.stderr if stderr is None else stderr)


def test_expected_maximum_and_c4_closed_forms():
    """E[max of n N(0,1)] is 0, 1/sqrt(pi), 3/(2 sqrt(pi)) for n = 1, 2, 3; c4(2) = sqrt(2/pi)."""
    assert expected_max_std_normal(1) == pytest.approx(0.0, abs=1e-12)
    assert expected_max_std_normal(2) == pytest.approx(1 / np.sqrt(np.pi))
    assert expected_max_std_normal(3) == pytest.approx(1.5 / np.sqrt(np.pi))
    assert c4(2) == pytest.approx(np.sqrt(2 / np.pi))
    assert c4(10) == pytest.approx(0.9727, abs=1e-4)


def test_clipped_double_q_with_one_action_is_minus_sigma_over_root_pi():
    """Eq. 5 with one action: E[min of two N(0, sigma^2)] = -sigma / sqrt(pi), times gamma."""
    for target in ("min", "min_of_max"):
        assert_within(update_bias(target, 2, 1, 2.0, gamma=0.9, samples=SAMPLES), -0.9 * 2.0 / np.sqrt(np.pi))


@pytest.mark.parametrize("n", [1, 3, 5])
def test_min_over_critics_is_minus_expected_maximum(n):
    """min of N i.i.d. N(0, sigma^2) has mean -sigma E[max of N N(0,1)] (symmetry)."""
    assert_within(update_bias("min", n, 1, 1.5, gamma=1.0, samples=SAMPLES),
                  -1.5 * expected_max_std_normal(n))


@pytest.mark.parametrize("n_critics_, n_actions_", [(1, 1), (4, 1), (1, 2), (4, 3)])
def test_mean_target_is_the_maximum_of_mean_errors(n_critics_, n_actions_):
    """Eq. 6: the mean of N errors is N(0, sigma^2 / N), so E[Z] = gamma sigma E[max of A] / sqrt(N)
    (0 for one action: the mean alone is unbiased)."""
    expected = 0.99 * 2.0 * expected_max_std_normal(n_actions_) / np.sqrt(n_critics_)
    assert_within(update_bias("mean", n_critics_, n_actions_, 2.0, samples=SAMPLES), expected)


@pytest.mark.parametrize("n", [2, 3, 10])
def test_std_penalty_with_one_action_is_c4(n):
    """Eq. 8 and Eq. 11 with one action: E[ebar - w std] = -w sigma c4(N), w = beta_b (+ beta_s F)."""
    assert_within(update_bias("nf", n, 1, 1.0, beta_b=0.7, gamma=1.0, samples=SAMPLES), -0.7 * c4(n))
    assert_within(update_bias("aeq", n, 1, 1.0, beta_b=0.2, beta_s=0.6, familiarity=0.5, gamma=1.0,
                              samples=SAMPLES), -0.5 * c4(n))


def test_redq_subsets():
    """REDQ with M = N is the min over all critics (same draws); with M = 1 it takes one random
    critic for all actions, whose maximum over A actions has mean sigma E[max of A]."""
    assert update_bias("redq", 5, 3, 1.0, num_min=5, samples=2000) == update_bias("min", 5, 3, 1.0, samples=2000)
    assert_within(update_bias("redq", 5, 4, 1.0, num_min=1, gamma=1.0, samples=SAMPLES),
                  expected_max_std_normal(4))


@settings(max_examples=15, deadline=None)
@given(n_critics, n_actions, sigmas, st.floats(0.1, 1.0), st.integers(0, 1000))
def test_bias_is_linear_in_gamma_and_sigma(n, a, sigma, gamma, seed):
    """Eq. 4: Z_N = gamma (f - Q^pi) with equal true values, so on the same draws E[Z_N] scales
    exactly with gamma and with sigma (every operator is positively homogeneous)."""
    base = update_bias("aeq", n, a, sigma, familiarity=0.3, samples=500, seed=seed)
    scaled = update_bias("aeq", n, a, 2 * sigma, familiarity=0.3, gamma=0.99 * gamma, samples=500, seed=seed)
    assert scaled.mean == pytest.approx(2 * gamma * base.mean, rel=1e-9, abs=1e-12)


@settings(max_examples=15, deadline=None)
@given(n_critics, n_actions, sigmas, st.integers(0, 1000))
def test_printed_eq5_order_never_below_td3_order(n, a, sigma, seed):
    """Minimax inequality: min_i max_a Q^i(a) >= max_a min_i Q^i(a) on every draw, so Eq. 5 as
    printed is at least TD3's clipped target in expectation, with equality for one action."""
    printed = update_bias("min_of_max", n, a, sigma, samples=500, seed=seed).mean
    td3 = update_bias("min", n, a, sigma, samples=500, seed=seed).mean
    assert printed >= td3 - 1e-12
    if a == 1:
        assert printed == pytest.approx(td3)


@settings(max_examples=15, deadline=None)
@given(st.sampled_from(TARGETS), n_critics, n_actions, sigmas, st.integers(0, 1000))
def test_same_seed_same_answer(target, n, a, sigma, seed):
    """Reproducibility: update_bias is a function of its arguments and seed; another seed differs."""
    first = update_bias(target, n, a, sigma, samples=300, seed=seed)
    assert first == update_bias(target, n, a, sigma, samples=300, seed=seed)
    assert first != update_bias(target, n, a, sigma, samples=300, seed=seed + 1)


@settings(max_examples=20, deadline=None)
@given(n_critics, n_actions, sigmas, betas, betas,
       st.lists(st.integers(-30, 30), min_size=2, max_size=6, unique=True), st.integers(0, 1000))
def test_aeq_bias_decreases_in_familiarity(n, a, sigma, beta_b, beta_s, tenths, seed):
    """Eq. 12: the penalty weight beta_b + beta_s F grows with F and the std is positive, so on the
    same draws E[Z_N] strictly decreases in F (and each point matches update_bias)."""
    familiarities = np.sort(tenths) / 10
    means, _ = aeq_bias_curve(n, a, sigma, familiarities, beta_b=beta_b, beta_s=beta_s, samples=400, seed=seed)
    assert np.all(np.diff(means) < 0)
    single = update_bias("aeq", n, a, sigma, beta_b=beta_b, beta_s=beta_s,
                         familiarity=familiarities[0], samples=400, seed=seed)
    assert single.mean == pytest.approx(means[0], rel=1e-9, abs=1e-12)


@settings(max_examples=12, deadline=None, derandomize=True)
@given(n_critics, n_actions, sigmas, betas, betas, st.integers(0, 1000))
def test_zero_bias_at_f0(n, a, sigma, beta_b, beta_s, seed):
    """Theorem 2: E[Z_N](F0) = 0. Exactly on the draws F0 was solved on, and within Z combined
    standard errors on independent draws; F0 lies at or above Eq. 13's bound, and in_unit_interval
    reports whether 0 <= F0 < 1."""
    betas_ = dict(beta_b=beta_b, beta_s=beta_s)
    root = zero_bias_familiarity(n, a, sigma, samples=3000, seed=seed, **betas_)
    same = update_bias("aeq", n, a, sigma, familiarity=root.familiarity, samples=3000, seed=seed, **betas_)
    assert abs(same.mean) < 1e-9 * sigma
    fresh = update_bias("aeq", n, a, sigma, familiarity=root.familiarity, samples=3000, seed=seed + 1, **betas_)
    assert abs(fresh.mean) < Z * np.sqrt(2) * fresh.stderr
    assert root.familiarity >= root.eq13 - Z * root.stderr
    assert root.in_unit_interval == (0 <= root.familiarity < 1)


def independent_f0(n, a, beta_b, beta_s, samples, seed):
    """Theorem 2's F0 and its standard error from normal draws made here, independent of theory.bias:
    the root in F of mean_k max_a (ebar_ka - (beta_b + beta_s F) std_ka), the sample mean and N - 1
    std of N errors per action; the SE by the delta method (per-sample values at the root over the
    slope beta_s mean std_{k, argmax})."""
    errors = np.random.default_rng(seed).standard_normal((samples, a, n))
    ebar, std = errors.mean(axis=2), errors.std(axis=2, ddof=1)
    weight = optimize.brentq(lambda k: (ebar - k * std).max(axis=1).mean(), -20.0, 20.0, xtol=1e-12)
    best = (ebar - weight * std).argmax(axis=1)
    rows = np.arange(samples)
    at_root = ebar[rows, best] - weight * std[rows, best]
    slope = beta_s * std[rows, best].mean()
    return (weight - beta_b) / beta_s, at_root.std(ddof=1) / np.sqrt(samples) / slope


def test_f0_for_one_action_is_the_sample_statistics_ratio():
    """Theorem 2 with one action: E[Z_N](F) = gamma (E[ebar] - (beta_b + beta_s F) E[std]) is linear in
    F, so F0 is the ratio (ebar - beta_b std) / (beta_s std) of the sample statistics (Eq. 13, exact);
    E[ebar] = 0 makes it -beta_b / beta_s in expectation, outside [0, 1): AEQ always underestimates a
    single action. F0 agrees with the root on independent draws made here."""
    n, samples, beta_b, beta_s = 4, 20_000, 0.3, 0.6
    root = zero_bias_familiarity(n, 1, 1.0, beta_b=beta_b, beta_s=beta_s, samples=samples)
    f0, stderr = independent_f0(n, 1, beta_b, beta_s, samples, seed=2023)
    assert abs(root.familiarity - f0) < Z * np.hypot(root.stderr, stderr)
    assert abs(root.familiarity + 0.5) < Z * root.stderr
    assert root.eq13 == pytest.approx(-beta_b / beta_s)
    assert not root.in_unit_interval


def test_f0_does_not_depend_on_sigma():
    """sigma only scales E[Z_N], so F0 on the same draws is the same for every sigma."""
    assert zero_bias_familiarity(10, 8, 0.01, samples=5000).familiarity == pytest.approx(
        zero_bias_familiarity(10, 8, 3.0, samples=5000).familiarity, rel=1e-9)


def expectation(cdf, low=-12.0, high=12.0):
    """E[X] = int_0^inf (1 - G) dx - int_-inf^0 G dx for X with CDF G; beyond +-12 standard units the
    tails of every variable here are below 1e-30."""
    return (integrate.quad(lambda x: 1 - cdf(x), 0, high, limit=200)[0]
            - integrate.quad(cdf, low, 0, limit=200)[0])


def test_many_actions_move_f0_into_the_unit_interval():
    """Theorem 2 and Eq. 13 with N = 10, 16 actions, beta_b = beta_s = 0.5: Eq. 13's bound is
    (E[max of 16 N(0,1)] / (sqrt(10) c4(10)) - 0.5) / 0.5 ~ 0.148 (E[max] as the integral of its CDF
    Phi^16, c4(n) = sqrt(2 / (n - 1)) Gamma(n / 2) / Gamma((n - 1) / 2)); the max over actions lifts
    F0 from -1 (one action) past the bound into [0, 1). F0 agrees with the root on independent draws."""
    n, a, samples = 10, 16, 20_000
    root = zero_bias_familiarity(n, a, 1.0, samples=samples)
    expected_max = expectation(lambda x: special.ndtr(x) ** a)
    c4_ = np.sqrt(2 / (n - 1)) * np.exp(special.gammaln(n / 2) - special.gammaln((n - 1) / 2))
    assert root.eq13 == pytest.approx((expected_max / (np.sqrt(n) * c4_) - 0.5) / 0.5, rel=1e-6)
    f0, stderr = independent_f0(n, a, 0.5, 0.5, samples, seed=2023)
    assert abs(root.familiarity - f0) < Z * np.hypot(root.stderr, stderr)
    assert 0 <= root.eq13 < root.familiarity < 1 and root.in_unit_interval


def clipped_double_q_bias(n_actions, printed_order):
    """E[Z_2] / (gamma sigma) in closed form. TD3's max_a min(e1_a, e2_a): the min of two N(0,1) has
    CDF 1 - (1 - Phi)^2, the max of A of those its A-th power; Eq. 5 as printed, min_i max_a e_ia: each
    critic's max has CDF Phi^A, the min of two 1 - (1 - Phi^A)^2."""
    if printed_order:
        return expectation(lambda x: 1 - (1 - special.ndtr(x) ** n_actions) ** 2)
    return expectation(lambda x: (1 - (1 - special.ndtr(x)) ** 2) ** n_actions)


def test_eq5_table_verdicts_follow_the_closed_form():
    """Eq. 5 (`python -m theory`'s table): each bias column lies within Z standard errors of
    clipped_double_q_bias, and each verdict is that closed form's sign: "holds" where E[Z_2] < 0,
    "stops holding" where the max over actions wins over the min (every row is decidable: |E[Z_2]|
    exceeds 2 ORDER_MARGIN standard errors)."""
    table = eq5_table(quick=True)
    for row in table["rows"]:
        for order, printed in (("max_min", False), ("min_max", True)):
            bias = 0.99 * row["sigma"] * clipped_double_q_bias(row["actions"], printed)
            se = row[f"se_{order}"]
            assert abs(row[f"bias_{order}"] - bias) < Z * se, (row, order, bias)
            assert abs(bias) > 2 * ORDER_MARGIN * se
            assert row[f"verdict_{order}"] == ("holds" if bias < 0 else "stops holding"), (row, order, bias)


def nf_bias(n_critics, n_actions, beta=0.5):
    """E[Z_N] / (gamma sigma) of max_a (ebar_a - beta std_a) in closed form. For Gaussian errors the
    sample mean ~ N(0, 1/N) and the sample std S ~ chi_{N-1} / sqrt(N - 1) are independent, so
    Y_a = ebar_a - beta std_a has CDF G(y) = E_S[Phi(sqrt(N) (y + beta S))] and the max over A actions
    G^A; the integral over S adaptively, the expectation on a fine grid of y (steps of 0.005)."""
    df = n_critics - 1
    y = np.linspace(-10.0, 10.0, 4001)
    chi = stats.chi(df, scale=1 / np.sqrt(df))
    cdf, _ = integrate.quad_vec(lambda s: special.ndtr(np.sqrt(n_critics) * (y + beta * s)) * chi.pdf(s),
                                0.0, np.inf, epsabs=1e-10)
    cdf = np.clip(cdf, 0.0, 1.0) ** n_actions
    up, down = y >= 0, y <= 0  # E[X] = int_0^inf (1 - G^A) dy - int_-inf^0 G^A dy
    return float(integrate.trapezoid(1 - cdf[up], y[up]) - integrate.trapezoid(cdf[down], y[down]))


def test_nf_closed_form_with_one_action_is_c4():
    """nf_bias's integrals reproduce the known one-action answer -beta c4(N) (Eq. 8)."""
    for n in (2, 10):
        assert nf_bias(n, 1) == pytest.approx(-0.5 * c4(n), abs=1e-6)


def test_eq9_table_verdicts_follow_the_closed_form():
    """Eq. 9 (`python -m theory`'s table): with a constant beta the bias is gamma sigma nf_bias (every
    operator is positively homogeneous), so as sigma shrinks 1 -> 0.1 it rises by -0.9 gamma nf_bias:
    "holds" exactly where nf_bias < 0 (one action: -beta c4(N)), "stops holding (falls)" where the max
    over actions makes it positive. Each row is decidable (|rise| > 2 tolerances), its sigma = 1 column
    lies within 2 tolerances (about 5 standard errors) of the closed form, and the sigma = 0.1 column
    is a tenth of it (the same draws)."""
    table = eq9_table(quick=True)
    for row in table["rows"]:
        bias = 0.99 * nf_bias(row["N"], row["actions"], row["beta"])
        assert abs(row["bias_sigma_1"] - bias) < 2 * row["tolerance"], (row, bias)
        assert row["bias_sigma_0.1"] == pytest.approx(0.1 * row["bias_sigma_1"], rel=1e-6)
        assert abs(0.9 * bias) > 2 * row["tolerance"]
        assert row["verdict"] == ("holds" if bias < 0 else "stops holding (falls)"), (row, bias)


def test_std_targets_need_two_critics():
    """Eq. 7's N - 1 denominator needs N >= 2; mean and min are defined from N = 1."""
    for target in ("nf", "aeq"):
        with pytest.raises(ValueError):
            update_bias(target, 1, 3, 1.0, samples=100)
    with pytest.raises(ValueError):
        zero_bias_familiarity(1, 3, 1.0, samples=100)
    update_bias("mean", 1, 3, 1.0, samples=100)
    update_bias("min", 1, 3, 1.0, samples=100)
