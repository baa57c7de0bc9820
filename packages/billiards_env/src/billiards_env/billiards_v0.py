"""PettingZoo-style versioned module: ``billiards_v0.env()`` (AEC) and
``billiards_v0.parallel_env()``; see :class:`BilliardsParallelEnv` for the spec.
``billiards_v0`` is the paper's environment (STOVE's contact rule); ``billiards_v1``
uses the elastic rule."""

from __future__ import annotations

from typing import Any

from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec_wrapper

from .parallel_env import BilliardsParallelEnv

__all__ = ["env", "parallel_env", "raw_env"]

parallel_env = BilliardsParallelEnv


class BilliardsAEC(parallel_to_aec_wrapper):
    """PettingZoo's AEC view of a parallel env (agents act in turn, ego first), with
    each action checked at its own agent's turn: a bad action raises
    ``InvalidActionError`` there, is not stored, and the env stays usable (the plain
    conversion would raise only at the last agent's turn and stay broken)."""

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if agent is not None and not (self.terminations.get(agent) or self.truncations.get(agent)):
            self.env.check_action(agent, action)
        super().step(action)


def raw_env(**kwargs: Any) -> BilliardsAEC:
    """The AEC view of :class:`BilliardsParallelEnv` (agents act in turn, ego first)."""
    return BilliardsAEC(parallel_env(**kwargs))


def env(**kwargs: Any):
    """AEC env with PettingZoo's order-enforcing wrapper, which owns the order errors:
    ``step()`` before ``reset()`` raises its ``AssertionError``, a step after every
    agent is done only warns."""
    return wrappers.OrderEnforcingWrapper(raw_env(**kwargs))
