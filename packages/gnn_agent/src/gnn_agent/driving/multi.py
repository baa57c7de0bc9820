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

One plan for both cars (:class:`JointDriver`, docs/driving.md section 3.2): a single CEM searches
sequences of joint actions (one of the 3 x 3 pairs of meta-actions per step) for the pair's objective,
the env's own: the mean of the two cars' rewards while neither has crashed, a crash of either car
ending the episode. Each candidate is rolled out twice in each car's frame: first alone (the other
car predicted as one of the GNN's drivers), then with the other car's node following that first
pass's prediction of the other car under its own half of the candidate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..extras import require
from ..planning import ActionSpec, CEMConfig, CEMPlanner
from .adapter import DEFAULT_INTENT, absolute_rows, kinematics_config, scene
from .mpc import MPCDriver, driving_cost, mean_ci, wilson, with_overlap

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


def node_at(obs: np.ndarray, position: np.ndarray) -> int | None:
    """The node of ``obs`` (an observation's rows, the ego's in road coordinates, the others relative
    to it) nearest to road ``position`` (x, y) within :data:`MATCH_METRES`, never the ego's; None if none."""
    rows = absolute_rows(np.asarray(obs, dtype=np.float64)[:, :7])
    dist = np.linalg.norm(rows[1:, 1:3] - np.asarray(position)[:2], axis=-1)
    dist[rows[1:, 0] < 0.5] = np.inf
    return int(dist.argmin()) + 1 if dist.min() <= MATCH_METRES else None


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
        for other, (made, plan) in sorted(self.board.plans.items()):
            ahead = self.t - made
            if other == self.car or not 0 <= ahead < len(plan):
                continue
            node = node_at(obs, plan[ahead, 1:3])
            if node is None:
                continue
            future = list(plan[ahead + 1:ahead + 1 + horizon])
            last = plan[-1]
            while len(future) < horizon:  # past the announcement's end: constant velocity
                last = np.concatenate([last[:1], last[1:3] + self.dt * last[3:5], last[3:]])
                future.append(last)
            return np.array([node]), np.stack(future)[None]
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


class JointDriver:
    """One CEM plan over both controlled cars' meta-actions (module docstring): ``driver(observations)``
    -> one meta-action per car. Joint action ``j`` is ``(j // A, j % A)``, A the model's meta-actions.
    ``crash_cost``, ``progress_reward``, ``arrival_reward`` and ``overlap`` are each car's terms of
    :func:`~gnn_agent.driving.mpc.driving_cost`, scored with either car's crash probability; an
    arrival reward is refused (each car's cost drops what follows its own predicted arrival, its
    share of the other car's crash too). A crash between the two cars is predicted in both frames,
    so it counts about twice."""

    joint = True  #: run_episode hands it every car's observation at once
    cars = 2

    def __init__(self, model, cem: CEMConfig | None = None, crash_cost: float = 10.0, seed: int = 0,
                 progress_reward: float = 0.0, arrival_reward: float = 0.0, overlap: bool = False) -> None:
        if arrival_reward:
            raise ValueError("a joint plan takes no arrival reward: pass --arrival-reward 0 with --pair-joint")
        self.views = [MPCDriver(model, SCENE) for _ in range(self.cars)]  # each car's state, with its history
        self.intent = self.views[0].intent
        self.actions = int(model.action_spec.dim)
        car_cost = driving_cost(SCENE, crash_cost, progress_reward, arrival_reward)
        dt = self.views[0].dt

        def pair_cost(states: np.ndarray, p: np.ndarray) -> np.ndarray:
            # each car's own overlap term joins its crash probability, before "either car"
            p = with_overlap(p, states, dt) if overlap else np.clip(p, 0.0, 1.0)
            either = 1.0 - np.prod(1.0 - p, axis=1)  # (B, H): either car crashes
            return np.mean([car_cost(states[:, i], either) for i in range(self.cars)], axis=0)

        self.pair = _PairModel(model, self.actions)
        self.planner = CEMPlanner(self.pair, cem or CEMConfig(horizon=5, population=64, elites=8, iterations=3),
                                  seed=seed, cost=pair_cost,
                                  action_spec=ActionSpec(discrete=True, dim=self.actions ** self.cars))

    def __call__(self, observations) -> tuple[int, int]:
        obs = [np.asarray(o, dtype=np.float64) for o in observations]
        # each car's node in the other car's rows (its own row is in road coordinates)
        self.pair.nodes = [node_at(obs[i], obs[1 - i][0, 1:3]) for i in range(self.cars)]
        states = np.stack([v.state(o) for v, o in zip(self.views, obs)])[None]  # (1, cars, n, width)
        j = int(np.argmax(self.planner.plan(states)[0]))
        return j // self.actions, j % self.actions

    def reset(self, seed: int) -> None:
        for v in self.views:
            v.reset(seed)
        self.planner.reset()
        self.planner.rng = np.random.default_rng(seed)


class _PairModel:
    """Rollouts of both cars' frames (states (B, 2, n, w)) under joint actions (B, H, A * A): each frame
    alone, then with the other car's node (``nodes[i]`` in car i's rows; None: not seen) following the
    first pass's prediction of that car. Returns states (B, 2, H, n, w) and probabilities (B, 2, H)."""

    def __init__(self, model, actions: int) -> None:
        self.model, self.actions = model, actions
        self.nodes: list[int | None] = [None, None]

    def rollout(self, states: np.ndarray, joint: np.ndarray):
        j = np.argmax(joint, axis=-1)
        eye = np.eye(self.actions)
        acts = [eye[j // self.actions], eye[j % self.actions]]
        alone = [self.model.rollout(states[:, i], acts[i]) for i in range(2)]
        out = []
        for i, node in enumerate(self.nodes):
            if node is None:
                out.append(alone[i])
                continue
            other = alone[1 - i][0][:, :, 0, :7]  # the other car's predicted own rows, road coordinates
            out.append(self.model.rollout(states[:, i], acts[i], pinned=(np.full(len(states), node), other)))
        return np.stack([s for s, _ in out], axis=1), np.stack([p for _, p in out], axis=1)


@dataclass
class PairEpisode:
    ret: float
    crashed: list[bool]
    arrived: list[bool]
    steps: int
    latencies: list[float] = field(default_factory=list)


def run_episode(policies, seed: int, env=None) -> PairEpisode:
    """One seeded episode; ``policies[i](obs_i)`` is the meta-action of controlled vehicle i, and
    ``policies[i].reset(2 * seed + i)`` seeds it; or ``policies`` is a :class:`JointDriver`, which
    decides for every car at once (``reset(2 * seed)``; one latency per step, every car's decision).
    The env made here observes intent where the policies read it."""
    joint = getattr(policies, "joint", False)
    drivers = [policies] if joint else list(policies)
    own = env is None
    if own:
        env = make_env(intent=any(getattr(p, "intent", False) for p in drivers))
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    cars = list(u.controlled_vehicles)
    planned = policies.cars if joint else len(drivers)
    if len(cars) != planned:
        raise ValueError(f"{len(cars)} controlled vehicles, policies for {planned}")
    for i, p in enumerate(drivers):
        p.reset(2 * seed + i)
    ep = PairEpisode(0.0, [False] * len(cars), [False] * len(cars), 0)
    done = False
    while not done:
        if joint:
            start = time.perf_counter()
            actions = [int(a) for a in policies(obs)]
            ep.latencies.append(time.perf_counter() - start)
        else:
            actions = []
            for p, o in zip(drivers, obs):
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
