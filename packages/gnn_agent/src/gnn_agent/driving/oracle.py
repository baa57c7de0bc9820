"""The oracle row: MPC on copies of the true simulator (docs/driving.md section 3).

At every decision the oracle copies the running env (``copy.deepcopy`` of highway-env's env, which
carries the road, every vehicle and the env's random generator, so a copy sees the same future
traffic and spawns as the episode itself) and plays each candidate in the copy: every meta-action
held for ``depth`` steps, and every other meta-action for one step followed by IDLE. A candidate
scores the env's own reward summed over its steps, minus ``crash_cost`` if it crashes (which ends
it, as it ends the episode); the first action of the best one is taken (ties: the first candidate,
IDLE held first). It is a reference, not a policy one could deploy: it reads the simulator's state
and its future random draws.
"""

from __future__ import annotations

import copy

from .adapter import scene


class OracleDriver:
    """``policy(obs) -> action`` that plans on copies of the env it is :meth:`bind`-ed to."""

    def __init__(self, name: str, depth: int = 3, crash_cost: float = 10.0) -> None:
        s = scene(name)
        if depth < 1:
            raise ValueError(f"depth must be at least 1, not {depth}")
        self.depth, self.crash_cost = depth, crash_cost
        actions = [s.idle] + [a for a in range(s.actions) if a != s.idle]
        self.candidates = [[a] * depth for a in actions]
        self.candidates += [[a] + [s.idle] * (depth - 1) for a in actions[1:] if depth > 1]
        self.env = None

    def bind(self, env) -> None:
        """The env of the episode (:func:`~gnn_agent.driving.mpc.run_episode` binds it after its reset)."""
        self.env = env.unwrapped

    def reset(self, seed: int) -> None:
        pass

    def score(self, actions: list[int]) -> float:
        sim = copy.deepcopy(self.env)
        total = 0.0
        for a in actions:
            _, reward, terminated, truncated, info = sim.step(a)
            total += float(reward)
            if info["crashed"]:
                return total - self.crash_cost
            if terminated or truncated:
                break
        return total

    def __call__(self, obs) -> int:
        if self.env is None:
            raise RuntimeError("the oracle plans on the episode's env: bind(env) first")
        scores = [self.score(c) for c in self.candidates]
        return int(self.candidates[max(range(len(scores)), key=scores.__getitem__)][0])
