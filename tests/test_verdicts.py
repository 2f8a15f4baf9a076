"""SPEC 8's verdict rules on hand-made per-seed values (peecctl.core.analysis.verdicts)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from peecctl.core.analysis.verdicts import (
    HIGHER,
    INCONCLUSIVE,
    LOWER,
    REFUTED,
    REPRODUCED,
    compare_groups,
    decide,
    trend,
    verdict,
)
from peecctl.core.foundation.errors import UsageError


def episodes(rate: float, n: int = 500, seed: int = 0) -> np.ndarray:
    """n win indicators with exactly round(rate * n) wins, shuffled."""
    wins = np.zeros(n)
    wins[: round(rate * n)] = 1
    return np.random.default_rng(seed).permutation(wins)


def pooled(rates):
    return np.concatenate([episodes(r, seed=i) for i, r in enumerate(rates)])


def judge(*evidence):
    return [verdict(e) for e in decide(list(evidence))]


def test_five_separated_seeds_reproduce_on_the_seeds_values():
    a, b = [0.60, 0.62, 0.58, 0.65, 0.61], [0.40, 0.42, 0.45, 0.39, 0.41]
    e = compare_groups("A beats B", a, b, pooled(a), pooled(b), HIGHER)
    assert e.seed_p == pytest.approx(2 / 252)  # the exact two-sided p of 5 vs 5 fully separated
    assert e.probability_of_improvement == 1.0
    ((name, reason),) = judge(e)
    assert name == REPRODUCED and "seeds' values" in reason


def test_three_seeds_reproduce_only_through_the_pooled_episodes_when_every_seed_agrees():
    a, b = [0.60, 0.62, 0.58], [0.40, 0.42, 0.45]
    e = compare_groups("A beats B", a, b, pooled(a), pooled(b), HIGHER)
    assert e.seed_p == pytest.approx(0.1)  # 3 vs 3 cannot go below 0.1
    assert e.seed_signs == (1, 1, 1)
    ((name, reason),) = judge(e)
    assert name == REPRODUCED and "pooled episodes" in reason and "each of the 3 seeds" in reason


def test_a_seed_against_the_pooled_direction_makes_it_inconclusive():
    a, b = [0.70, 0.72, 0.40], [0.40, 0.42, 0.45]  # seed 2: A below B
    e = compare_groups("A beats B", a, b, pooled(a), pooled(b), HIGHER)
    ((name, reason),) = judge(e)
    assert e.seed_signs == (1, 1, -1)
    assert name == INCONCLUSIVE and "1 of 3 seeds goes another way" in reason


def test_the_opposite_direction_significant_refutes():
    a, b = [0.30, 0.32, 0.28, 0.31, 0.29], [0.50, 0.52, 0.55, 0.49, 0.51]
    e = compare_groups("A beats B", a, b, pooled(a), pooled(b), HIGHER)
    ((name, reason),) = judge(e)
    assert name == REFUTED and "opposite direction" in reason
    # the same numbers read as "A is lower" reproduce
    e = compare_groups("A is below B", a, b, pooled(a), pooled(b), LOWER)
    assert judge(e)[0][0] == REPRODUCED


def test_equal_groups_are_inconclusive():
    a = [0.5, 0.5, 0.5]
    e = compare_groups("A beats B", a, a, pooled(a), pooled(a), HIGHER)
    ((name, reason),) = judge(e)
    assert name == INCONCLUSIVE and "no direction" in reason


def test_the_fdr_correction_spans_the_family():
    strong_a, strong_b = [0.60, 0.62, 0.58, 0.65, 0.61], [0.40, 0.42, 0.45, 0.39, 0.41]
    # alone p = 0.0317 on the seeds (one overlap); beside 4 other claims BH lifts it above 0.05
    weak_a, weak_b = [0.50, 0.52, 0.48, 0.55, 0.44], [0.40, 0.42, 0.45, 0.39, 0.46]
    weak = compare_groups("weak", weak_a, weak_b, [0.0, 1.0], [0.0, 1.0], HIGHER, paired=False)
    assert weak.seed_p == pytest.approx(0.0317, abs=1e-4)
    assert judge(weak)[0][0] == REPRODUCED
    unrelated = [compare_groups(f"null {i}", [0.5, 0.6, 0.4, 0.55, 0.45], [0.5, 0.4, 0.6, 0.45, 0.55],
                                [0.0, 1.0], [0.0, 1.0], HIGHER, paired=False) for i in range(3)]
    family = decide([compare_groups("strong", strong_a, strong_b, [0.0, 1.0], [0.0, 1.0], HIGHER, paired=False),
                     weak, *unrelated])
    assert family[1].seed_p_fdr == pytest.approx(min(1.0, 0.0317 * 5 / 2), abs=1e-3)
    assert verdict(family[0])[0] == REPRODUCED
    assert verdict(family[1])[0] == INCONCLUSIVE


def test_unpaired_seeds_never_reproduce_through_the_pooled_episodes():
    a, b = [0.60, 0.62, 0.58], [0.40, 0.42, 0.45]
    e = compare_groups("A beats B", a, b, pooled(a), pooled(b), HIGHER, paired=False)
    ((name, reason),) = judge(e)
    assert e.seed_signs == () and name == INCONCLUSIVE and "not paired" in reason


def test_a_falling_trend_on_every_seed_reproduces_through_the_pooled_regression():
    xs = np.repeat([25.0, 50.0, 75.0, 100.0], 200)
    rng = np.random.default_rng(3)
    x_all, y_all, slopes = [], [], []
    for _ in range(3):
        y = (rng.random(len(xs)) < 0.8 - 0.004 * xs).astype(float)
        slopes.append(np.polyfit(xs, y, 1)[0])
        x_all.append(xs)
        y_all.append(y)
    e = trend("P_win falls as r_sh grows", slopes, np.concatenate(x_all), np.concatenate(y_all), LOWER)
    assert all(s < 0 for s in slopes) and e.seed_signs == (-1, -1, -1)
    assert e.seed_p == pytest.approx(0.25)  # 3 slopes of one sign: the least a signed-rank test gives
    assert e.pooled_effect < 0 and e.pooled_p < 1e-6
    assert judge(e)[0][0] == REPRODUCED
    assert e.probability_of_improvement == 1.0  # every seed's slope falls
    # the claim that it rises is refuted by the same numbers
    rises = trend("rises", slopes, np.concatenate(x_all), np.concatenate(y_all), HIGHER)
    assert judge(rises)[0][0] == REFUTED and rises.probability_of_improvement == 0.0


def test_a_trends_probability_of_improvement_is_the_share_of_seeds_going_its_way():
    # slopes in metres per step, larger than 1: the share of seeds, not 0.5 + the median slope
    e = trend("rises", [1.5, 2.5, -0.5, 0.0], [1.0, 2.0, 3.0], [1.0, 2.0, 4.0], HIGHER)
    assert e.probability_of_improvement == pytest.approx((1 + 1 + 0 + 0.5) / 4)


def test_a_flat_trend_has_no_seed_test_and_is_inconclusive():
    e = trend("flat", [0.0, 0.0], [1.0, 2.0, 3.0, 1.0, 2.0, 3.0], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0], LOWER)
    assert math.isnan(e.seed_p) and math.isnan(e.pooled_p)
    ((name, reason),) = judge(e)
    assert name == INCONCLUSIVE and "no direction on the seeds' values" in reason


def test_bad_arguments_say_what_is_wrong():
    with pytest.raises(UsageError, match="expected must be"):
        compare_groups("x", [1.0], [0.0], [1.0], [0.0], 2)
    with pytest.raises(UsageError, match="paired seeds"):
        compare_groups("x", [1.0, 2.0], [0.0], [1.0], [0.0], HIGHER)
