"""Two controlled vehicles: intersection-multi-agent-v0, each vehicle planning with the shared GNN
(docs/driving.md section 3).

highway-env's multi-agent API: ``controlled_vehicles`` holds the two cars (the first from the south,
the second from the west), a ``MultiAgentObservation`` gives one observation per controlled vehicle
(each a Kinematics observation whose ``observer_vehicle`` is that car), and a ``MultiAgentAction``
takes a tuple with one meta-action per car (SLOWER, IDLE, FASTER, as intersection-v0). Each car's
observation here is :func:`adapter.kinematics_config`'s rows around it, so the intersection's vehicle
GNN plans for it from its own ego-centric graph, the other controlled car being one of its
neighbours. The episode ends when either car crashes, when both have arrived, or at the time limit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..extras import require
from .adapter import DEFAULT_INTENT, kinematics_config, scene
from .mpc import mean_ci, wilson

ENV_ID = "intersection-multi-agent-v0"
#: the single-agent scene whose GNN, actions and cost the cars use
SCENE = "intersection"


def make_env(intent: bool = DEFAULT_INTENT, **config: Any):
    """``gym.make`` of intersection-multi-agent-v0 with the model's rows for every controlled vehicle
    (with ``intent``, their intent columns too)."""
    require("driving")
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)

    s = scene(SCENE)
    obs = {"type": "MultiAgentObservation", "observation_config": kinematics_config(s.nodes, intent)}
    return gym.make(ENV_ID, config={"observation": obs, **dict(s.overrides), **config})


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
