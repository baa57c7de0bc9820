"""billiards-env: a pymunk billiards world for multi-agent and model-based RL.

``import billiards_env`` registers the Gymnasium ids (``Billiards-Avoid-v0`` and
siblings, see :data:`GYM_IDS`) and the PettingZoo id ``billiards/billiards_v0``.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

import gymnasium
import pettingzoo

from .adapters import ego_action_space
from .config import PRESETS, BilliardsConfig, InvalidConfigError, UnknownConfigFieldError, get_config
from .gym_env import BilliardsEnv
from .parallel_env import BilliardsParallelEnv
from .physics import DISCRETE_DIRECTIONS, InvalidActionError, InvalidStateError, World

try:
    __version__ = version("billiards-env")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"

#: Gymnasium id -> preset: the paper's environments (STOVE's contact rule).
GYM_IDS: dict[str, str] = {
    "Billiards-Avoid-v0": "avoid-continuous",
    "Billiards-AvoidDiscrete-v0": "avoid-discrete",
    "Billiards-AvoidCrowded-v0": "avoid-crowded",
    "Billiards-Billiards-v0": "billiards",
    "Billiards-Gravity-v0": "gravity",
    "Billiards-MultiBilliards-v0": "multi-billiards",
}
#: Gymnasium id -> preset: the controlled presets with ``contact_rule="elastic"``
#: (no ball stays inside the ego; see the envs' Version History).
GYM_IDS_V1: dict[str, str] = {
    "Billiards-Avoid-v1": "avoid-continuous",
    "Billiards-AvoidDiscrete-v1": "avoid-discrete",
    "Billiards-AvoidCrowded-v1": "avoid-crowded",
}
MAX_EPISODE_STEPS = 100


def _register() -> None:
    ids = [(i, p, "stove") for i, p in GYM_IDS.items()] + [(i, p, "elastic") for i, p in GYM_IDS_V1.items()]
    for env_id, preset, rule in ids:
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="billiards_env.gym_env:BilliardsEnv",
                kwargs={"preset": preset, "contact_rule": rule},
                max_episode_steps=MAX_EPISODE_STEPS,
            )
    for module in ("billiards_v0", "billiards_v1"):
        for kind, entry in (("parallel", "parallel_env"), ("aec", "env")):
            pettingzoo.register(
                kind, f"billiards/{module}", entry_point=f"billiards_env.{module}:{entry}", max_cycles=100
            )


_register()

__all__ = [
    "DISCRETE_DIRECTIONS",
    "GYM_IDS",
    "GYM_IDS_V1",
    "MAX_EPISODE_STEPS",
    "PRESETS",
    "BilliardsConfig",
    "BilliardsEnv",
    "BilliardsParallelEnv",
    "InvalidActionError",
    "InvalidConfigError",
    "InvalidStateError",
    "UnknownConfigFieldError",
    "World",
    "__version__",
    "ego_action_space",
    "get_config",
]
