"""uges: offline RL from cheap agent data plus a few human demonstrations.

Importing the package registers the ``uges/Monolith-v0`` environment with Gymnasium.
"""

__version__ = "0.1.0"

from uges_cli import envs as _envs  # noqa: F401  (registers uges/Monolith-v0)
