"""Statistics on per-episode metric values: bootstrap intervals, Mann-Whitney U with FDR, OLS, IQM.

SPEC section 6: models are compared by two-sided Mann-Whitney U tests on per-episode values
(outcome indicators for the P_ metrics), p-values Benjamini-Hochberg corrected across all
tests of one table; sensitivity is an ordinary least-squares slope of a per-episode metric
on a parameter (r_sh, rho), FDR-corrected across models. ``docs/metrics.md`` records which
per-episode series each test uses and every other decision taken here.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pandas as pd
import scipy.stats
import statsmodels.api as sm
from statsmodels.stats.multitest import multipletests

from peecctl.core.analysis.metrics import (
    DEFAULT_WIDTH,
    METRIC_NAMES,
    compute_metrics,
    episode_values,
    metric_spec,
)
from peecctl.core.foundation.errors import UsageError

N_BOOT = 2000
ALPHA = 0.05
_CHUNK_ELEMENTS = 4_000_000  # resampled values held in memory at once by the bootstrap


class Interval(NamedTuple):
    """A confidence interval [low, high]."""

    low: float
    high: float


# -- bootstrap -----------------------------------------------------------------------------


def _rng(seed: int | np.random.Generator) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def _sample(values, what: str) -> np.ndarray:
    array = np.asarray(values, dtype=float).reshape(-1)
    if len(array) == 0:
        raise UsageError(f"{what} is empty: no values to resample")
    if not np.isfinite(array).all():
        raise UsageError(f"{what} holds NaN or infinite values; drop them first")
    return array


def _check_boot(n_boot: int, confidence: float) -> None:
    if not (isinstance(n_boot, (int, np.integer)) and n_boot >= 1):
        raise UsageError(f"n_boot must be a positive integer, got {n_boot!r}")
    if not 0 < confidence < 1:
        raise UsageError(f"confidence must lie in (0, 1), got {confidence!r}")


def _resampled_means(samples: Sequence[np.ndarray], rng: np.random.Generator, n_boot: int) -> list[np.ndarray]:
    """Means of ``n_boot`` resamples (with replacement, same indices for every array): (n_boot,) each.

    The arrays share their length, so paired quantities (P_p and N_Q of one episode) stay paired.
    """
    n = len(samples[0])
    chunk = max(1, _CHUNK_ELEMENTS // n)
    means = [np.empty(n_boot) for _ in samples]
    for start in range(0, n_boot, chunk):
        stop = min(n_boot, start + chunk)
        index = rng.integers(0, n, size=(stop - start, n))  # (chunk, n)
        for out, sample in zip(means, samples, strict=True):
            out[start:stop] = sample[index].mean(axis=1)
    return means


def _percentile_interval(replicates: np.ndarray, confidence: float) -> Interval:
    replicates = replicates[np.isfinite(replicates)]
    if len(replicates) == 0:
        return Interval(math.nan, math.nan)
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(replicates, [tail, 100.0 - tail])
    return Interval(float(low), float(high))


def bootstrap_mean_ci(
    values, *, n_boot: int = N_BOOT, confidence: float = 0.95, seed: int | np.random.Generator = 0
) -> Interval:
    """Percentile bootstrap interval of the mean of ``values`` (episodes resampled with replacement).

    ``seed`` is an int (the same seed gives the same interval) or a NumPy Generator to draw from.
    """
    _check_boot(n_boot, confidence)
    (means,) = _resampled_means([_sample(values, "values")], _rng(seed), n_boot)
    return _percentile_interval(means, confidence)


def bootstrap_diff_ci(
    a, b, *, n_boot: int = N_BOOT, confidence: float = 0.95, seed: int | np.random.Generator = 0
) -> Interval:
    """Percentile bootstrap interval of mean(a) - mean(b), the two samples resampled independently."""
    _check_boot(n_boot, confidence)
    rng = _rng(seed)
    (mean_a,) = _resampled_means([_sample(a, "a")], rng, n_boot)
    (mean_b,) = _resampled_means([_sample(b, "b")], rng, n_boot)
    return _percentile_interval(mean_a - mean_b, confidence)


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denominator != 0, numerator / np.where(denominator != 0, denominator, 1.0), np.nan)


def bootstrap_ratio_ci(
    numerator, denominator, *, n_boot: int = N_BOOT, confidence: float = 0.95,
    seed: int | np.random.Generator = 0,
) -> Interval:
    """Percentile bootstrap interval of mean(numerator) / mean(denominator), e.g. BIAC = mean(P_p) / mean(N_Q).

    Episodes are resampled as pairs. A resample whose mean denominator is 0 (no query drawn)
    has no ratio and is left out of the percentiles.
    """
    _check_boot(n_boot, confidence)
    num, den = _sample(numerator, "numerator"), _sample(denominator, "denominator")
    if len(num) != len(den):
        raise UsageError(f"numerator and denominator differ in length ({len(num)} vs {len(den)})")
    mean_num, mean_den = _resampled_means([num, den], _rng(seed), n_boot)
    return _percentile_interval(_ratio(mean_num, mean_den), confidence)


def bootstrap_ratio_diff_ci(
    numerator_a, denominator_a, numerator_b, denominator_b, *, n_boot: int = N_BOOT,
    confidence: float = 0.95, seed: int | np.random.Generator = 0,
) -> Interval:
    """Percentile bootstrap interval of the difference of two ratios of means (BIAC_a - BIAC_b).

    Each sample's episodes are resampled as pairs, the two samples independently.
    """
    _check_boot(n_boot, confidence)
    rng = _rng(seed)
    ratios = []
    for num, den, label in ((numerator_a, denominator_a, "a"), (numerator_b, denominator_b, "b")):
        num, den = _sample(num, f"numerator_{label}"), _sample(den, f"denominator_{label}")
        if len(num) != len(den):
            raise UsageError(f"numerator_{label} and denominator_{label} differ in length")
        mean_num, mean_den = _resampled_means([num, den], rng, n_boot)
        ratios.append(_ratio(mean_num, mean_den))
    return _percentile_interval(ratios[0] - ratios[1], confidence)


# -- interquartile mean, aggregated over seeds ---------------------------------------------


def iqm(scores) -> float:
    """Interquartile mean: the mean of the middle 50% of all scores (scipy ``trim_mean`` at 0.25).

    ``int(0.25 * n)`` values are cut from each end, as in rliable (Agarwal et al. 2021).
    """
    array = _sample(scores, "scores")
    return float(scipy.stats.trim_mean(array, 0.25))


def stratified_bootstrap_ci(
    scores, statistic: Callable[[np.ndarray], float] = iqm, *, n_boot: int = N_BOOT,
    confidence: float = 0.95, seed: int | np.random.Generator = 0,
) -> Interval:
    """rliable's stratified bootstrap: a percentile interval of ``statistic`` over runs (seeds).

    Args:
        scores: shape (runs,) or (runs, tasks): one score per training run (seed), per task
            (an evaluation condition, a metric set, ...). Runs are resampled with replacement
            independently within each task column, so every task keeps its weight.
        statistic: maps a (runs, tasks) array to a number; default :func:`iqm`, computed for
            all resamples at once (numpy draws an (n_boot, runs, tasks) block of run indices as
            the same stream as n_boot draws of (runs, tasks), so the interval is the same up to
            float rounding).
    """
    _check_boot(n_boot, confidence)
    array = np.asarray(scores, dtype=float)
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2 or array.shape[0] == 0 or array.shape[1] == 0:
        raise UsageError(
            f"scores must have shape (runs,) or (runs, tasks) with runs, tasks >= 1; got {np.shape(scores)}"
        )
    if not np.isfinite(array).all():
        raise UsageError("scores hold NaN or infinite values")
    runs, tasks = array.shape
    rng = _rng(seed)
    replicates = np.empty(n_boot)
    columns = np.arange(tasks)
    if statistic is iqm:  # every resample at once, the same draws as one at a time (see below)
        chunk = max(1, _CHUNK_ELEMENTS // (runs * tasks))
        for start in range(0, n_boot, chunk):
            stop = min(n_boot, start + chunk)
            index = rng.integers(0, runs, size=(stop - start, runs, tasks))
            replicates[start:stop] = _iqm_rows(array[index, columns].reshape(stop - start, -1))
        return _percentile_interval(replicates, confidence)
    for i in range(n_boot):
        index = rng.integers(0, runs, size=(runs, tasks))  # run drawn for each (slot, task)
        replicates[i] = statistic(array[index, columns])
    return _percentile_interval(replicates, confidence)


def _iqm_rows(rows: np.ndarray) -> np.ndarray:
    """:func:`iqm` of each row (``trim_mean`` at 0.25: ``int(0.25 * n)`` cut from each end)."""
    n = rows.shape[1]
    cut = int(0.25 * n)
    return np.sort(rows, axis=1)[:, cut:n - cut].mean(axis=1)


# -- Mann-Whitney U and FDR ---------------------------------------------------------------


class MannWhitney(NamedTuple):
    """A two-sided Mann-Whitney U test of x against y.

    ``u`` is U of x (scipy's statistic); ``prob_improvement`` = U / (n_x n_y) =
    P(X > Y) + 0.5 P(X = Y) for X drawn from x and Y from y.
    """

    u: float
    p: float
    n_x: int
    n_y: int
    prob_improvement: float


def mann_whitney(x, y) -> MannWhitney:
    """Two-sided Mann-Whitney U (``scipy.stats.mannwhitneyu``, its default method and continuity).

    When every value of both samples is the same (e.g. two all-zero indicator series) the
    samples are indistinguishable: U = n_x n_y / 2 and p = 1, whatever the SciPy version.
    """
    x, y = _sample(x, "x"), _sample(y, "y")
    n_x, n_y = len(x), len(y)
    if np.all(x == x[0]) and np.all(y == x[0]):
        u, p = n_x * n_y / 2.0, 1.0
    else:
        result = scipy.stats.mannwhitneyu(x, y, alternative="two-sided")
        u, p = float(result.statistic), float(result.pvalue)
    return MannWhitney(u, p, n_x, n_y, u / (n_x * n_y))


def fdr_bh(p_values) -> np.ndarray:
    """Benjamini-Hochberg adjusted p-values (statsmodels ``multipletests(method="fdr_bh")``).

    NaN entries (comparisons not tested) stay NaN and are not counted in the family.
    """
    p = np.asarray(p_values, dtype=float).reshape(-1)
    out = np.full(len(p), np.nan)
    tested = ~np.isnan(p)
    if tested.any():
        out[tested] = multipletests(p[tested], method="fdr_bh")[1]
    return out


COMPARISON_COLUMNS = (
    "reference", "model", "metric", "n_reference", "n_model", "mean_reference", "mean_model",
    "difference", "relative_difference", "U", "p_raw", "p_fdr", "significant", "prob_improvement",
    "diff_ci_low", "diff_ci_high", "tested", "reason",
)


def _with_fdr(table: pd.DataFrame, alpha: float) -> pd.DataFrame:
    """Insert p_fdr (Benjamini-Hochberg over the table's non-NaN p_raw) and significant after p_raw."""
    table.insert(table.columns.get_loc("p_raw") + 1, "p_fdr", fdr_bh(table["p_raw"]))
    table.insert(table.columns.get_loc("p_fdr") + 1, "significant", (table["p_fdr"] < alpha).to_numpy(dtype=bool))
    return table


def _row_rng(seed: int, model: str, metric: str) -> np.random.Generator:
    # A stream per (model, metric), stable across Python processes (unlike hash()), so one
    # row's interval does not move when models or metrics are added to the table.
    return np.random.default_rng([seed, zlib.crc32(f"{model}\x00{metric}".encode())])


def compare_models(
    episodes: Mapping[str, pd.DataFrame],
    reference: str,
    metrics: Sequence[str] | None = None,
    *,
    width: float = DEFAULT_WIDTH,
    alpha: float = ALPHA,
    n_boot: int = N_BOOT,
    seed: int = 0,
) -> pd.DataFrame:
    """The reference model against each other model, per metric: one table, one FDR family.

    Args:
        episodes: model name -> its per-episode records (see :mod:`peecctl.core.analysis.metrics`);
            the other models' rows come out in this order.
        reference: the model every other one is compared with (SHADOW in the paper).
        metrics: metric names, default all of ``METRIC_NAMES``.
        width: map width W (m) for D_comm.
        alpha: FDR level; ``significant`` is ``p_fdr < alpha``.
        n_boot, seed: the bootstrap of the difference of means.

    Returns one row per (model, metric), columns ``COMPARISON_COLUMNS``: U of the reference's
    values, the raw and Benjamini-Hochberg p-values (the family: every tested row of this
    table), ``prob_improvement`` = P(ref > other) + 0.5 P(tie) = U / (n_ref n_model),
    ``difference`` = mean_reference - mean_model with its bootstrap 95% interval, and the
    paper's ``relative_difference`` (see :func:`relative_difference`). A comparison with an
    empty or undefined side is not tested (``tested`` False, ``reason`` says why, p NaN).
    BIAC has no per-episode values, so it is never tested; its row carries the paired
    bootstrap interval of BIAC_ref - BIAC_model.
    """
    if reference not in episodes:
        raise UsageError(f"reference model {reference!r} is not among the models: {', '.join(episodes)}")
    names = list(METRIC_NAMES if metrics is None else metrics)
    for name in names:
        metric_spec(name)
    results = {model: compute_metrics(frame, width) for model, frame in episodes.items()}
    ref = results[reference]
    rows = []
    for model, other in results.items():
        if model == reference:
            continue
        for name in names:
            a, b = ref[name], other[name]
            row = {
                "reference": reference, "model": model, "metric": name, "n_reference": a.n, "n_model": b.n,
                "mean_reference": a.value, "mean_model": b.value, "difference": a.value - b.value,
                "relative_difference": relative_difference(a.value, b.value), "U": math.nan,
                "p_raw": math.nan, "prob_improvement": math.nan, "diff_ci_low": math.nan,
                "diff_ci_high": math.nan, "tested": False, "reason": None,
            }
            rng = _row_rng(seed, model, name)
            if not (a.defined and b.defined):
                which = reference if not a.defined else model
                row["reason"] = f"{name} undefined for {which}: {(a if not a.defined else b).reason}"
            elif not metric_spec(name).per_episode:
                row["reason"] = (
                    "ratio of means without per-episode values: not tested; the interval is a paired bootstrap"
                )
                ci = bootstrap_ratio_diff_ci(
                    *_biac_parts(episodes[reference]), *_biac_parts(episodes[model]), n_boot=n_boot, seed=rng
                )
                row["diff_ci_low"], row["diff_ci_high"] = ci
            else:
                test = mann_whitney(a.values, b.values)
                ci = bootstrap_diff_ci(a.values, b.values, n_boot=n_boot, seed=rng)
                row.update(U=test.u, p_raw=test.p, prob_improvement=test.prob_improvement,
                           diff_ci_low=ci.low, diff_ci_high=ci.high, tested=True)
            rows.append(row)
    table = pd.DataFrame(rows, columns=[c for c in COMPARISON_COLUMNS if c not in ("p_fdr", "significant")])
    return _with_fdr(table, alpha)


def _biac_parts(frame: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    return frame["pursuer_payoff"].to_numpy(dtype=float), frame["queries"].to_numpy(dtype=float)


# -- relative differences, as the paper writes them ----------------------------------------


def relative_difference(a: float, b: float, base: str = "max") -> float:
    """Signed relative difference of a from b.

    ``base="max"`` (default) is the paper's convention, (a - b) / max(|a|, |b|): every
    percentage it prints follows it (P_win 0.620 vs 0.576 -> +7.1%; P_shot 0.350 vs 0.416 ->
    -15.9%, printed 15.8%; T_len 272.8 vs 320.1 -> -14.8%; C_ratio 0.24 vs 0.15 -> +37.5%).
    ``base="b"`` is the usual (a - b) / |b|. 0 when a == b; NaN when undefined (a NaN input,
    or a zero base).
    """
    if base not in ("max", "b"):
        raise UsageError(f"base must be 'max' or 'b', got {base!r}")
    if a is None or b is None or math.isnan(a) or math.isnan(b):
        return math.nan
    if a == b:
        return 0.0
    denominator = max(abs(a), abs(b)) if base == "max" else abs(b)
    return (a - b) / denominator if denominator != 0 else math.nan


def format_p(p: float) -> str:
    """A p-value as the paper prints it: "0.013" down to 0.001, then "1.85 × 10^-4"; NaN -> "—"."""
    if p is None or math.isnan(p):
        return "—"
    if p >= 0.001:
        return f"{p:.3f}"
    if p == 0:
        return "0"
    mantissa, exponent = f"{p:.2e}".split("e")
    return f"{mantissa} × 10^{int(exponent)}"


def describe_difference(
    metric: str, reference: str, reference_value: float, model: str, model_value: float,
    p_fdr: float | None = None, *, base: str = "max", digits: int = 1,
) -> str:
    """One sentence in the paper's words, e.g. "SHADOW's P_win is 7.1% above Periodic k=40 (FDR p = 0.013)"."""
    rel = relative_difference(reference_value, model_value, base)
    suffix = "" if p_fdr is None or math.isnan(p_fdr) else f" (FDR p = {format_p(p_fdr)})"
    if math.isnan(rel):
        return f"{reference}'s {metric} cannot be compared with {model}'s (undefined){suffix}"
    if rel == 0:
        return f"{reference}'s {metric} equals {model}'s{suffix}"
    percent = f"{abs(rel) * 100:.{digits}f}"
    direction = "above" if rel > 0 else "below"
    return f"{reference}'s {metric} is {percent}% {direction} {model}{suffix}"


def describe_comparison(row: Mapping, *, digits: int = 1) -> str:
    """:func:`describe_difference` for one row of :func:`compare_models` (its FDR p when tested)."""
    p = row["p_fdr"] if row.get("tested") else None
    return describe_difference(
        row["metric"], row["reference"], row["mean_reference"], row["model"], row["mean_model"], p, digits=digits
    )


# -- ordinary least squares (sensitivity analyses) -----------------------------------------


@dataclass(frozen=True)
class Regression:
    """OLS fit y = intercept + slope * x (statsmodels ``OLS`` with a constant).

    ``p_value`` is the two-sided t-test of slope = 0. Fields are NaN, with ``reason``, when
    the fit is undefined (fewer than 3 points, or x constant). A y that does not vary has slope
    0 and an undefined p (statsmodels would return a rounding-noise slope with a spurious p near
    0), so it stays out of an FDR family.
    """

    slope: float
    intercept: float
    slope_se: float
    p_value: float
    r2: float
    n: int
    reason: str | None = None


def ols(x, y) -> Regression:
    """Regress y on x with a constant; pairs with a NaN on either side are dropped first."""
    x = np.asarray(x, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    if len(x) != len(y):
        raise UsageError(f"x and y differ in length ({len(x)} vs {len(y)})")
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    n = len(x)
    if n < 3:
        return Regression(math.nan, math.nan, math.nan, math.nan, math.nan, n, "fewer than 3 points")
    if np.all(x == x[0]):
        return Regression(math.nan, math.nan, math.nan, math.nan, math.nan, n, "x is constant")
    if np.all(y == y[0]):
        return Regression(0.0, float(y[0]), 0.0, math.nan, math.nan, n, "y is constant")
    fit = sm.OLS(y, sm.add_constant(x, has_constant="add")).fit()
    intercept, slope = (float(v) for v in fit.params)
    return Regression(slope, intercept, float(fit.bse[1]), float(fit.pvalues[1]), float(fit.rsquared), n)


REGRESSION_COLUMNS = ("model", "n", "slope", "slope_se", "intercept", "r2", "p_raw", "p_fdr", "significant", "reason")


def regress_models(data: Mapping[str, tuple], *, alpha: float = ALPHA) -> pd.DataFrame:
    """:func:`ols` per model, slopes' p-values Benjamini-Hochberg corrected across the models.

    Args:
        data: model name -> (x, y), e.g. (r_sh of each episode, P_win indicator of each episode).

    Returns one row per model, columns ``REGRESSION_COLUMNS``; undefined fits stay out of the family.
    """
    rows = []
    for model, (x, y) in data.items():
        fit = ols(x, y)
        rows.append({"model": model, "n": fit.n, "slope": fit.slope, "slope_se": fit.slope_se,
                     "intercept": fit.intercept, "r2": fit.r2, "p_raw": fit.p_value, "reason": fit.reason})
    table = pd.DataFrame(rows, columns=[c for c in REGRESSION_COLUMNS if c not in ("p_fdr", "significant")])
    return _with_fdr(table, alpha)


def sensitivity(
    episodes: Mapping[str, pd.DataFrame],
    parameter: str,
    metrics: Sequence[str] = ("P_win",),
    *,
    width: float = DEFAULT_WIDTH,
    alpha: float = ALPHA,
) -> pd.DataFrame:
    """Per-episode OLS of each metric on an episode parameter, for each model; one FDR family.

    Args:
        episodes: model name -> per-episode records, which must hold ``parameter``.
        parameter: an episode column, e.g. ``"shooting_radius"`` (r_sh, m) or ``"speed_ratio"`` (rho).
        metrics: per-episode metrics (not BIAC: regress :func:`metrics_by_bin` output with :func:`ols`).

    Returns columns: model, metric, parameter, then ``REGRESSION_COLUMNS`` after model; the
    Benjamini-Hochberg family is every defined row of the table (models x metrics).
    """
    names = list(metrics)
    for name in names:
        if not metric_spec(name).per_episode:
            raise UsageError(
                f"{name} has no per-episode values; regress peecctl.core.analysis.metrics.metrics_by_bin(...) "
                "per-bin values on the bin mids with ols()"
            )
    rows = []
    for model, frame in episodes.items():
        if parameter not in frame.columns:
            raise UsageError(f"episodes of {model!r} have no column {parameter!r}")
        values = episode_values(frame, width)
        x = pd.to_numeric(frame[parameter], errors="coerce").to_numpy(dtype=float)
        for name in names:
            fit = ols(x, values[name].to_numpy(dtype=float))
            rows.append({"model": model, "metric": name, "parameter": parameter, "n": fit.n,
                         "slope": fit.slope, "slope_se": fit.slope_se, "intercept": fit.intercept,
                         "r2": fit.r2, "p_raw": fit.p_value, "reason": fit.reason})
    columns = ["model", "metric", "parameter", "n", "slope", "slope_se", "intercept", "r2", "p_raw", "reason"]
    table = pd.DataFrame(rows, columns=columns)
    return _with_fdr(table, alpha)
