"""The science of peecctl, one layer per package; each imports only the layers above it here.

==============  ==========================================================================
``foundation``  configuration, errors, seeds, serialization, threads
``store``       the experiment store: runs, curves, episodes, checkpoints (SQLAlchemy)
``simulation``  the game, observations, rollouts, Gymnasium/PettingZoo views, scripted and
                reference players
``analysis``    the paper's metrics and statistics over per-episode records
``learning``    networks, learners (SHADOW and the baselines), opponents, co-training
``experiments`` evaluation, the reference panel, cross-play, sensitivity, ablations, sweeps
``report``      markdown, figures and JSON of every experiment's results
==============  ==========================================================================

``store`` and ``simulation``/``analysis``/``learning`` never import each other: training
writes through the sink it is handed. ``pyproject.toml``'s import-linter contracts state this
order and the suite fails when an import breaks it (``tests/test_layers.py``).
"""

import sys

from peecctl.core.simulation import game

# ``peecctl.core.game`` (the README's path to the batched game) names the simulation's module.
sys.modules[f"{__name__}.game"] = game
