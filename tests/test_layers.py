"""peecctl's layers: import-linter's contracts (pyproject.toml) hold, and an upward import breaks them."""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = "from importlinter.cli import lint_imports_command; lint_imports_command()"


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` on the package under ``root`` (``root`` first on the path, no cache)."""
    return subprocess.run([sys.executable, "-c", LINT, "--no-cache"], cwd=root, capture_output=True, text=True,
                          env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"}, timeout=300)


def test_the_layering_contracts_hold():
    result = lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "3 kept, 0 broken" in result.stdout


@pytest.mark.parametrize(("module", "upward", "contract"), [
    # the foundation importing the report: a layer above it
    ("peecctl/core/foundation/errors.py", "import peecctl.core.report.cells", "peecctl's layers"),
    # the learners importing the store, which they must never touch
    ("peecctl/core/learning/shaping.py", "import peecctl.core.store.models", "never touch the store"),
])
def test_an_upward_import_breaks_the_layers(tmp_path, module, upward, contract):
    shutil.copytree(ROOT / "peecctl", tmp_path / "peecctl", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{upward}  # noqa\n")
    result = lint_imports(tmp_path)
    assert result.returncode != 0, result.stdout
    broken = result.stdout.split("Broken contracts", 1)[1]
    assert contract in broken
    assert module.removesuffix(".py").replace("/", ".") in broken


def _function_import_blocks(tree: ast.AST):
    """Every block of consecutive imports inside a function: (first import, the block's statements)."""
    for fn in ast.walk(tree):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(fn):
            for name in ("body", "orelse", "finalbody"):
                body = getattr(node, name, None)
                if not isinstance(body, list):
                    continue
                for k, stmt in enumerate(body):
                    is_import = isinstance(stmt, (ast.Import, ast.ImportFrom))
                    if is_import and not (k and isinstance(body[k - 1], (ast.Import, ast.ImportFrom))):
                        yield stmt


def test_every_import_inside_a_function_says_why():
    """Imports sit at the top of their module, except where one keeps an optional extra or
    start-up time out of the code that does not need it: a `# lazy: reason` line says which."""
    unexplained = []
    for path in sorted((ROOT / "peecctl").rglob("*.py")):
        lines = path.read_text().splitlines()
        for stmt in _function_import_blocks(ast.parse("\n".join(lines))):
            above = lines[stmt.lineno - 2].strip() if stmt.lineno > 1 else ""
            if not above.startswith("# lazy: ") or len(above) < len("# lazy: ") + 10:
                unexplained.append(f"{path.relative_to(ROOT)}:{stmt.lineno}")
    assert not unexplained, "imports inside functions without a '# lazy: reason' line: " + ", ".join(unexplained)


def test_no_module_imports_another_modules_private_name():
    private = []
    for path in sorted((ROOT / "peecctl").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("peecctl"):
                private += [f"{path.relative_to(ROOT)}: {node.module}.{a.name}" for a in node.names
                            if a.name.startswith("_") and not a.name.startswith("__")]
    assert not private, private


def test_the_public_import_paths_of_the_readme_still_work():
    import gymnasium as gym
    from peecctl.core.game import PEECGame

    import peecctl  # noqa: F401  (registers the Gymnasium ids)
    from peecctl.core.simulation.game import PEECGame as game_of_the_simulation
    from peecctl.envs import parallel_env  # noqa: F401

    assert PEECGame is game_of_the_simulation
    assert {"peecctl/PEEC-Pursuer-v0", "peecctl/PEEC-Evader-v0"} <= set(gym.registry)
