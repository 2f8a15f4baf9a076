"""The store an older peecctl wrote (schema revision 0002, configs before CONFIG_SCHEMA), made on demand.

``legacy_store(root)`` extracts commit :data:`LEGACY_COMMIT` from this repository's history
(``git archive``) under ``root``, copies ``tests/data/make_legacy_store.py`` into it and runs that
with the old tree's code: two tiny SHADOW runs (one FINISHED, evaluated, with a panel; one KILLED
after its first checkpoint), and ``expected.json``, what that peecctl printed of them. About a
minute of CPU, once per test session (``tests/conftest.py``'s ``legacy_store`` fixture); nothing of
it is committed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

LEGACY_COMMIT = "5c4efe4dd6f0076a84c1a4505468cfa49b890695"
REPO = Path(__file__).resolve().parents[1]
MAKER = Path(__file__).resolve().parent / "data" / "make_legacy_store.py"


def legacy_store(root: Path) -> Path:
    """The folder (runs.db, artifacts/, expected.json) of the legacy store, made under ``root`` unless
    it is there already. Raises ``LookupError`` where the repository's history lacks the commit."""
    out, made = root / "tree" / "tests" / "data" / "legacy-store", root / "made"
    if made.exists():
        return out
    tree = root / "tree"
    shutil.rmtree(tree, ignore_errors=True)
    tree.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", LEGACY_COMMIT], capture_output=True)
    if archive.returncode != 0:
        raise LookupError(f"commit {LEGACY_COMMIT[:7]} is not in this checkout's history (a shallow clone?): "
                          f"{archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive.stdout, check=True)
    maker = tree / "tests" / "data" / MAKER.name
    maker.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(MAKER, maker)
    env = {**os.environ, "PYTHONPATH": str(tree), "LEGACY_COMMIT": LEGACY_COMMIT}
    result = subprocess.run([sys.executable, str(maker)], cwd=tree, env=env, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"making the legacy store failed:\n{result.stdout}\n{result.stderr}")
    made.touch()
    return out
