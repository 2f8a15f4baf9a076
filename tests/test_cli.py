"""The CLI skeleton through Typer's CliRunner: help, version, config show, simulate."""

import json

from peecctl import __version__
from peecctl.core.foundation.config import PEECConfig, to_dict


def test_help_lists_the_commands(cli):
    result = cli("--help")
    assert result.exit_code == 0, result.output
    assert "simulate" in result.output and "config" in result.output


def test_version(cli):
    result = cli("--version")
    assert result.exit_code == 0 and result.output.strip() == f"peecctl {__version__}"


def test_config_show_json_is_the_resolved_config(cli, tmp_path):
    result = cli("config", "show", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == to_dict(PEECConfig())
    f = tmp_path / "c.toml"
    f.write_text("[rewards]\nboundary = 20\n")
    result = cli("config", "show", "--json", "--config", f, "--set", "game.shooting_radius=50")
    data = json.loads(result.stdout)
    assert data["rewards"]["boundary"] == 20.0 and data["game"]["shooting_radius"] == [50.0, 50.0]


def test_config_show_table(cli):
    result = cli("config", "show")
    assert result.exit_code == 0 and "game.capture_radius" in result.output and "25" in result.output


def test_config_errors_exit_2_with_one_line(cli):
    result = cli("config", "show", "--set", "game.capture_radius=-1")
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        "Error: game.capture_radius = -1.0 is out of range: allowed > 0"]
    result = cli("config", "show", "--set", "game.nope=1")
    assert result.exit_code == 2 and "valid keys of game" in result.stderr


def test_simulate_json(cli):
    result = cli("simulate", "--episodes", 64, "--seed", 3, "--query-every", 20, "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["episodes"] == 64 and data["query_every"] == 20 and data["seed"] == 3
    assert abs(data["P_win"] + data["P_shot"] + data["P_timeout"] - 1) < 1e-12
    assert 1 <= data["mean_length"] <= 1000 and data["mean_queries"] > 0
    again = json.loads(cli("simulate", "--episodes", 64, "--seed", 3, "--query-every", 20, "--json").stdout)
    assert again == data
    silent = json.loads(cli("simulate", "--episodes", 64, "--seed", 3, "--query-every", 0, "--json").stdout)
    assert silent["mean_queries"] == 0 and silent["P_shot"] == 0


def test_simulate_table_and_bad_input(cli):
    result = cli("simulate", "--episodes", 16)
    assert result.exit_code == 0 and "P_win" in result.output
    result = cli("simulate", "--episodes", 0)
    assert result.exit_code == 2 and "--episodes must be at least 1" in result.stderr
