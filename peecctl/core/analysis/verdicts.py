"""A claim of the paper against the project's numbers: the evidence and a verdict (SPEC 8).

The seed is the unit of replication: each training seed gives one value per metric (its mean
over the held-out episodes). A claim is tested twice, as SPEC 8 asks: on the seeds' values
(Mann-Whitney U, or a Wilcoxon signed-rank test of the seeds' slopes for a trend) and, as the
paper does, on the pooled per-episode values (Mann-Whitney U, or OLS on the pooled episodes);
each family of claims is Benjamini-Hochberg corrected on each of the two (:func:`decide`).

Verdict (:func:`verdict`):

- **reproduced**: the claim's direction, with FDR p < alpha on the seeds' values, or on the
  pooled episodes with every seed in the claim's direction;
- **refuted**: the same rule in the opposite direction;
- **inconclusive**: otherwise; the reason says which test fell short and by how much, or
  that the seeds disagree.

A direction is the sign of an effect: for two groups, of the probability of improvement minus
one half (P(A > B) + 0.5 P(A = B) over seeds, or over pooled episodes); for a trend, of the
slope. With few seeds a seed-level test cannot reach alpha at all (two groups of 3 seeds: the
smallest two-sided Mann-Whitney p is 0.1; of 5: 0.0079), which the reason says.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import scipy.stats

from peecctl.core.analysis.stats import ALPHA, fdr_bh, mann_whitney, ols
from peecctl.core.foundation.errors import UsageError

REPRODUCED = "reproduced"
REFUTED = "refuted"
INCONCLUSIVE = "inconclusive"
VERDICTS = (REPRODUCED, REFUTED, INCONCLUSIVE)
HIGHER, LOWER = 1, -1


@dataclass(frozen=True)
class Evidence:
    """What the project measured for one claim, before the family's FDR correction.

    Attributes:
        claim: the claim's text.
        expected: +1 when the claim says the first group is higher (a trend: the slope is
            positive), -1 lower.
        seed_effect: on the seeds' values: P(A > B) + 0.5 P(A = B) - 0.5 (two groups), or the
            median slope (a trend).
        seed_p: two-sided p of the seed-level test (NaN: not computable).
        pooled_effect: the same on the pooled per-episode values (two groups), the pooled OLS
            slope (a trend).
        pooled_p: two-sided p of the pooled test.
        seed_signs: each seed's own direction (+1, -1 or 0): the sign of A - B of the same seed
            (two groups), of its slope (a trend); empty when the seeds are not paired.
        seed_p_fdr, pooled_p_fdr: set by :func:`decide`.
        is_trend: a trend's evidence (:func:`trend`), not two groups'.
    """

    claim: str
    expected: int
    seed_effect: float
    seed_p: float
    pooled_effect: float
    pooled_p: float
    seed_signs: tuple[int, ...] = ()
    seed_p_fdr: float = math.nan
    pooled_p_fdr: float = math.nan
    is_trend: bool = False

    @property
    def probability_of_improvement(self) -> float:
        """Over seeds, in the claim's direction: P(the claim holds for a random pair of seeds) (two
        groups), or for a random seed (a trend: its slope's sign, a flat slope counting half)."""
        if self.is_trend:
            if not self.seed_signs:
                return math.nan
            return float(np.mean([1.0 if s == self.expected else 0.5 if s == 0 else 0.0 for s in self.seed_signs]))
        return 0.5 + self.expected * self.seed_effect


def _sign(value: float) -> int:
    return 0 if not np.isfinite(value) or value == 0 else (1 if value > 0 else -1)


def _check_expected(expected: int) -> None:
    if expected not in (HIGHER, LOWER):
        raise UsageError(f"expected must be +1 (higher) or -1 (lower), not {expected!r}")


def compare_groups(claim: str, a_seeds: Sequence[float], b_seeds: Sequence[float],
                   a_pooled: Sequence[float], b_pooled: Sequence[float], expected: int, *,
                   paired: bool = True) -> Evidence:
    """Evidence that group A's metric is higher (``expected`` +1) or lower (-1) than group B's.

    ``a_seeds``/``b_seeds``: one value per seed; ``paired``: the i-th seeds belong together (the
    same training seed), so each seed has a direction of its own. ``a_pooled``/``b_pooled``: every
    held-out episode's value of every seed.
    """
    _check_expected(expected)
    seeds = mann_whitney(a_seeds, b_seeds)
    pooled = mann_whitney(a_pooled, b_pooled)
    signs: tuple[int, ...] = ()
    if paired:
        if len(a_seeds) != len(b_seeds):
            raise UsageError(f"paired seeds need as many values on each side ({len(a_seeds)} vs {len(b_seeds)})")
        signs = tuple(_sign(float(a) - float(b)) for a, b in zip(a_seeds, b_seeds, strict=True))
    return Evidence(claim, expected, seeds.prob_improvement - 0.5, seeds.p, pooled.prob_improvement - 0.5, pooled.p,
                    signs)


def trend(claim: str, seed_slopes: Sequence[float], pooled_x: Sequence[float], pooled_y: Sequence[float],
          expected: int) -> Evidence:
    """Evidence that a metric rises (``expected`` +1) or falls (-1) with a parameter.

    ``seed_slopes``: each seed's OLS slope; tested against 0 by a two-sided Wilcoxon signed-rank
    test (NaN with fewer than 2 seeds or all slopes 0). ``pooled_x``/``pooled_y``: every seed's
    (parameter, per-episode value) pairs, regressed by OLS.
    """
    _check_expected(expected)
    slopes = np.asarray(seed_slopes, dtype=float)
    p = math.nan
    if len(slopes) >= 2 and np.any(slopes != 0):
        p = float(scipy.stats.wilcoxon(slopes, alternative="two-sided").pvalue)
    fit = ols(pooled_x, pooled_y)
    return Evidence(claim, expected, float(np.median(slopes)) if len(slopes) else math.nan, p, fit.slope, fit.p_value,
                    tuple(_sign(s) for s in slopes), is_trend=True)


def decide(family: Sequence[Evidence]) -> list[Evidence]:
    """The family with its FDR-adjusted p-values: BH across the family, once on the seed-level
    p-values and once on the pooled ones."""
    seed_fdr = fdr_bh([e.seed_p for e in family])
    pooled_fdr = fdr_bh([e.pooled_p for e in family])
    return [replace(e, seed_p_fdr=float(s), pooled_p_fdr=float(p)) for e, s, p in zip(family, seed_fdr, pooled_fdr,
                                                                                       strict=True)]


def _p(value: float) -> str:
    return "not computable" if not np.isfinite(value) else f"{value:.3g}"


def verdict(evidence: Evidence, alpha: float = ALPHA) -> tuple[str, str]:
    """(verdict, reason) for one claim whose FDR p-values :func:`decide` has set."""
    e = evidence
    seed_dir, pooled_dir = _sign(e.seed_effect), _sign(e.pooled_effect)
    for direction, name in ((e.expected, REPRODUCED), (-e.expected, REFUTED)):
        way = "the claim's direction" if direction == e.expected else "the opposite direction"
        if seed_dir == direction and np.isfinite(e.seed_p_fdr) and e.seed_p_fdr < alpha:
            return name, f"{way} on the seeds' values, FDR p = {_p(e.seed_p_fdr)} < {alpha:g}"
        if (pooled_dir == direction and np.isfinite(e.pooled_p_fdr) and e.pooled_p_fdr < alpha and e.seed_signs
                and all(s == direction for s in e.seed_signs)):
            return name, (f"{way} on the pooled episodes, FDR p = {_p(e.pooled_p_fdr)} < {alpha:g}, and in each of "
                          f"the {len(e.seed_signs)} seeds")
    reasons = []
    if seed_dir == 0:
        reasons.append("no direction on the seeds' values")
    else:
        way = "the claim's direction" if seed_dir == e.expected else "the opposite direction"
        reasons.append(f"seeds: {way}, FDR p = {_p(e.seed_p_fdr)}")
    if pooled_dir == 0:
        reasons.append("no direction on the pooled episodes")
    else:
        way = "the claim's direction" if pooled_dir == e.expected else "the opposite direction"
        reasons.append(f"pooled episodes: {way}, FDR p = {_p(e.pooled_p_fdr)}")
        if np.isfinite(e.pooled_p_fdr) and e.pooled_p_fdr < alpha:
            against = [i for i, s in enumerate(e.seed_signs) if s != pooled_dir]
            verb = "goes" if len(against) == 1 else "go"
            reasons.append(f"but {len(against)} of {len(e.seed_signs)} seeds {verb} another way" if e.seed_signs
                           else "but the seeds are not paired")
    return INCONCLUSIVE, "; ".join(reasons)
