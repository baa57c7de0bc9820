"""Two controlled vehicles: intersection-multi-agent-v0, each vehicle planning with the shared GNN
(docs/driving.md section 3).

highway-env's multi-agent API: ``controlled_vehicles`` holds the two cars (the first from the south,
the second from the west), a ``MultiAgentObservation`` gives one observation per controlled vehicle
(each a Kinematics observation whose ``observer_vehicle`` is that car), and a ``MultiAgentAction``
takes a tuple with one meta-action per car (SLOWER, IDLE, FASTER, as intersection-v0). Each car's
observation here is :func:`adapter.kinematics_config`'s rows around it, so the intersection's vehicle
GNN plans for it from its own ego-centric graph, the other controlled car being one of its
neighbours. The episode ends when either car crashes, when both have arrived, or at the time limit.

Shared plans (:class:`SharingDriver`, docs/driving.md section 3.2): each car's GNN otherwise takes the
other controlled car for one of highway-env's IDM drivers. With a :class:`PlanBoard` shared by the two
drivers, each car announces, after every decision, its predicted trajectory under the plan it chose
(the CEM's best sequence rolled out on its model), and the other car's rollouts follow that
trajectory for the announcing car's node instead of predicting it (``DrivingWorldModel.rollout``'s
``pinned``). The cars decide in turn within a step (the first from the south, then the second), so
the second reads the first's announcement of this step and the first the second's of the step
before, one step on (past its end: constant velocity). The announcing car is found in the reader's
rows by position (the nearest present row within :data:`MATCH_METRES` of where the announcement
puts it now); where none is, the reader plans as before.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..extras import require
from .adapter import DEFAULT_INTENT, absolute_rows, kinematics_config, scene
from .mpc import MPCDriver, mean_ci, wilson

ENV_ID = "intersection-multi-agent-v0"
#: the single-agent scene whose GNN, actions and cost the cars use
SCENE = "intersection"
#: how far (m) from where another car's announcement puts it now a row may be to be taken for that car
MATCH_METRES = 4.0


def make_env(intent: bool = DEFAULT_INTENT, **config: Any):
    """``gym.make`` of intersection-multi-agent-v0 with the model's rows for every controlled vehicle
    (with ``intent``, their intent columns too)."""
    require("driving")
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)

    s = scene(SCENE)
    obs = {"type": "MultiAgentObservation", "observation_config": kinematics_config(s.nodes, intent)}
    return gym.make(ENV_ID, config={"observation": obs, **dict(s.overrides), **config})


class PlanBoard:
    """The cars' latest announcements: car -> (the step it was made, rows (H + 1, 7) in road
    coordinates: the car's row then and its predicted rows after each planned step)."""

    def __init__(self) -> None:
        self.plans: dict[int, tuple[int, np.ndarray]] = {}


class SharingDriver(MPCDriver):
    """:class:`~gnn_agent.driving.mpc.MPCDriver` of controlled car ``car`` that reads the other
    cars' announced plans from ``board`` and announces its own (module docstring)."""

    def __init__(self, model, name: str, board: PlanBoard, car: int, **kwargs: Any) -> None:
        super().__init__(model, name, **kwargs)
        self.model, self.board, self.car, self.t = model, board, car, 0

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self.board.plans.pop(self.car, None)
        self.t = 0

    def pinned(self, obs: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The other car's announced rows over the next ``horizon`` steps and its node in ``obs``."""
        rows = absolute_rows(np.asarray(obs, dtype=np.float64)[:, :7])
        for other, (made, plan) in sorted(self.board.plans.items()):
            ahead = self.t - made
            if other == self.car or not 0 <= ahead < len(plan):
                continue
            dist = np.linalg.norm(rows[1:, 1:3] - plan[ahead, 1:3], axis=-1)
            dist[rows[1:, 0] < 0.5] = np.inf
            if dist.min() > MATCH_METRES:
                continue
            future = list(plan[ahead + 1:ahead + 1 + horizon])
            last = plan[-1]
            while len(future) < horizon:  # past the announcement's end: constant velocity
                last = np.concatenate([last[:1], last[1:3] + self.dt * last[3:5], last[3:]])
                future.append(last)
            return np.array([int(dist.argmin()) + 1]), np.stack(future)[None]
        return None

    def __call__(self, obs: np.ndarray):
        state = self.state(obs)[None]
        horizon = self.planner.cfg.horizon
        pin = self.pinned(obs, horizon)
        if pin is not None:
            self.planner.model = _Pinned(self.model, pin)
        try:
            first = self.planner.plan(state)[0]
        finally:
            self.planner.model = self.model
        pred, _ = self.model.rollout(state, self.planner.last_plan[:1], pinned=pin)
        now = np.asarray(obs, dtype=np.float64)[:1, :7]  # the ego's row is in road coordinates already
        self.board.plans[self.car] = (self.t, np.concatenate([now, pred[0, :, 0, :7]]))
        self.t += 1
        return int(np.argmax(first))


class _Pinned:
    """A model whose rollouts of B sequences all pin one vehicle (``pin`` for one sequence)."""

    def __init__(self, model, pin: tuple[np.ndarray, np.ndarray]) -> None:
        self.model, self.pin = model, pin

    def rollout(self, states: np.ndarray, actions: np.ndarray):
        b = len(states)
        index, rows = self.pin
        return self.model.rollout(states, actions, pinned=(np.repeat(index, b), np.repeat(rows, b, axis=0)))


def sharing_drivers(model, cars: int = 2, **kwargs: Any) -> list[SharingDriver]:
    """One :class:`SharingDriver` per controlled car on one board (``kwargs``: MPCDriver's)."""
    board = PlanBoard()
    return [SharingDriver(model, SCENE, board, car, **kwargs) for car in range(cars)]


@dataclass
class PairEpisode:
    ret: float
    crashed: list[bool]
    arrived: list[bool]
    steps: int
    latencies: list[float] = field(default_factory=list)


def run_episode(policies, seed: int, env=None) -> PairEpisode:
    """One seeded episode; ``policies[i](obs_i)`` is the meta-action of controlled vehicle i, and
    ``policies[i].reset(2 * seed + i)`` seeds it. The env made here observes intent where the
    policies read it."""
    own = env is None
    if own:
        env = make_env(intent=any(getattr(p, "intent", False) for p in policies))
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    cars = list(u.controlled_vehicles)
    if len(cars) != len(policies):
        raise ValueError(f"{len(cars)} controlled vehicles, {len(policies)} policies")
    for i, p in enumerate(policies):
        p.reset(2 * seed + i)
    ep = PairEpisode(0.0, [False] * len(cars), [False] * len(cars), 0)
    done = False
    while not done:
        actions = []
        for p, o in zip(policies, obs):
            start = time.perf_counter()
            actions.append(p(o))
            ep.latencies.append(time.perf_counter() - start)
        obs, reward, terminated, truncated, _ = env.step(tuple(actions))
        ep.ret += float(reward)  # highway-env's reward of the pair: the mean of the cars' rewards
        ep.steps += 1
        for i, car in enumerate(cars):
            ep.crashed[i] = ep.crashed[i] or bool(car.crashed)
            ep.arrived[i] = ep.arrived[i] or bool(u.has_arrived(car))
        done = terminated or truncated
    if own:
        env.close()
    return ep


def summarize(method: str, episodes: list[PairEpisode]) -> dict:
    """Rates over episodes (any car crashed, both arrived) and over car-episodes, Wilson 95% intervals."""
    n = len(episodes)
    cars = sum(len(e.crashed) for e in episodes)
    any_crash = sum(any(e.crashed) for e in episodes)
    both = sum(all(e.arrived) for e in episodes)
    car_crash = sum(sum(e.crashed) for e in episodes)
    car_arrive = sum(sum(e.arrived) for e in episodes)
    m, ci = mean_ci([e.ret for e in episodes])
    lat = np.concatenate([e.latencies for e in episodes]) * 1e3
    return {"method": method, "episodes": n, "return": m, "return_ci": ci,
            "pair_crash_rate": any_crash / n, "pair_crash_ci": wilson(any_crash, n),
            "both_arrived_rate": both / n, "both_arrived_ci": wilson(both, n),
            "car_crash_rate": car_crash / cars, "car_crash_ci": wilson(car_crash, cars),
            "car_arrival_rate": car_arrive / cars, "car_arrival_ci": wilson(car_arrive, cars),
            "steps": float(np.mean([e.steps for e in episodes])),
            "latency_median_ms": float(np.median(lat)), "latency_p95_ms": float(np.percentile(lat, 95))}
