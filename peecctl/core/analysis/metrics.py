"""The paper's evaluation metrics, computed from per-episode records alone (SPEC section 6).

Input is one row per evaluation episode, as the store holds it (``Store.episodes``):

============================  =====================================================  ========
column                        meaning                                                needed
============================  =====================================================  ========
``outcome``                   ``"capture"`` | ``"shot"`` | ``"timeout"``             always
``length``                    T_f, steps played (int >= 1)                           always
``queries``                   N_Q, queries the pursuer made (0 <= N_Q <= T_f)       always
``query_steps``               step index of each query, strictly increasing          C_gap
``query_distances``           pursuer-evader distance (m) at each query              D_comm
``pursuer_payoff``            P_p, undiscounted sum of r_p with alpha_Q = 0          BIAC
``steering_cost_pursuer``     per-step mean steering cost |u_p|/U of the episode     S_P
``steering_cost_evader``      per-step mean steering cost |u_e|/U of the episode     S_E
============================  =====================================================  ========

An optional column that is absent, or null in every row, was not recorded: the metrics that
need it are *undefined* (with that reason), never 0. A column null in only some rows is
refused, since a metric over the remaining episodes would silently be over another set.

Every metric is a :class:`MetricValue`: the mean, the number of episodes it is taken over,
the standard deviation of the per-episode values (ddof = 0), the 95% half-width
1.96 * std / sqrt(n) (for the P_ metrics this is the Wald interval 1.96 * sqrt(p(1-p)/n) of
SPEC section 6), and the per-episode values themselves. ``docs/metrics.md`` records every
decision taken here.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from peecctl.core.foundation.config import GameConfig
from peecctl.core.foundation.errors import UsageError
from peecctl.core.simulation.game import OUTCOME_NAMES

Z95 = 1.96  # SPEC section 6: the paper's "±" is 1.96 * standard error
DEFAULT_WIDTH = GameConfig().width  # W (m); pass config.game.width when it differs
OUTCOMES = tuple(name for name in OUTCOME_NAMES.values() if name is not None)
UNDEFINED = "—"  # how an undefined metric is printed

END_STATE, COMMUNICATION, EFFICIENCY = "End-State Outcomes", "Communication Strategy", "Behavioral Efficiency"
GROUPS = (END_STATE, COMMUNICATION, EFFICIENCY)  # the column groups of the paper's Table 1


@dataclass(frozen=True)
class MetricSpec:
    """One metric of the paper's Table 1.

    ``per_episode`` is False for BIAC, a ratio of two means, which has no per-episode value;
    ``proportion`` marks the P_ metrics (means of 0/1 outcome indicators).
    """

    name: str
    group: str
    symbol: str  # the paper's LaTeX symbol
    description: str
    proportion: bool = False
    per_episode: bool = True


METRICS: tuple[MetricSpec, ...] = (
    MetricSpec("P_win", END_STATE, r"$P_{\text{win}}$",
               "fraction of episodes the pursuer captures the evader", proportion=True),
    MetricSpec("P_shot", END_STATE, r"$P_{\text{shot}}$",
               "fraction of episodes the pursuer is shot", proportion=True),
    MetricSpec("P_timeout", END_STATE, r"$P_{\text{timeout}}$",
               "fraction of episodes that time out (the evader escapes)", proportion=True),
    MetricSpec("C_ratio", COMMUNICATION, r"$C_{\text{ratio}}$",
               "mean over episodes of N_Q / T_f, the fraction of steps with a query"),
    MetricSpec("C_gap", COMMUNICATION, r"$C_{\text{gap}}$",
               "mean over episodes with N_Q >= 2 of the mean gap (steps) between consecutive queries"),
    MetricSpec("D_comm", COMMUNICATION, r"$D_{\text{comm}}$",
               "mean over episodes with N_Q >= 1 of the distance at the last query, divided by W"),
    MetricSpec("BIAC", COMMUNICATION, r"$\BIAC$",
               "mean pursuer payoff P_p over mean number of queries N_Q", per_episode=False),
    MetricSpec("T_len", EFFICIENCY, r"$T_{len}$", "mean episode length T_f (steps)"),
    MetricSpec("S_P", EFFICIENCY, r"$\bar{S}_P$", "mean over episodes of the pursuer's per-step mean steering cost"),
    MetricSpec("S_E", EFFICIENCY, r"$\bar{S}_E$", "mean over episodes of the evader's per-step mean steering cost"),
)
METRIC_NAMES: tuple[str, ...] = tuple(m.name for m in METRICS)
METRIC_GROUPS: dict[str, tuple[str, ...]] = {g: tuple(m.name for m in METRICS if m.group == g) for g in GROUPS}
PER_EPISODE_METRICS: tuple[str, ...] = tuple(m.name for m in METRICS if m.per_episode)
_SPECS = {m.name: m for m in METRICS}

# Optional input columns and the metrics that need them.
_OPTIONAL_INPUTS = {
    "query_steps": ("C_gap",),
    "query_distances": ("D_comm",),
    "pursuer_payoff": ("BIAC",),
    "steering_cost_pursuer": ("S_P",),
    "steering_cost_evader": ("S_E",),
}
_REQUIRED_INPUTS = ("outcome", "length", "queries")


def metric_spec(name: str) -> MetricSpec:
    """The :class:`MetricSpec` called ``name``; a :class:`UsageError` naming the known ones otherwise."""
    try:
        return _SPECS[name]
    except KeyError:
        raise UsageError(f"unknown metric {name!r}; known: {', '.join(METRIC_NAMES)}") from None


@dataclass(frozen=True)
class MetricValue:
    """One metric of one set of episodes.

    Attributes:
        name: the metric (one of ``METRIC_NAMES``).
        value: its mean; NaN when undefined.
        n: the number of episodes it is taken over (all episodes for P_, C_ratio, T_len, S_,
            BIAC; those with N_Q >= 2 for C_gap; N_Q >= 1 for D_comm); 0 when undefined.
        std: standard deviation (ddof = 0) of the per-episode values; for BIAC, of its
            delta-method linearisation (P_p - BIAC * N_Q) / mean(N_Q). NaN when undefined.
        ci95: half-width of the 95% normal interval, 1.96 * std / sqrt(n); NaN when n < 2
            (one episode gives no estimate of spread) or undefined.
        values: the per-episode values the mean is taken over, shape (n,), float; empty for
            BIAC, which has none, and when undefined.
        defined: False when the metric cannot be computed from these episodes.
        reason: why it is undefined (None when defined).
    """

    name: str
    value: float
    n: int
    std: float
    ci95: float
    values: np.ndarray = field(repr=False, compare=False)
    defined: bool = True
    reason: str | None = None

    @property
    def se(self) -> float:
        """Standard error std / sqrt(n)."""
        return self.ci95 / Z95

    @property
    def ci_low(self) -> float:
        return self.value - self.ci95

    @property
    def ci_high(self) -> float:
        return self.value + self.ci95

    def display(self, digits: int | None = None) -> str:
        """``"0.620 ± 0.043"``, or ``"—"`` when undefined; see :func:`format_metric`."""
        return format_metric(self, digits)

    def as_dict(self, include_values: bool = False) -> dict:
        """Plain JSON-ready fields (NaN as None); the per-episode values only when asked."""
        out = {
            "name": self.name,
            "value": _json_float(self.value),
            "n": self.n,
            "std": _json_float(self.std),
            "ci95": _json_float(self.ci95),
            "defined": self.defined,
            "reason": self.reason,
        }
        if include_values:
            out["values"] = [float(v) for v in self.values]
        return out


def _json_float(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def undefined(name: str, reason: str) -> MetricValue:
    """A metric that these episodes do not define (NaN value, n = 0, ``defined=False``)."""
    return MetricValue(name, math.nan, 0, math.nan, math.nan, np.empty(0), defined=False, reason=reason)


def _mean(values: np.ndarray) -> float:
    # fsum is exactly rounded, so the same episodes in any order give the same number.
    return math.fsum(values) / len(values)


def _mean_metric(name: str, values: np.ndarray, empty_reason: str) -> MetricValue:
    n = len(values)
    if n == 0:
        return undefined(name, empty_reason)
    mean = _mean(values)
    if _SPECS[name].proportion:
        # The Wald standard deviation sqrt(p(1-p)) equals the ddof=0 std of the 0/1 indicators;
        # written out so that SPEC's example (0.620 over 500 -> 0.0425) is exact.
        std = math.sqrt(max(mean * (1.0 - mean), 0.0))
    else:
        std = float(values.std(ddof=0))
    ci95 = Z95 * std / math.sqrt(n) if n >= 2 else math.nan
    return MetricValue(name, mean, n, std, ci95, values)


def _biac(payoff: np.ndarray, queries: np.ndarray) -> MetricValue:
    n = len(payoff)
    if n == 0:
        return undefined("BIAC", "no episodes")
    mean_queries = _mean(queries)
    if mean_queries == 0.0:
        return undefined("BIAC", "mean N_Q = 0: the pursuer never queried")
    value = _mean(payoff) / mean_queries
    # Delta method for a ratio of means R = mean(Y) / mean(X): the per-episode linearisation
    # (Y_i - R X_i) / mean(X) has mean 0 and Var(R) ~ Var(linearisation) / n.
    linearised = (payoff - value * queries) / mean_queries
    std = float(np.sqrt(np.mean(linearised**2)))
    ci95 = Z95 * std / math.sqrt(n) if n >= 2 else math.nan
    return MetricValue("BIAC", value, n, std, ci95, np.empty(0))


# -- parsing the episode records -----------------------------------------------------------


@dataclass(frozen=True)
class _Parsed:
    values: pd.DataFrame  # one column per per-episode metric, NaN where an episode does not enter
    queries: np.ndarray  # (N,) N_Q
    payoff: np.ndarray | None  # (N,) P_p, None when not recorded
    unrecorded: dict[str, str]  # metric -> why its input is missing


def _recorded(episodes: pd.DataFrame, column: str) -> bool:
    return column in episodes.columns and len(episodes) > 0 and not episodes[column].isna().all()


def _numeric(episodes: pd.DataFrame, column: str) -> np.ndarray:
    try:
        values = pd.to_numeric(episodes[column], errors="raise").to_numpy(dtype=float)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"episode column {column!r} must be numeric ({exc})") from None
    missing = np.flatnonzero(~np.isfinite(values))
    if len(missing):
        raise UsageError(
            f"episode column {column!r} is missing or not finite in {len(missing)} of {len(values)} "
            f"episodes (first at row {missing[0]}); record it for every episode or for none"
        )
    return values


def _integers(episodes: pd.DataFrame, column: str, low: int) -> np.ndarray:
    values = _numeric(episodes, column)
    bad = np.flatnonzero((values != np.round(values)) | (values < low))
    if len(bad):
        raise UsageError(
            f"episode column {column!r} must hold integers >= {low}; row {bad[0]} has {values[bad[0]]!r}"
        )
    return values.astype(np.int64)


def _lists(episodes: pd.DataFrame, column: str, queries: np.ndarray) -> list[np.ndarray]:
    """Each episode's list in ``column`` as a float array of length N_Q (null = empty)."""
    out = []
    for row, (entry, n_queries) in enumerate(zip(episodes[column], queries, strict=True)):
        if entry is None or (pd.api.types.is_scalar(entry) and pd.isna(entry)):
            array = np.empty(0)
        else:
            array = np.asarray(entry, dtype=float).reshape(-1)
        if len(array) != n_queries:
            raise UsageError(
                f"episode row {row}: {column!r} has {len(array)} entries but queries (N_Q) = {n_queries}"
            )
        if not np.isfinite(array).all():
            raise UsageError(f"episode row {row}: {column!r} holds a value that is not finite")
        out.append(array)
    return out


def _parse(episodes: pd.DataFrame, width: float) -> _Parsed:
    if not isinstance(episodes, pd.DataFrame):
        raise UsageError(f"episodes must be a pandas DataFrame, got {type(episodes).__name__}")
    if isinstance(width, bool) or not (isinstance(width, numbers.Real) and math.isfinite(width) and width > 0):
        raise UsageError(f"map width W must be a positive number of metres, got {width!r}")
    absent = [c for c in _REQUIRED_INPUTS if c not in episodes.columns]
    if absent:
        raise UsageError(f"episode records lack column(s) {', '.join(absent)}; needed: {', '.join(_REQUIRED_INPUTS)}")
    episodes = episodes.reset_index(drop=True)
    n = len(episodes)

    outcome = episodes["outcome"]
    bad = ~outcome.isin(OUTCOMES)
    if bad.any():
        row = int(np.flatnonzero(bad.to_numpy())[0])
        raise UsageError(f"episode row {row}: outcome {outcome.iloc[row]!r} must be one of {', '.join(OUTCOMES)}")
    length = _integers(episodes, "length", low=1)
    queries = _integers(episodes, "queries", low=0)
    over = np.flatnonzero(queries > length)
    if len(over):
        raise UsageError(
            f"episode row {over[0]}: queries (N_Q = {queries[over[0]]}) exceed the length "
            f"(T_f = {length[over[0]]}); at most one query per step"
        )

    values = pd.DataFrame(index=pd.RangeIndex(n), columns=list(PER_EPISODE_METRICS), dtype=float)
    values["P_win"] = (outcome == "capture").to_numpy(dtype=float)
    values["P_shot"] = (outcome == "shot").to_numpy(dtype=float)
    values["P_timeout"] = (outcome == "timeout").to_numpy(dtype=float)
    values["C_ratio"] = queries / length
    values["T_len"] = length.astype(float)

    unrecorded: dict[str, str] = {}
    for column, needing in _OPTIONAL_INPUTS.items():
        if not _recorded(episodes, column):
            for metric in needing:
                unrecorded[metric] = f"{column!r} not recorded" if n else "no episodes"

    if "C_gap" not in unrecorded:
        gaps = np.full(n, np.nan)
        for row, steps in enumerate(_lists(episodes, "query_steps", queries)):
            if len(steps) and ((steps != np.round(steps)).any() or steps[0] < 0 or steps[-1] > length[row]):
                raise UsageError(f"episode row {row}: query_steps must be step indices in [0, T_f = {length[row]}]")
            if (np.diff(steps) <= 0).any():
                raise UsageError(f"episode row {row}: query_steps must be strictly increasing (one query per step)")
            if len(steps) >= 2:
                # The mean of consecutive gaps telescopes to (last - first) / (N_Q - 1).
                gaps[row] = np.diff(steps).mean()
        values["C_gap"] = gaps
    if "D_comm" not in unrecorded:
        last = np.full(n, np.nan)
        for row, distances in enumerate(_lists(episodes, "query_distances", queries)):
            if (distances < 0).any():
                raise UsageError(f"episode row {row}: query_distances must be >= 0 m")
            if len(distances):
                last[row] = distances[-1] / width
        values["D_comm"] = last
    for metric, column in (("S_P", "steering_cost_pursuer"), ("S_E", "steering_cost_evader")):
        if metric not in unrecorded:
            values[metric] = _numeric(episodes, column)
    payoff = None if "BIAC" in unrecorded else _numeric(episodes, "pursuer_payoff")
    return _Parsed(values, queries.astype(float), payoff, unrecorded)


_EMPTY_REASONS = {
    "C_gap": "no episode with N_Q >= 2 (no gap between queries)",
    "D_comm": "no episode with a query (N_Q >= 1)",
}


def episode_values(episodes: pd.DataFrame, width: float = DEFAULT_WIDTH) -> pd.DataFrame:
    """The per-episode value of every per-episode metric, aligned with ``episodes``' rows.

    Columns ``PER_EPISODE_METRICS`` (BIAC has no per-episode value): the 0/1 outcome
    indicators, N_Q/T_f, the mean query gap (NaN unless N_Q >= 2), the last query distance / W
    (NaN unless N_Q >= 1), T_f and the two steering costs. A metric whose input was not
    recorded is NaN throughout. The index is ``episodes``' index, so other columns of the
    episodes (``shooting_radius``, ``speed_ratio``) line up for regressions.
    """
    parsed = _parse(episodes, width)
    values = parsed.values.copy()
    values.index = episodes.index
    return values


def compute_metrics(episodes: pd.DataFrame, width: float = DEFAULT_WIDTH) -> dict[str, MetricValue]:
    """Every metric of SPEC section 6 over one set of episodes, keyed and ordered as ``METRIC_NAMES``.

    Args:
        episodes: one row per episode (columns in this module's docstring).
        width: map width W in metres (``config.game.width``), the unit of D_comm.

    Raises:
        UsageError: a required column is absent, or a value is impossible (unknown outcome,
            T_f < 1, N_Q > T_f, lists whose length is not N_Q, partly recorded columns).
    """
    parsed = _parse(episodes, width)
    n = len(parsed.values)
    out: dict[str, MetricValue] = {}
    for spec in METRICS:
        name = spec.name
        if name in parsed.unrecorded:
            out[name] = undefined(name, parsed.unrecorded[name])
        elif n == 0:
            out[name] = undefined(name, "no episodes")
        elif name == "BIAC":
            out[name] = _biac(parsed.payoff, parsed.queries)
        else:
            column = parsed.values[name].to_numpy()
            out[name] = _mean_metric(name, column[~np.isnan(column)], _EMPTY_REASONS.get(name, "no episodes"))
    return out


def metrics_by_bin(
    episodes: pd.DataFrame,
    column: str,
    bins: int | Sequence[float] = 5,
    width: float = DEFAULT_WIDTH,
    metrics: Sequence[str] | None = None,
) -> pd.DataFrame:
    """The metrics of the episodes in each bin of a per-episode parameter, as a tidy frame.

    For sensitivity plots and for regressing a metric without per-episode values (BIAC) on
    a parameter: bin ``column`` (e.g. ``"shooting_radius"``, ``"speed_ratio"``) into ``bins``
    equal-width bins over its observed range, or at the given edges (right-closed, the
    lowest edge included), compute the metrics per bin, and regress ``value`` on ``mid``.

    Returns columns: bin (0-based), low, high, mid, episodes, metric, value, n, ci95, defined.
    """
    names = list(METRIC_NAMES if metrics is None else metrics)
    for name in names:
        metric_spec(name)
    if column not in episodes.columns:
        raise UsageError(f"episode records have no column {column!r} to bin on")
    x = _numeric(episodes, column)
    if isinstance(bins, int):
        if bins < 1:
            raise UsageError(f"bins must be >= 1, got {bins}")
        if len(x) == 0 or x.min() == x.max():
            raise UsageError(f"{column!r} takes a single value (or there are no episodes); give bin edges")
        edges = np.linspace(x.min(), x.max(), bins + 1)
    else:
        edges = np.asarray(bins, dtype=float)
        if edges.ndim != 1 or len(edges) < 2 or (np.diff(edges) <= 0).any():
            raise UsageError("bin edges must be an increasing sequence of at least two numbers")
    codes = pd.cut(x, edges, labels=False, include_lowest=True)
    rows = []
    for b in range(len(edges) - 1):
        members = episodes.iloc[np.flatnonzero(codes == b)]
        result = compute_metrics(members, width)
        low, high = float(edges[b]), float(edges[b + 1])
        for name in names:
            mv = result[name]
            rows.append({
                "bin": b, "low": low, "high": high, "mid": (low + high) / 2, "episodes": len(members),
                "metric": name, "value": mv.value, "n": mv.n, "ci95": mv.ci95, "defined": mv.defined,
            })
    columns = ["bin", "low", "high", "mid", "episodes", "metric", "value", "n", "ci95", "defined"]
    return pd.DataFrame(rows, columns=columns)


# -- display -------------------------------------------------------------------------------


def format_value(x: float, digits: int | None = None) -> str:
    """A number as the paper prints it: four significant digits, at most three decimals.

    0.62 -> "0.620", 272.83 -> "272.8", 29.421 -> "29.42", 648.09 -> "648.1"; ``digits`` fixes
    the number of decimals instead. NaN -> "—".
    """
    if x is None or math.isnan(x):
        return UNDEFINED
    if digits is None:
        magnitude = math.floor(math.log10(abs(x))) if x != 0 else 0
        digits = min(3, max(0, 3 - magnitude))
    return f"{x:.{digits}f}"


def format_metric(metric: MetricValue, digits: int | None = None) -> str:
    """``"value ± ci95"`` in the paper's style (see :func:`format_value`); ``"—"`` when undefined.

    The half-width is rounded, not truncated: SPEC's 0.620 over 500 episodes prints as
    ``"0.620 ± 0.043"`` (0.04255), where the paper printed 0.042.
    """
    if not metric.defined:
        return UNDEFINED
    return f"{format_value(metric.value, digits)} ± {format_value(metric.ci95, digits)}"


def metrics_frame(results: Mapping[str, Mapping[str, MetricValue]], digits: int | None = None) -> pd.DataFrame:
    """Several models' metrics as one tidy frame, a row per (model, metric) in Table 1 order.

    Args:
        results: model name -> the :func:`compute_metrics` of its episodes, in the row order wanted.
        digits: decimals of the ``display`` column (None: the paper's style).

    Returns columns: model, group, metric, value, ci95, ci_low, ci_high, std, n, defined,
    reason, display.
    """
    rows = []
    for model, metrics in results.items():
        for spec in METRICS:
            if spec.name not in metrics:
                continue
            mv = metrics[spec.name]
            rows.append({
                "model": model, "group": spec.group, "metric": spec.name, "value": mv.value,
                "ci95": mv.ci95, "ci_low": mv.ci_low, "ci_high": mv.ci_high, "std": mv.std, "n": mv.n,
                "defined": mv.defined, "reason": mv.reason, "display": format_metric(mv, digits),
            })
    columns = ["model", "group", "metric", "value", "ci95", "ci_low", "ci_high", "std", "n", "defined",
               "reason", "display"]
    return pd.DataFrame(rows, columns=columns)


def metrics_table(results: Mapping[str, Mapping[str, MetricValue]], digits: int | None = None) -> pd.DataFrame:
    """The paper's Table 1 layout: a row per model, columns (group, metric), cells "0.620 ± 0.043"."""
    tidy = metrics_frame(results, digits)
    if tidy.empty:
        return pd.DataFrame()
    table = tidy.pivot(index="model", columns=["group", "metric"], values="display")
    order = [(s.group, s.name) for s in METRICS if (s.group, s.name) in table.columns]
    table = table.reindex(index=list(dict.fromkeys(tidy["model"])), columns=pd.MultiIndex.from_tuples(order))
    return table
