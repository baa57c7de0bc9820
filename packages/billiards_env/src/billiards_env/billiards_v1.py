"""``billiards_v1``: :mod:`billiards_env.billiards_v0` with ``contact_rule="elastic"``
for preset names (a ``BilliardsConfig`` is taken as it is, and an explicit
``contact_rule=`` argument wins). See :class:`BilliardsParallelEnv`'s Version History."""

from __future__ import annotations

from typing import Any

from pettingzoo.utils import wrappers

from .billiards_v0 import BilliardsAEC
from .config import BilliardsConfig
from .parallel_env import BilliardsParallelEnv

__all__ = ["env", "parallel_env", "raw_env"]


class BilliardsV1ParallelEnv(BilliardsParallelEnv):
    """:class:`BilliardsParallelEnv` with the elastic contact rule by default."""

    metadata = {**BilliardsParallelEnv.metadata, "name": "billiards_v1"}

    def __init__(self, preset: str | BilliardsConfig = "avoid-continuous", **kwargs: Any) -> None:
        if not isinstance(preset, BilliardsConfig):
            kwargs.setdefault("contact_rule", "elastic")
        super().__init__(preset, **kwargs)


parallel_env = BilliardsV1ParallelEnv


def raw_env(**kwargs: Any) -> BilliardsAEC:
    return BilliardsAEC(parallel_env(**kwargs))


def env(**kwargs: Any):
    return wrappers.OrderEnforcingWrapper(raw_env(**kwargs))
