"""PettingZoo-style versioned module: ``billiards_v0.env()`` (AEC) and
``billiards_v0.parallel_env()``; see :class:`BilliardsParallelEnv` for the spec."""

from __future__ import annotations

from typing import Any

from pettingzoo.utils import parallel_to_aec, wrappers

from .parallel_env import BilliardsParallelEnv

__all__ = ["env", "parallel_env", "raw_env"]

parallel_env = BilliardsParallelEnv


def raw_env(**kwargs: Any):
    """The AEC view of :class:`BilliardsParallelEnv` (agents act in turn, ego first)."""
    return parallel_to_aec(BilliardsParallelEnv(**kwargs))


def env(**kwargs: Any):
    """AEC env with PettingZoo's order-enforcing wrapper."""
    return wrappers.OrderEnforcingWrapper(raw_env(**kwargs))
