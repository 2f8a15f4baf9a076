"""peecctl: pursuit-evasion games with communication under threat (the SHADOW paper), as one CLI.

Importing the package registers the Gymnasium ids ``peecctl/PEEC-Pursuer-v0`` and
``peecctl/PEEC-Evader-v0``.
"""

__version__ = "0.1.0"

from peecctl.core.simulation import envs as _envs  # noqa: E402  (registers the Gymnasium ids)

del _envs
