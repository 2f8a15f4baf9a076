"""PettingZoo entry points of the PEEC game, named as PettingZoo's own environments name them.

``parallel_env(**kwargs)``: both players at once (:class:`peecctl.core.simulation.pettingzoo_env.PEECParallelEnv`);
``env(**kwargs)``: the same as an AEC env, through PettingZoo's ``parallel_to_aec``. Both need
the ``pettingzoo`` extra (``pip install 'peecctl[pettingzoo]'``). The Gymnasium views are
registered ids instead (``gymnasium.make("peecctl/PEEC-Pursuer-v0")``, see :mod:`peecctl.core.simulation.envs`).
"""

from __future__ import annotations

from typing import Any

from peecctl.core.simulation.envs import EVADER_ID, PURSUER_ID

__all__ = ["EVADER_ID", "PURSUER_ID", "env", "parallel_env"]


def _pettingzoo_env():
    try:
        # lazy: pettingzoo is an optional extra (peecctl[pettingzoo])
        from peecctl.core.simulation import pettingzoo_env
    except ImportError as exc:
        if exc.name != "pettingzoo":
            raise
        raise ImportError("the PettingZoo view needs PettingZoo: pip install 'peecctl[pettingzoo]'") from None
    return pettingzoo_env


def parallel_env(**kwargs: Any):
    """The PEEC game as a PettingZoo ``ParallelEnv`` (agents ``pursuer`` and ``evader``);
    keyword arguments go to :class:`~peecctl.core.simulation.pettingzoo_env.PEECParallelEnv` (``config``)."""
    return _pettingzoo_env().PEECParallelEnv(**kwargs)


def env(**kwargs: Any):
    """The PEEC game as a PettingZoo AEC env: :func:`parallel_env` through ``parallel_to_aec``."""
    # lazy: pettingzoo is an optional extra (peecctl[pettingzoo])
    from pettingzoo.utils import parallel_to_aec

    return parallel_to_aec(parallel_env(**kwargs))
