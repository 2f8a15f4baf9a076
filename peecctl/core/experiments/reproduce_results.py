"""A reproduction's results: per configuration and seed its held-out values, SPEC 7's claims with
their evidence and verdicts (SPEC 8), and the marl-eval JSON layout.

The seed is the unit of replication (SPEC 8): a configuration's value per seed is the mean over
that run's held-out episodes; Table 1 shows the IQM over seeds with a 95 % stratified-bootstrap
interval (:func:`peecctl.core.analysis.stats.stratified_bootstrap_ci`). The claims, each a
family of its own part, BH-FDR corrected within the family (:func:`peecctl.core.analysis.verdicts.decide`):

- Table 1: SHADOW's P_win is above the best periodic pursuer's (the periodic k with the highest
  IQM P_win), and its P_shot below it;
- each ablation: the pursuer's component raises its P_win ("pursuer only" against "neither"),
  the evader's lowers the P_win it concedes ("evader only" against "neither");
- sensitivity: SHADOW's P_win falls as r_sh grows (each seed's OLS slope, and the pooled OLS);
- uncertainty: sigma rises over the steps before a query (the OLS of sigma on the position in
  the windows before queries, each seed's and pooled).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from peecctl.core.analysis.metrics import PER_EPISODE_METRICS, compute_metrics, episode_values
from peecctl.core.analysis.stats import Interval, iqm, ols, stratified_bootstrap_ci
from peecctl.core.analysis.verdicts import (
    HIGHER,
    LOWER,
    Evidence,
    compare_groups,
    decide,
    trend,
    verdict,
)
from peecctl.core.experiments.reproduce import SHADOW, Plan
from peecctl.core.experiments.runs import stored_runs
from peecctl.core.experiments.sensitivity import (
    QUERY,
    SweepResult,
    UncertaintyResult,
    held_out_records,
)

#: SPEC 7, the paper's Table 1 (500 episodes); None where the paper prints "—".
PAPER_TABLE1: dict[str, dict[str, float | None]] = {
    "no-comm": {"P_win": 0.184, "P_shot": None, "P_timeout": 0.816, "C_ratio": None, "C_gap": None, "D_comm": None,
                "T_len": 143.2},
    "random-comm": {"P_win": 0.020, "P_shot": 0.980, "P_timeout": 0.000, "C_ratio": 0.492, "C_gap": 2.02,
                    "D_comm": 0.194, "T_len": 32.8},
    "periodic-k40": {"P_win": 0.576, "P_shot": 0.416, "P_timeout": 0.010, "C_ratio": 0.033, "C_gap": 40.0,
                     "D_comm": 0.206, "T_len": 320.1},
    "mhppo": {"P_win": 0.272, "P_shot": 0.056, "P_timeout": 0.672, "C_ratio": 0.066, "C_gap": 10.3, "D_comm": 0.504,
              "T_len": 258.5},
    "pdqn": {"P_win": 0.396, "P_shot": 0.042, "P_timeout": 0.564, "C_ratio": 0.046, "C_gap": 62.1, "D_comm": 0.448,
             "T_len": 441.1},
    "hyar": {"P_win": 0.246, "P_shot": 0.002, "P_timeout": 0.752, "C_ratio": 0.002, "C_gap": 55.0, "D_comm": 0.686,
             "T_len": 52.9},
    "shadow": {"P_win": 0.620, "P_shot": 0.350, "P_timeout": 0.030, "C_ratio": 0.172, "C_gap": 29.4, "D_comm": 0.240,
               "T_len": 272.8},
}
#: The metrics of the results' Table 1, in SPEC 7's order.
TABLE1_METRICS = ("P_win", "P_shot", "P_timeout", "C_ratio", "C_gap", "D_comm", "T_len")


@dataclass
class Configuration:
    """One configuration of a part over its seeds: runs, per-episode values, per-seed means."""

    name: str
    runs: dict[int, str] = field(default_factory=dict)                 # seed -> run id
    episodes: dict[int, pd.DataFrame] = field(default_factory=dict)    # seed -> episode_values frame
    means: dict[int, dict[str, float]] = field(default_factory=dict)   # seed -> metric -> held-out value
    trained: dict[int, int] = field(default_factory=dict)              # seed -> training episodes

    @property
    def seeds(self) -> list[int]:
        return sorted(self.runs)

    def per_seed(self, metric: str) -> np.ndarray:
        return np.array([self.means[s][metric] for s in self.seeds], dtype=float)

    def pooled(self, metric: str) -> np.ndarray:
        values = np.concatenate([self.episodes[s][metric].to_numpy(dtype=float) for s in self.seeds])
        return values[np.isfinite(values)]

    def aggregate(self, metric: str, *, seed: int = 0) -> tuple[float, Interval | None]:
        """(IQM over seeds, 95 % stratified-bootstrap interval) of ``metric``; NaN seeds left out."""
        values = self.per_seed(metric)
        values = values[np.isfinite(values)]
        if not len(values):
            return float("nan"), None
        return iqm(values), stratified_bootstrap_ci(values, seed=seed)


def collect_configurations(store, plan: Plan, part: str, finished: Mapping[str, str], *,
                           device: str = "cpu", prepare=None, announce=None) -> dict[str, Configuration]:
    """part -> its rows (Table 1's configurations, an ablation's four) with every FINISHED seed's
    held-out records (evaluated when the store has none)."""
    out: dict[str, Configuration] = {}
    for planned in plan.jobs_of(part):
        row = next(r for p, r in planned.uses if p == part)
        configuration = out.setdefault(row, Configuration(row))
        run_id = finished.get(planned.job.name)
        if run_id is None:
            continue
        (info,) = stored_runs(store, [run_id], "latest")
        _, records, _ = held_out_records(store, info, episodes=plan.eval_episodes, device=device, prepare=prepare,
                                         announce=announce)
        width = info.config.game.width
        metrics = compute_metrics(records, width)
        configuration.runs[planned.seed] = run_id
        configuration.episodes[planned.seed] = episode_values(records, width)[list(PER_EPISODE_METRICS)]
        configuration.means[planned.seed] = {m: metrics[m].value for m in metrics}
        configuration.trained[planned.seed] = int(info.checkpoint or info.config.training.episodes)
    return out


def best_of(configurations: Mapping[str, Configuration], prefix: str, metric: str = "P_win") -> str | None:
    """The configuration named ``prefix...`` with the highest IQM of ``metric`` (ties: the earlier)."""
    names = [n for n, c in configurations.items() if n.startswith(prefix) and c.seeds]
    if not names:
        return None
    return max(names, key=lambda n: (configurations[n].aggregate(metric)[0], -names.index(n)))


# -- claims ------------------------------------------------------------------------------------------


@dataclass
class Claim:
    """One claim of the paper with the project's evidence and verdict."""

    part: str
    text: str
    paper: str
    project: str
    evidence: Evidence
    verdict: str = ""
    reason: str = ""


def _paired(a: Configuration, b: Configuration) -> tuple[list[int], bool]:
    common = [s for s in a.seeds if s in b.runs]
    return common, common == a.seeds == b.seeds


def _group_claim(part: str, text: str, paper: str, a: Configuration, b: Configuration, metric: str,
                 expected: int) -> Claim | None:
    if not a.seeds or not b.seeds:
        return None
    _, paired = _paired(a, b)
    evidence = compare_groups(text, a.per_seed(metric), b.per_seed(metric), a.pooled(metric), b.pooled(metric),
                              expected, paired=paired)
    project = f"{metric} IQM {a.aggregate(metric)[0]:.3f} vs {b.aggregate(metric)[0]:.3f} ({len(a.seeds)} vs " \
              f"{len(b.seeds)} seeds)"
    return Claim(part, text, paper, project, evidence)


def table1_claims(table1: Mapping[str, Configuration]) -> list[Claim]:
    shadow = table1.get(SHADOW)
    best = best_of(table1, "periodic-k")
    if shadow is None or best is None:
        return []
    periodic = table1[best]
    claims = [
        _group_claim("table1", f"SHADOW's P_win is above the best periodic pursuer's ({best})",
                     "0.620 vs 0.576 (periodic k = 40), FDR p = 0.013", shadow, periodic, "P_win", HIGHER),
        _group_claim("table1", f"SHADOW is shot less than the best periodic pursuer ({best})",
                     "P_shot 0.350 vs 0.416, FDR p = 0.031", shadow, periodic, "P_shot", LOWER),
    ]
    return [c for c in claims if c is not None]


def ablation_claims(kind: str, component: str, rows: Mapping[str, Configuration]) -> list[Claim]:
    neither = rows.get("neither")
    if neither is None:
        return []
    part = f"ablate-{kind}"
    claims = []
    if "pursuer only" in rows:
        claims.append(_group_claim(part, f"the pursuer's {component} raises its P_win (pursuer only vs neither)",
                                   "helps the player that has it (SPEC 7)", rows["pursuer only"], neither, "P_win",
                                   HIGHER))
    if "evader only" in rows:
        claims.append(_group_claim(part, f"the evader's {component} lowers the P_win it concedes (evader only vs "
                                   "neither)", "helps the player that has it (SPEC 7)", rows["evader only"], neither,
                                   "P_win", LOWER))
    return [c for c in claims if c is not None]


def _trend_claim(part: str, text: str, paper: str, unit: str, series: Sequence[tuple[np.ndarray, np.ndarray]],
                 expected: int) -> Claim | None:
    """A trend claim from one (x, y) series per seed: each series' OLS slope, and the pooled OLS."""
    fits = [(x, y, ols(x, y).slope) for x, y in series if len(x) >= 3]
    fits = [f for f in fits if np.isfinite(f[2])]
    if not fits:
        return None
    slopes = [f[2] for f in fits]
    evidence = trend(text, slopes, np.concatenate([f[0] for f in fits]), np.concatenate([f[1] for f in fits]),
                     expected)
    return Claim(part, text, paper, f"median slope {np.median(slopes):+.4f} {unit} over {len(slopes)} seeds; "
                 f"pooled {evidence.pooled_effect:+.4f}", evidence)


def sensitivity_claim(sweep: SweepResult, shadow_runs: Mapping[int, str]) -> Claim | None:
    """SHADOW's P_win falls as r_sh grows: each seed's OLS of the win indicator on r_sh, and the pooled OLS."""
    runs = set(shadow_runs.values())
    series = []
    for label, frame in sweep.sweep.episodes.items():
        ids = sweep.sweep.eval_sets.loc[sweep.sweep.eval_sets["model"] == label, "run_id"].unique()
        if len(ids) != 1 or ids[0] not in runs:
            continue
        width = next(r.config.game.width for r in sweep.sweep.runs if r.run_id == ids[0])
        series.append((frame["value"].to_numpy(dtype=float), episode_values(frame, width)["P_win"].to_numpy(dtype=float)))
    return _trend_claim("sensitivity", "SHADOW's P_win falls as r_sh grows", "falls (SPEC 7)", "per m", series, LOWER)


def uncertainty_claim(results: Sequence[UncertaintyResult]) -> Claim | None:
    """sigma rises in the steps before a query: each run's OLS of sigma on the window position before
    queries, and the pooled OLS over every run's windows."""
    series = []
    for result in results:
        windows = result.windows[result.windows["kind"] == QUERY]
        series.append((windows["position"].to_numpy(dtype=float), windows["sigma"].to_numpy(dtype=float)))
    return _trend_claim("uncertainty", "the pursuer's sigma rises over the steps before a query", "rises (SPEC 7)",
                        "m per step", series, HIGHER)


def judge(claims: Sequence[Claim]) -> list[Claim]:
    """Each part's claims with their FDR-corrected evidence and verdicts (BH within a part)."""
    out = []
    for part in dict.fromkeys(c.part for c in claims):
        family = [c for c in claims if c.part == part]
        for claim, evidence in zip(family, decide([c.evidence for c in family]), strict=True):
            name, reason = verdict(evidence)
            out.append(Claim(claim.part, claim.text, claim.paper, claim.project, evidence, name, reason))
    return out


# -- marl-eval's layout ---------------------------------------------------------------------------------


def marl_eval_json(parts: Mapping[str, Mapping[str, Configuration]], environment: str = "PEEC",
                   metrics: Sequence[str] = TABLE1_METRICS) -> dict:
    """marl-eval's raw-data layout: environment -> task (a part) -> algorithm (a configuration) ->
    ``run_<seed>`` -> ``step_1`` (``step_count`` = training episodes, each metric's per-episode
    held-out values) and ``absolute_metrics`` (the same values: there is one evaluation per run).
    NaN per-episode values (a gap without two queries) are left out of their lists."""

    def values(frame: pd.DataFrame, metric: str) -> list[float]:
        column = frame[metric].to_numpy(dtype=float)
        return [float(v) for v in column[np.isfinite(column)]]

    out: dict = {environment: {}}
    for part, rows in parts.items():
        task = out[environment].setdefault(part, {})
        for name, configuration in rows.items():
            runs = {}
            for seed in configuration.seeds:
                frame = configuration.episodes[seed]
                step = {"step_count": configuration.trained[seed], **{m: values(frame, m) for m in metrics}}
                runs[f"run_{seed}"] = {"step_1": step, "absolute_metrics": {m: values(frame, m) for m in metrics}}
            task[name] = runs
    return out


def performance_profile(scores: Mapping[str, np.ndarray], taus: np.ndarray) -> dict[str, np.ndarray]:
    """rliable's run-score performance profile: per configuration, the fraction of its runs (seeds)
    whose score is above each threshold tau."""
    return {name: np.array([(np.asarray(v, dtype=float) > t).mean() if len(v) else np.nan for t in taus])
            for name, v in scores.items()}

