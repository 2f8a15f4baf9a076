"""`peecctl ablate`: the configurations' switches, the CLI writing four FINISHED runs, and the
ablation report (BIAC bar chart, outcome and communication tables, FDR-corrected tests)."""

import json
import sys

import numpy as np
import pandas as pd
import pytest

from peecctl.commands.ablate import ablation_jobs
from peecctl.core.analysis.metrics import compute_metrics
from peecctl.core.analysis.stats import fdr_bh, mann_whitney
from peecctl.core.experiments.ablation import (
    ABLATIONS,
    CONFIGURATIONS,
    ablation_configs,
    detect_ablation,
)
from peecctl.core.foundation.config import PEECConfig, flatten, from_dict
from peecctl.core.report import build_report, select_runs, write_report
from peecctl.core.store import Store
from tests.conftest import TINY_TRAINING

TINY = [a for s in TINY_TRAINING for a in ("--set", s)]
OM = ("agents.pursuer.opponent_model.enabled", "agents.evader.opponent_model.enabled")
MEM = ("agents.pursuer.memory", "agents.evader.memory")


def test_opponent_model_configurations_set_the_right_switches():
    configs = ablation_configs("opponent-model", PEECConfig())
    assert list(configs) == list(CONFIGURATIONS)
    want = {"neither": (False, False), "pursuer only": (True, False), "evader only": (False, True), "both": (True, True)}
    base = flatten(PEECConfig())
    for name, cfg in configs.items():
        flat = flatten(cfg)
        assert (flat[OM[0]], flat[OM[1]]) == want[name]
        assert {k for k in flat if flat[k] != base[k]} <= set(OM)  # nothing else changes


def test_lstm_configurations_and_the_jobs_of_a_seeded_sweep():
    configs = ablation_configs("lstm", PEECConfig())
    memory = {name: (flatten(c)[MEM[0]], flatten(c)[MEM[1]]) for name, c in configs.items()}
    assert memory == {"neither": ("none", "none"), "pursuer only": ("lstm", "none"),
                      "evader only": ("none", "lstm"), "both": ("lstm", "lstm")}
    jobs = ablation_jobs("lstm", method="pdqn", episodes=12, eval_episodes=7, seeds=[0, 3],
                         set_=["game.shooting_radius=[40,40]"])
    assert [j.name for j in jobs] == [f"{c}-seed{s}" for c in ("neither", "pursuer-only", "evader-only", "both")
                                      for s in (0, 3)]
    for job in jobs:
        cfg = from_dict(job.config)
        assert cfg.method.name == "pdqn" and cfg.training.episodes == 12 and job.eval_episodes == 7
        assert cfg.training.seed == job.seed and tuple(cfg.game.shooting_radius) == (40, 40)
    assert from_dict(jobs[2].config).agents.pursuer.memory == "lstm"
    assert from_dict(jobs[2].config).agents.evader.memory == "none"


def test_detect_ablation_only_when_just_the_switches_and_seeds_differ():
    def runs_of(configs):
        runs = [{"id": f"r{i}", "method": c.method.name} for i, c in enumerate(configs)]
        return runs, {r["id"]: flatten(c) for r, c in zip(runs, configs, strict=True)}

    configs = list(ablation_configs("opponent-model", PEECConfig()).values())
    seeded = [from_dict({"training": {"seed": 5}}, c) for c in configs]
    found = detect_ablation(*runs_of(configs + seeded))
    assert found.ablation is ABLATIONS["opponent-model"] and found.present() == list(CONFIGURATIONS)
    assert found.configurations["r1"] == "pursuer only" and found.configurations["r6"] == "evader only"
    assert detect_ablation(*runs_of(list(ablation_configs("lstm", PEECConfig()).values())[:2])).ablation.name == "lstm"
    other = [configs[0], from_dict({"game": {"dt": 0.5}}, configs[1])]  # something else differs
    assert detect_ablation(*runs_of(other)) is None
    assert detect_ablation(*runs_of([configs[0], configs[0]])) is None  # one configuration only
    periodic = [from_dict({"method": {"name": "periodic"}}, configs[1])]
    assert detect_ablation(*runs_of([configs[0], *periodic])) is None  # two methods


def test_run_labels_name_ablation_configurations_else_methods():
    from peecctl.core.report import run_labels

    configs = list(ablation_configs("opponent-model", PEECConfig()).values())
    runs = [{"id": f"r{i}", "name": f"n{i}", "method": "shadow", "seed": 0} for i in range(4)]
    params = {r["id"]: flatten(c) for r, c in zip(runs, configs, strict=True)}
    assert run_labels(runs, params) == ["neither", "pursuer only", "evader only", "both"]
    seeded = [*runs, {"id": "r9", "name": "n9", "method": "shadow", "seed": 5}]
    params["r9"] = flatten(from_dict({"training": {"seed": 5}}, configs[0]))
    assert run_labels(seeded, params)[0] == "neither seed0" and run_labels(seeded, params)[-1] == "neither seed5"
    periodic = [{"id": "p", "name": "p", "method": "periodic k=5", "seed": 0}, runs[0]]
    assert run_labels(periodic, {"p": flatten(PEECConfig()), "r0": params["r0"]}) == ["periodic k=5", "shadow"]


def planted(seed: int, wins: int, shots: int, n: int = 60) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    outcomes = ["capture"] * wins + ["shot"] * shots + ["timeout"] * (n - wins - shots)
    rows = []
    for i, outcome in enumerate(rng.permutation(outcomes)):
        length = int(rng.integers(40, 300))
        steps = sorted(rng.choice(length, size=int(rng.integers(0, 8)), replace=False).tolist())
        rows.append({"episode_index": i, "seed": 100 + i, "outcome": str(outcome), "length": length,
                     "queries": len(steps), "query_steps": steps,
                     "query_distances": rng.uniform(50, 400, len(steps)).tolist(),
                     "pursuer_payoff": float(rng.normal(200, 100)), "evader_payoff": float(rng.normal(-50, 30)),
                     "steering_cost_pursuer": 0.2, "steering_cost_evader": 0.2})
    return pd.DataFrame(rows)


def test_ablation_report_pools_seeds_and_tests_every_pair(tmp_path):
    store = Store(str(tmp_path / "runs.db"))
    wins = {"neither": 10, "pursuer only": 40, "evader only": 5, "both": 30}
    frames = {}
    for name, cfg in ablation_configs("lstm", PEECConfig()).items():
        for seed in (0, 1):
            config = from_dict({"training": {"seed": seed}}, cfg)
            run_id = store.create_run("shadow", config=config, experiment="abl", name=f"{name}-{seed}")
            frames[(name, seed)] = planted(7 * seed + wins[name], wins[name] + seed, 10)
            store.add_episodes(run_id, "heldout-n60", frames[(name, seed)])
            store.end_run(run_id, "FINISHED")
    report = build_report(store, select_runs(store, experiment="abl"), n_boot=200)
    ab = report.ablation
    assert ab.name == "lstm" and ab.configurations == list(CONFIGURATIONS)
    assert report.reference.label == "neither seed0"
    assert [m.label for m in report.models][:3] == ["neither seed0", "neither seed1", "pursuer only seed0"]
    pooled = {c: pd.concat([frames[(c, 0)], frames[(c, 1)]], ignore_index=True) for c in CONFIGURATIONS}
    assert ab.metrics["pursuer only"]["P_win"].value == pytest.approx(81 / 120)
    assert ab.metrics["both"]["BIAC"].value == pytest.approx(compute_metrics(pooled["both"])["BIAC"].value)
    # every pair of configurations, five metrics, one BH family
    assert len(ab.tests) == 6 * 5
    raw = []
    for i, a in enumerate(CONFIGURATIONS):
        for b in CONFIGURATIONS[i + 1:]:
            for metric in ("P_win", "P_shot", "P_timeout", "C_ratio", "C_gap"):
                ma, mb = compute_metrics(pooled[a])[metric], compute_metrics(pooled[b])[metric]
                raw.append(((a, b, metric), mann_whitney(ma.values, mb.values).p))
    expected = dict(zip([k for k, _ in raw], fdr_bh([p for _, p in raw]), strict=True))
    got = ab.tests.set_index(["reference", "model", "metric"])["p_fdr"]
    for key, p in expected.items():
        assert got.loc[key] == pytest.approx(p)
    assert got.loc[("neither", "pursuer only", "P_win")] < 0.05
    files = write_report(report, tmp_path / "report.md")
    text = files[0].read_text()
    assert "## Ablation: LSTM memory (shadow)" in text and "(report_files/ablation_biac.png)" in text
    assert "| pursuer only | 2 | 120 | 0.675 ±" in text
    assert "| neither vs pursuer only | **" in text


def test_ablate_opponent_model_cli_writes_four_finished_runs_and_the_report(cli, tmp_path):
    db = tmp_path / "new" / "runs.db"  # ablate creates the store, its folder too
    args = ["--db", db, "ablate", "opponent-model", *TINY, "--episodes", 4, "--eval-episodes", 4, "--workers", 1]
    result = cli(*args, "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["experiment"] == "ablate-opponent-model-shadow"
    assert [j["job"] for j in out["jobs"]] == ["neither-seed0", "pursuer-only-seed0", "evader-only-seed0", "both-seed0"]
    store = Store(str(db))
    runs = store.runs(experiment="ablate-opponent-model-shadow")
    assert len(runs) == 4 and set(runs["status"]) == {"FINISHED"} and set(runs["method"]) == {"shadow"}
    for run_id, name in zip(runs["id"], runs["name"], strict=True):
        cfg = from_dict(store.run(run_id)["config"])
        want = {"neither": (False, False), "pursuer-only": (True, False), "evader-only": (False, True),
                "both": (True, True)}[name.removesuffix("-seed0")]
        assert (cfg.agents.pursuer.opponent_model.enabled, cfg.agents.evader.opponent_model.enabled) == want
        assert cfg.training.episodes == 4 and len(store.episodes(run_id)) == 4
        assert len(store.metrics(run_id, key="validation/P_win")) == 2

    # again without --resume: refused before anything runs; with --resume: every job kept
    again = cli(*args)
    assert again.exit_code == 2 and "--resume" in again.output
    kept = cli(*args, "--resume", "--json")
    assert kept.exit_code == 0, kept.output
    assert all(j["skipped"] for j in json.loads(kept.stdout)["jobs"])
    assert len(store.runs(experiment="ablate-opponent-model-shadow")) == 4

    report = tmp_path / "ablation.md"
    result = cli("--db", db, "report", "--experiment", "ablate-opponent-model-shadow", "--out", report, "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    png = tmp_path / "ablation_files" / "ablation_biac.png"
    assert data["figures"]["ablation_biac"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert data["ablation"]["configurations"] == list(CONFIGURATIONS) and len(data["ablation"]["tests"]) == 30
    text = report.read_text()
    assert "![BIAC per configuration](ablation_files/ablation_biac.png)" in text
    for heading in ("### Outcomes", "### Communication", "### Tests between configurations"):
        assert heading in text
    assert "| **neither** (reference) |" in text and "| evader only vs both |" in text


@pytest.mark.parametrize("extra, message", [
    (["--method", "hyar"], "--method 'hyar'"),
    (["--seeds", "0,0"], "repeats a seed"),
    (["--episodes", "0"], "--episodes must be at least 1"),
    (["--executor", "local", "--address", "ray://x:1"], "--address"),
    (["--workers", "0"], "--workers must be at least 1"),
    (["--set", "agents.pursuer.memory=gru"], "agents.pursuer.memory"),
])
def test_bad_options_exit_2_and_write_nothing(cli, tmp_path, extra, message):
    db = tmp_path / "runs.db"
    result = cli("--db", db, "ablate", "lstm", *extra)
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert not db.exists()  # refused before the store is opened


def test_ray_executor_without_ray_names_the_extra(cli, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed (it is, in dev)
    result = cli("--db", tmp_path / "runs.db", "ablate", "lstm", "--executor", "ray", *TINY, "--episodes", 4)
    assert result.exit_code == 2 and "pip install 'peecctl[ray]'" in result.output
    assert not (tmp_path / "runs.db").exists()
