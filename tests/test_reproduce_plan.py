"""`peecctl reproduce`'s plan: the jobs and analyses of each part and budget (SPEC 8), its
estimates, `--dry-run` changing nothing, and bad options refused before anything starts."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from peecctl.cli import app
from peecctl.commands.reproduce import budget_config
from peecctl.core.experiments.ablation import ABLATIONS
from peecctl.core.experiments.rates import Rates, store_seconds
from peecctl.core.experiments.reproduce import (
    PARTS,
    experiment_name,
    parse_parts,
    parse_rows,
    plan_reproduction,
    recipe_key,
)
from peecctl.core.foundation.config import PEECConfig, to_dict
from peecctl.core.foundation.errors import UsageError
from peecctl.core.foundation.machine import cpu_kind, kind_of_flags
from peecctl.core.learning.methods import PERIODS

TABLE1_ROWS = ["shadow", "no-comm", "random-comm", *(f"periodic-k{k}" for k in PERIODS), "mhppo", "pdqn", "hyar"]


def plan(budget="quick", seeds=(0, 1), parts=PARTS):
    return plan_reproduction(budget, list(seeds), parts, budget_config(budget))


def configurations(p):
    return [j.configuration for j in p.jobs if j.seed == p.seeds[0]]


def test_the_whole_protocol_trains_table1_and_both_ablations_once_each_per_seed():
    p = plan(seeds=(0, 1, 2, 3, 4))
    names = configurations(p)
    assert names[: len(TABLE1_ROWS)] == TABLE1_ROWS  # Table 1's 12 rows, SPEC 5's order
    ablations = [f"{kind}-{c}" for kind in ("opponent-model", "lstm") for c in ("neither", "pursuer-only", "evader-only")]
    assert names[len(TABLE1_ROWS):] == ablations  # "both" is Table 1's SHADOW, trained once
    shadow = next(j for j in p.jobs if j.job.name == "shadow-seed0")
    assert shadow.uses == (("table1", "shadow"), ("ablate-opponent-model", "both"), ("ablate-lstm", "both"))
    assert len(p.jobs) == 18 * 5 and len({j.job.name for j in p.jobs}) == 90
    assert p.experiment == experiment_name("quick") == "reproduce-quick"
    assert {j.seed for j in p.jobs} == {0, 1, 2, 3, 4}
    assert [a.part for a in p.analyses] == ["pool", "sensitivity", "uncertainty", "panel", "exploit"]
    assert p.analyses[0].held_out_episodes == 5 * 12 * (12 + 2) * 500  # per seed: 12 x 12 cross-play, 2 references
    assert p.notes == [] and p.added == {}


def test_each_job_trains_its_budgets_recipe_with_its_seed_and_switches():
    p = plan(seeds=(3,))
    by_name = {j.job.name: j.job.peec_config() for j in p.jobs}
    quick = budget_config("quick")({"name": "shadow"})
    assert by_name["shadow-seed3"].training.episodes == quick.training.episodes
    assert by_name["shadow-seed3"].training.seed == 3
    assert by_name["periodic-k40-seed3"].method.name == "periodic" and by_name["periodic-k40-seed3"].method.k == 40
    neither = by_name["opponent-model-neither-seed3"]
    assert not neither.agents.pursuer.opponent_model.enabled and not neither.agents.evader.opponent_model.enabled
    only = by_name["lstm-pursuer-only-seed3"]
    assert (only.agents.pursuer.memory, only.agents.evader.memory) == ("lstm", "none")
    # every job differs from the budget's SHADOW only in its method or its ablation's switches
    for name, config in by_name.items():
        tree, base = to_dict(config), to_dict(quick)
        assert tree["training"]["episodes"] == base["training"]["episodes"], name
        assert tree["game"] == base["game"] and tree["rewards"] == base["rewards"], name
    assert all(j.job.eval_episodes == 500 for j in p.jobs)


@pytest.mark.parametrize("budget, episodes", [("default", 20000), ("paper", 20000)])
def test_the_default_and_paper_budgets_train_20000_episodes(budget, episodes):
    p = plan(budget, seeds=(0,), parts=("table1",))
    configs = [j.job.peec_config() for j in p.jobs]
    assert len(configs) == 12 and all(c.training.episodes == episodes for c in configs)
    assert p.experiment == f"reproduce-{budget}"
    assert p.notes == ["SPEC 8 asks for at least 3 seeds at the " + budget + " budget; 1 given: the verdicts rest "
                       "on fewer"]
    if budget == "paper":  # the paper profile's recipe, not the defaults
        assert to_dict(configs[0]) != to_dict(budget_config("default")({"name": "shadow"}))


def test_an_ablation_alone_names_its_both_configuration_after_table1():
    p = plan(parts=("ablate-lstm",))
    assert configurations(p) == ["lstm-neither", "lstm-pursuer-only", "lstm-evader-only", "shadow"]
    assert next(j for j in p.jobs if j.configuration == "shadow").uses == (("ablate-lstm", "both"),)
    assert [a.part for a in p.analyses] == []


def test_analysis_parts_add_the_runs_they_need():
    p = plan(parts=("exploit",))
    assert configurations(p) == ["shadow"] and p.added == {"table1": ("exploit",)}
    (step,) = p.analyses
    assert step.jobs == ("shadow-seed0", "shadow-seed1")
    assert step.best_responses == 2 * 2 * 3  # per seed's SHADOW: both roles, best-response seeds 0-2
    p = plan(parts=("sensitivity",))
    assert configurations(p) == TABLE1_ROWS and p.added == {"table1": ("sensitivity",)}
    assert p.analyses[0].held_out_episodes == (4 + 5) * 500 * 2 * 2  # 9 values, SHADOW + best baseline, 2 seeds
    p = plan(parts=("pool",))
    assert configurations(p) == TABLE1_ROWS and p.added == {"table1": ("pool",)}
    p = plan(parts=("panel",))  # the panel of nothing else is Table 1's
    assert configurations(p) == TABLE1_ROWS
    p = plan(parts=("ablate-opponent-model", "panel"))
    assert p.added == {} and len(p.analyses[0].jobs) == 4 * 2
    assert p.analyses[0].held_out_episodes == 4 * 2 * (2 + 5 + 2) * 500


def test_parse_parts_keeps_protocol_order_and_refuses_bad_names():
    assert parse_parts(None) == PARTS
    assert parse_parts("panel,table1") == ("table1", "panel")
    for bad in ("foo", "table1,", "table1,table1", ""):
        with pytest.raises(UsageError):
            parse_parts(bad)
    with pytest.raises(UsageError, match="--seeds is empty"):
        plan_reproduction("quick", [], PARTS, budget_config("quick"))


def test_rows_train_a_part_of_table1_with_shadows_always_and_keep_the_other_parts():
    base = budget_config("default")
    assert parse_rows(None, base) is None
    assert parse_rows("pdqn,periodic-k40,no-comm", base) == ("shadow", "no-comm", "periodic-k40", "pdqn")
    for bad in ("pdqn,", "periodic-k45", "SHADOW"):
        with pytest.raises(UsageError, match="--rows"):
            parse_rows(bad, base)
    rows = parse_rows("periodic-k40,no-comm,pdqn,mhppo", base)
    p = plan_reproduction("default", [0, 1, 2], ("table1", "ablate-opponent-model"), base, table1_rows=rows)
    names = [j.configuration for j in p.jobs if j.seed == 0]
    assert names == ["shadow", "no-comm", "periodic-k40", "mhppo", "pdqn", "opponent-model-neither",
                     "opponent-model-pursuer-only", "opponent-model-evader-only"]
    assert len(p.jobs) == 8 * 3
    assert p.notes[0] == "Table 1 trains 5 of its 12 rows (--rows): shadow, no-comm, periodic-k40, mhppo, pdqn"
    # exploit alone trains SHADOW's runs only, whatever the rows
    p = plan_reproduction("quick", [0], ("exploit",), budget_config("quick"), table1_rows=rows)
    assert [j.configuration for j in p.jobs] == ["shadow"]


def test_rates_come_from_the_store_first_then_the_shipped_table():
    shadow = budget_config("quick")({"name": "shadow"})
    table = {"k": {"machine": "m", "quick": {"job": {"shadow": 100.0, "pdqn": 50.0}, "held_out_per_1000": 10.0}}}
    rates = Rates("k", "quick", {}, table)
    assert rates.job("pdqn", budget_config("quick")({"name": "pdqn"})).seconds == 50.0
    estimate = rates.job("hyar", budget_config("quick")({"name": "hyar"}))
    assert estimate.seconds == 100.0 and "SHADOW's" in estimate.source
    assert rates.held_out(4000).seconds == 40.0
    measured = Rates("k", "quick", {recipe_key(shadow): 7.0}, table).job("shadow", shadow)
    assert measured.seconds == 7.0 and "store" in measured.source
    unknown = Rates("other", "quick", {}, table)
    assert not unknown.job("shadow", shadow).known and not unknown.held_out(10).known
    # the shipped table is read and cites a machine for each kind it holds
    shipped = Rates("avx512-bf16", "quick")
    assert shipped.machine and shipped.job("shadow", shadow).known


def test_cpu_kinds_from_flags(tmp_path):
    assert kind_of_flags({"avx2", "avx512f", "avx512_bf16"}) == "avx512-bf16"
    assert kind_of_flags({"avx2", "amx_bf16"}) == "avx512-bf16"
    assert kind_of_flags({"avx2", "avx512f"}) == "avx512"
    assert kind_of_flags({"avx2"}) == "avx2" and kind_of_flags({"sse2"}) == "other"
    info = tmp_path / "cpuinfo"
    info.write_text("processor : 0\nflags\t\t: fpu avx2 avx512f\n")
    assert cpu_kind(info) == "avx512"
    assert cpu_kind(tmp_path / "missing") == "unknown"


def test_dry_run_prints_the_plan_and_creates_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["reproduce", "--dry-run", "--budget", "quick", "--seeds", "0,1",
                                      "--only", "table1,exploit", "--export", "results/quick", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert [j["job"] for j in data["jobs"]][:2] == ["shadow-seed0", "shadow-seed1"] and len(data["jobs"]) == 24
    assert all(j["status"] == "to do" for j in data["jobs"])
    assert data["notes"] == ["SPEC 8 asks for at least 5 seeds at the quick budget; 2 given: the verdicts rest on "
                             "fewer"]
    assert [a["part"] for a in data["analyses"]] == ["exploit"]
    assert list(tmp_path.iterdir()) == []  # no runs.db, no artifacts
    text = CliRunner().invoke(app, ["reproduce", "--dry-run", "--only", "ablate-lstm"])
    assert text.exit_code == 0 and "lstm-neither-seed4" in text.stdout and "training jobs" in text.stdout
    assert list(tmp_path.iterdir()) == []


def test_dry_run_counts_the_stores_finished_jobs(tmp_path, monkeypatch):
    from peecctl.core.store import Store

    db = tmp_path / "runs.db"
    store = Store(str(db), create=True)
    p = plan(seeds=(0,), parts=("table1",))
    job = p.jobs[0].job
    config = job.peec_config()
    recorder = store.start_run("shadow", config=config, experiment=p.experiment, name=job.name)
    with recorder:
        pass
    assert store.run(recorder.id)["status"] == "FINISHED"
    assert recipe_key(config) in store_seconds(store, p.experiment)
    result = CliRunner().invoke(app, ["--db", str(db), "reproduce", "--dry-run", "--seeds", "0", "--only", "table1",
                                      "--json"])
    assert result.exit_code == 0, result.output
    rows = {j["job"]: j for j in json.loads(result.stdout)["jobs"]}
    assert rows["shadow-seed0"]["status"] == "FINISHED" and rows["shadow-seed0"]["seconds"] == 0.0
    assert rows["no-comm-seed0"]["status"] == "to do"


@pytest.mark.parametrize("args, message", [
    (["--only", "table2"], "--only 'table2'"),
    (["--budget", "huge"], "--budget 'huge'"),
    (["--seeds", "0,x"], "--seeds '0,x'"),
    (["--seeds", "1,1"], "repeats a seed"),
    (["--executor", "slurm"], "slurm"),
    (["--rows", "periodic-k45"], "--rows 'periodic-k45'"),
])
def test_bad_options_exit_2_with_one_line_and_start_nothing(tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["reproduce", *args])
    assert result.exit_code == 2
    assert message in result.output and len(result.output.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_an_export_that_is_a_file_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "results").write_text("not a folder")
    result = CliRunner().invoke(app, ["reproduce", "--only", "table1", "--export", "results"])
    assert result.exit_code == 2 and "--export results: a file, not a folder" in result.output
    assert len(result.output.strip().splitlines()) == 1 and sorted(p.name for p in tmp_path.iterdir()) == ["results"]


def test_ablation_switches_match_the_ablation_table():
    # the plan's ablation jobs are the ablation module's configurations (one source of truth)
    p = plan(seeds=(0,), parts=("ablate-opponent-model",))
    keys = ABLATIONS["opponent-model"].keys
    flat = {j.configuration: j.job.config for j in p.jobs}
    for configuration, (pursuer, evader) in {"opponent-model-neither": (False, False),
                                             "opponent-model-pursuer-only": (True, False),
                                             "opponent-model-evader-only": (False, True),
                                             "shadow": (True, True)}.items():
        tree = flat[configuration]
        values = []
        for key in keys:
            node = tree
            for part in key.split("."):
                node = node[part]
            values.append(node)
        assert tuple(values) == (pursuer, evader), configuration
    assert isinstance(budget_config("quick")({"name": "shadow"}), PEECConfig)


def test_an_unmeasured_cpu_kind_leaves_the_total_out_and_counts_it():
    from peecctl.core.experiments.rates import estimate_plan

    p = plan(seeds=(0,), parts=("table1", "panel"))
    shadow = budget_config("quick")({"name": "shadow"})
    jobs, analyses, totals = estimate_plan(p, None, "other", shadow)
    assert totals["seconds"] == 0.0 and totals["unknown"] == 12 + 1 and totals["cpu_kind"] == "other"
    jobs, analyses, totals = estimate_plan(p, None, "avx512-bf16", shadow)
    assert totals["unknown"] == 0 and totals["seconds"] == pytest.approx(
        sum(j["seconds"] for j in jobs) + analyses[0]["seconds"])
    assert totals["wall_seconds"] == totals["seconds"]  # one worker: one job after another
    _, _, two = estimate_plan(p, None, "avx512-bf16", shadow, workers=2)
    assert two["seconds"] == totals["seconds"] and two["wall_seconds"] == pytest.approx(
        sum(j["seconds"] for j in jobs) / 2 + analyses[0]["seconds"])  # the analyses run one at a time
