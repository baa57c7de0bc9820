"""billiards-env: a pymunk billiards world for multi-agent and model-based RL.

``import billiards_env`` registers the Gymnasium ids (``Billiards-Avoid-v0`` and
siblings, see :data:`GYM_IDS`) and the PettingZoo id ``billiards/billiards_v0``.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

import gymnasium
import pettingzoo

from .adapters import ego_action_space
from .config import PRESETS, BilliardsConfig, InvalidConfigError, get_config
from .gym_env import BilliardsEnv
from .parallel_env import BilliardsParallelEnv
from .physics import DISCRETE_DIRECTIONS, InvalidActionError, InvalidStateError, World

try:
    __version__ = version("billiards-env")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"

#: Gymnasium id -> preset.
GYM_IDS: dict[str, str] = {
    "Billiards-Avoid-v0": "avoid-continuous",
    "Billiards-AvoidDiscrete-v0": "avoid-discrete",
    "Billiards-AvoidCrowded-v0": "avoid-crowded",
    "Billiards-Billiards-v0": "billiards",
    "Billiards-Gravity-v0": "gravity",
    "Billiards-MultiBilliards-v0": "multi-billiards",
}
MAX_EPISODE_STEPS = 100


def _register() -> None:
    for env_id, preset in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="billiards_env.gym_env:BilliardsEnv",
                kwargs={"preset": preset},
                max_episode_steps=MAX_EPISODE_STEPS,
            )
    for kind, entry in (("parallel", "parallel_env"), ("aec", "env")):
        pettingzoo.register(
            kind, "billiards/billiards_v0", entry_point=f"billiards_env.billiards_v0:{entry}", max_cycles=100
        )


_register()

__all__ = [
    "DISCRETE_DIRECTIONS",
    "GYM_IDS",
    "MAX_EPISODE_STEPS",
    "PRESETS",
    "BilliardsConfig",
    "BilliardsEnv",
    "BilliardsParallelEnv",
    "InvalidActionError",
    "InvalidConfigError",
    "InvalidStateError",
    "World",
    "__version__",
    "ego_action_space",
    "get_config",
]
