"""Ground-truth transitions of a driving scene, as windows of K steps (docs/driving.md section 2).

A window starts at a decision step t of an episode with the vehicles of the state
at t (:func:`~gnn_agent.driving.adapter.road_rows`) and follows those same vehicles
for K steps: ``rows`` (N, K+1, n, 7) in road coordinates (every row absolute, so
each step's Kinematics rows are one subtraction away, :func:`kinematics_rows`),
``actions`` (N, K) the ego's meta-actions (a continuous scene's: (N, K, 2), acceleration and
steering in [-1, 1]), ``crash`` (N, K) whether the ego
crashed during the step, ``valid`` (N, K) whether the step happened (an episode
ends at a crash or at its time limit). A vehicle that leaves the road (the
intersection removes those that have exited) has presence 0 from then on.

The step before (format 2): ``prev`` (N, n, 7) holds the same vehicles one step
earlier, at t - 1, in road coordinates, for the vehicles that were in the
observation of t - 1 too (the rows a policy saw; zeros, presence 0, for a vehicle
that was not, and for every vehicle at an episode's first step), and ``step`` (N,)
is t within its episode. The model reads each vehicle's change of velocity and
heading over that step (docs/driving.md section 2).

Intent (``record(..., intent=True)``, ``meta["intent"]``; docs/driving.md section 2.2): every
row also has the vehicle's ``cos_d, sin_d`` (:data:`~gnn_agent.driving.adapter.INTENT_FEATURES`),
so rows are (..., 9) instead of (..., 7). The env's traffic is the same with or without it (the
observation draws no random numbers), so a seed gives the same episodes either way. A file
without the ``intent`` key has none (all recordings before it).

A pair recording (``record("intersection", ..., pair=True)``, ``meta["pair"]``) is of
intersection-multi-agent-v0: each of its two controlled cars drives by a data policy of its own and
has a window per step, its rows around itself (an episode's windows of the first car, then the
second's). :func:`concatenate` joins recordings of one scene for training (docs/driving.md section 3.2).

Files: one compressed ``.npz`` (``allow_pickle=False``) with those arrays and a
JSON ``meta`` string (``meta["format"]`` = :data:`FORMAT`), written atomically, as
billiards-env's datasets. Files of format 1 (no ``prev``) are refused with the
command that re-records them.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .adapter import (
    DEFAULT_INTENT,
    EGO_APPROACH,
    EGO_ARM,
    lane_points,
    make_env,
    reset_env,
    road_rows,
    row_width,
    scene,
    vehicle_row,
)

HORIZON = 5
#: the version of the recording format (1: no ``prev`` and ``step``; its files have no ``format`` key)
FORMAT = 2


@dataclass
class Windows:
    rows: np.ndarray  # (N, K+1, n, 7) absolute rows ((..., 9) with intent)
    actions: np.ndarray  # (N, K) int; a continuous scene's (N, K, 2) float [acceleration, steering]
    crash: np.ndarray  # (N, K) float
    valid: np.ndarray  # (N, K) bool
    meta: dict
    prev: np.ndarray | None = None  # (N, n, 7) absolute rows of the same vehicles at t - 1 (presence 0: unseen)
    step: np.ndarray | None = None  # (N,) int, t within the episode

    def __post_init__(self) -> None:
        if self.prev is None:
            self.prev = np.zeros_like(self.rows[:, 0])
        if self.step is None:
            self.step = np.zeros(len(self.actions), dtype=np.int64)

    @property
    def intent(self) -> bool:
        """Whether the rows have the intent columns (``cos_d, sin_d``)."""
        return bool(self.meta.get("intent", False))

    def __len__(self) -> int:
        return len(self.actions)

    def subset(self, idx) -> Windows:
        return Windows(self.rows[idx], self.actions[idx], self.crash[idx], self.valid[idx], self.meta,
                       self.prev[idx], self.step[idx])


def kinematics_rows(absolute: np.ndarray) -> np.ndarray:
    """Absolute rows (..., n, 7 or 9) -> highway-env's Kinematics rows (others relative to the ego;
    the intent columns, unit directions, are the same in both)."""
    rows = np.array(absolute, dtype=np.float64, copy=True)
    rows[..., 1:, 1:5] -= absolute[..., :1, 1:5]
    rows[..., 1:, :] *= rows[..., 1:, :1] > 0.5
    return rows


def sticky_random(n_actions: int, rng: np.random.Generator) -> Callable[[int, int, np.ndarray], int]:
    """The data policy: per episode a stickiness q ~ U(0, 1); each step keeps the last action
    with probability q, else draws one uniformly (random actions with runs, as STOVE's)."""
    q = rng.random()

    def act(t: int, last: int, rows: np.ndarray) -> int:
        return last if t > 0 and rng.random() < q else int(rng.integers(n_actions))

    return act


#: lanes of highway-fast-v0 (centres at y = 0, 4, 8 m) and the target speeds of the continuous data policy (m/s)
LANES, SPEEDS = 3, (20.0, 30.0)
#: the continuous intersection's data policy: its target speeds (m/s; 0 stops) and how far ahead on its route it aims
#: (m, at least; else one second of driving)
INTERSECTION_SPEEDS, LOOKAHEAD = (0.0, 10.0), 6.0
#: the largest noise amplitude of the continuous data policies (drawn per episode up to it): the highway's keeps the
#: ego on its straight road; the intersection's puts full steering in the data (docs/driving.md section 3.4)
HIGHWAY_NOISE, INTERSECTION_NOISE = 0.5, 1.0


def _steer_toward(aim: float, heading: float, speed: float, steering_range: float) -> float:
    """The steering, in units of ``steering_range``, whose yaw rate turns ``heading`` to ``aim`` in one
    1 s step (highway-env's kinematic bicycle with a 5 m car: yaw rate = v sin(beta) / 2.5 m,
    tan(steering) = 2 tan(beta))."""
    beta = np.arcsin(np.clip((aim - heading) * 2.5 / max(speed, 1.0), -1.0, 1.0))
    return float(np.arctan(2.0 * np.tan(beta)) / steering_range)


def _noise(rng: np.random.Generator, largest: float) -> Callable[[], np.ndarray]:
    """Low-pass filtered uniform noise ``n_t = c n_{t-1} + (1 - c) u_t``, u ~ U(-1, 1)^2, times an amplitude;
    c ~ U(0, 0.9) and the amplitude ~ U(0, largest) per episode."""
    c, amp, state = 0.9 * rng.random(), largest * rng.random(), np.zeros(2)

    def step() -> np.ndarray:
        state[:] = c * state + (1 - c) * rng.uniform(-1.0, 1.0, 2)
        return amp * state

    return step


def smooth_random(rng: np.random.Generator, steering_range: float,
                  lanes: int = LANES) -> Callable[[int, np.ndarray, np.ndarray], np.ndarray]:
    """The data policy of the continuous highway: ``[acceleration, steering]`` in [-1, 1]^2.

    Uniform actions, even low-pass filtered, leave the road within a few steps (docs/driving.md
    section 3.3), so each action is a feedback toward a sticky random target (a lane and a speed in
    :data:`SPEEDS`; each step kept with probability q ~ U(0, 1) per episode, as :func:`sticky_random`)
    plus low-pass filtered uniform noise (:func:`_noise`, amplitude up to :data:`HIGHWAY_NOISE`); the sum
    is clipped to [-1, 1]. The feedback (1 s steps): the acceleration that reaches the target speed in
    2 s, the steering that turns the heading in one step toward the direction that reaches the target
    lane's centre in 3 s."""
    q = rng.random()
    noise = _noise(rng, HIGHWAY_NOISE)
    state = {"lane": int(rng.integers(lanes)), "speed": rng.uniform(*SPEEDS)}

    def act(t: int, last: np.ndarray, rows: np.ndarray) -> np.ndarray:
        if t > 0 and rng.random() >= q:
            state["lane"], state["speed"] = int(rng.integers(lanes)), rng.uniform(*SPEEDS)
        _, _, y, vx, vy, cos_h, sin_h = rows[0, :7]
        speed, heading = max(np.hypot(vx, vy), 1.0), np.arctan2(sin_h, cos_h)
        accel = (state["speed"] - speed) / 2.0 / 5.0  # units of the +-5 m/s^2 range
        steer = _steer_toward(np.arctan2(4.0 * state["lane"] - y, 3.0 * speed), heading, speed, steering_range)
        return np.clip(np.array([accel, steer]) + noise(), -1.0, 1.0)

    return act


@functools.cache
def ego_routes(name: str) -> tuple[np.ndarray, ...]:
    """The continuous intersection ego's three routes (left, straight, right) as centreline points:
    its entry lane ``o0 -> ir0``, the turn through the junction, the exit lane."""
    entry = (EGO_APPROACH, f"ir{EGO_ARM}", 0)
    with reset_env(name) as env:
        return tuple(lane_points(env, [entry, (entry[1], f"il{k}", 0), (f"il{k}", f"o{k}", 0)])[0]
                     for k in range(4) if k != EGO_ARM)


def route_random(rng: np.random.Generator, steering_range: float,
                 routes: tuple[np.ndarray, ...]) -> Callable[[int, np.ndarray, np.ndarray], np.ndarray]:
    """The data policy of the continuous intersection: pure pursuit along one of ``routes`` (drawn per
    episode) toward a sticky random target speed in :data:`INTERSECTION_SPEEDS` (redrawn as
    :func:`smooth_random` redraws its target), plus :func:`_noise` of amplitude up to
    :data:`INTERSECTION_NOISE`, clipped to [-1, 1]^2. The steering
    aims at the route's point :data:`LOOKAHEAD` metres (or one second) past the point nearest the ego."""
    q = rng.random()
    noise = _noise(rng, INTERSECTION_NOISE)
    route = routes[int(rng.integers(len(routes)))]
    state = {"speed": rng.uniform(*INTERSECTION_SPEEDS)}
    spacing = float(np.linalg.norm(route[1] - route[0]))

    def act(t: int, last: np.ndarray, rows: np.ndarray) -> np.ndarray:
        if t > 0 and rng.random() >= q:
            state["speed"] = rng.uniform(*INTERSECTION_SPEEDS)
        _, x, y, vx, vy, cos_h, sin_h = rows[0, :7]
        # the signed speed along the heading: a plain Vehicle reverses when braked past 0, and braking harder would
        # then drive it backwards faster (the unsigned speed did so: the first recording's fastest ego, -21 m/s)
        speed, heading = vx * cos_h + vy * sin_h, np.arctan2(sin_h, cos_h)
        near = int(np.argmin(((route - [x, y]) ** 2).sum(1)))
        j = min(near + int(round(max(LOOKAHEAD, abs(speed)) / spacing)), len(route) - 1)
        turn = (np.arctan2(route[j, 1] - y, route[j, 0] - x) - heading + np.pi) % (2 * np.pi) - np.pi
        steer = _steer_toward(heading + turn, heading, speed, steering_range)
        accel = (state["speed"] - speed) / 2.0 / 5.0
        return np.clip(np.array([accel, steer]) + noise(), -1.0, 1.0)

    return act


def data_policy(s, rng: np.random.Generator) -> Callable:
    """The recorder's policy of a scene: :func:`sticky_random`, or continuous :func:`smooth_random` on
    the highway and :func:`route_random` at the intersection."""
    name = policy_name(s)
    if name == "route-random":
        return route_random(rng, s.steering_range, ego_routes(s.name))
    if name == "smooth-random":
        return smooth_random(rng, s.steering_range)
    return sticky_random(s.actions, rng)


def policy_name(s) -> str:
    """The name a scene's data policy is recorded under (``meta["policy"]``)."""
    if s.continuous:
        return "route-random" if s.free_ego_at_exits else "smooth-random"
    return "sticky-random"


def record(name: str, transitions: int, seed: int = 0, horizon: int = HORIZON, policy=None,
           progress: Callable[[int], None] | None = None, intent: bool = DEFAULT_INTENT,
           pair: bool = False) -> Windows:
    """Run seeded episodes (seeds seed, seed + 1, ...) until ``transitions`` windows are
    recorded; one window per step and ego. ``policy`` overrides the data policy with a driver as
    :func:`~gnn_agent.driving.mpc.run_episode` takes one, ``policy(rows) -> action`` and
    ``policy.reset(seed)`` at each episode's start (e.g. an :class:`~gnn_agent.driving.mpc.MPCDriver`:
    the planner's own trajectories, as DAgger collects them; ``meta["policy"]`` names its class). It
    reads the rows the window records, as the data policies do, which can differ from the env's
    observation that run_episode hands a driver (mostly a vehicle spawned after that observation
    was taken, which it shows one step later);
    ``intent``: rows with the intent columns (module docstring). ``pair`` (the intersection only):
    the episodes are intersection-multi-agent-v0's (:mod:`~gnn_agent.driving.multi`), each of its two
    controlled cars driven by a data policy of its own, and every step gives a window for each car,
    its rows around itself (the other controlled car one of its vehicles): the egos of the west
    approach, which intersection-v0 never has."""
    s = scene(name)
    env_id = s.env_id
    if pair and policy is not None:
        raise ValueError("a pair recording drives both cars with the data policy: pass no policy with pair=True")
    if pair:
        from . import multi

        if s.name != multi.SCENE:
            raise ValueError(f"a pair recording is of {multi.ENV_ID}: scene {multi.SCENE}, not {s.name}")
        env, env_id = multi.make_env(intent=intent), multi.ENV_ID
    else:
        env = make_env(s, intent=intent)
    width = row_width(intent)
    rng = np.random.default_rng(seed)
    out_rows, out_act, out_crash, out_valid, out_prev, out_step = [], [], [], [], [], []
    done_steps, episode = 0, 0
    while done_steps < transitions:
        env.reset(seed=seed + episode)
        if policy is not None:
            policy.reset(seed + episode)
        episode += 1
        u = env.unwrapped
        egos = list(u.controlled_vehicles) if pair else [u.vehicle]
        acts = [data_policy(s, rng) for _ in egos] if policy is None else []
        snaps: list[dict] = []
        tracked: list[list] = [[] for _ in egos]
        actions: list[list] = [[] for _ in egos]
        crashes: list[list] = [[] for _ in egos]
        last, finished = [s.idle_action()] * len(egos), False
        while not finished and done_steps < transitions:
            snaps.append({id(v): vehicle_row(v, intent=intent) for v in u.road.vehicles})
            now = []
            for e, ego in enumerate(egos):
                rows, vehicles = road_rows(env, s.nodes, vehicle=ego, intent=intent)
                tracked[e].append(vehicles)
                a = acts[e](len(actions[e]), last[e], rows) if policy is None else policy(rows)
                now.append(np.asarray(a, dtype=np.float64) if s.continuous else int(a))
            _, _, terminated, truncated, _ = env.step(tuple(now) if pair else now[0])
            for e, ego in enumerate(egos):  # the episode ends at a crash, so a car crashed is one that did now
                actions[e].append(now[e])  # (one ego: its crashed is the info's "crashed", highway-env's _info)
                crashes[e].append(bool(ego.crashed))
            last, finished = now, terminated or truncated
            done_steps += len(egos)
            if progress:
                progress(len(egos))
        snaps.append({id(v): vehicle_row(v, intent=intent) for v in u.road.vehicles})
        for e in range(len(egos)):
            for out, part in zip((out_rows, out_act, out_crash, out_valid, out_prev, out_step),
                                 _episode_windows(s, snaps, tracked[e], actions[e], crashes[e], horizon, width)):
                out.extend(part)
    env.close()
    default = policy_name(s)
    meta = {"scene": s.name, "env_id": env_id, "nodes": s.nodes, "actions": s.actions,
            "seed": seed, "episodes": episode, "transitions": done_steps, "horizon": horizon, "policy": default
            if policy is None else type(policy).__name__, "format": FORMAT}
    if intent:  # only where on: the files without it keep their meta
        meta["intent"] = True
    if pair:
        meta["pair"] = True
    return Windows(np.stack(out_rows).astype(np.float32),
                   np.stack(out_act).astype(np.float32 if s.continuous else np.int64),
                   np.stack(out_crash).astype(np.float32), np.stack(out_valid), meta,
                   np.stack(out_prev).astype(np.float32), np.array(out_step, dtype=np.int64))


def _episode_windows(s, snaps: list[dict], tracked: list[list], actions: list, crashes: list[bool],
                     horizon: int, width: int) -> tuple[list, ...]:
    """One ego's windows of an episode: rows, actions, crash, valid, prev, step (each a list, one per step).
    ``snaps[t]`` is every vehicle's row at step t by ``id``, ``tracked[t]`` the ego's vehicles then."""
    rows_, act_, crash_, valid_, prev_, step_ = [], [], [], [], [], []
    steps = len(actions)
    for t in range(steps):
        win = np.zeros((horizon + 1, s.nodes, width))
        for k in range(min(horizon, steps - t) + 1):
            snap = snaps[t + k]
            for i, v in enumerate(tracked[t]):
                if id(v) in snap:
                    win[k, i] = snap[id(v)]
        n_valid = min(horizon, steps - t)
        a = np.stack([s.idle_action()] * horizon)
        a[:n_valid] = actions[t:t + n_valid]
        c = np.zeros(horizon)
        c[:n_valid] = crashes[t:t + n_valid]
        rows_.append(win)
        act_.append(a)
        crash_.append(c)
        valid_.append(np.arange(horizon) < n_valid)
        prev = np.zeros((s.nodes, width))
        if t > 0:  # the vehicles that the observation of t - 1 showed too, as they were then
            seen = {id(v) for v in tracked[t - 1]}
            for i, v in enumerate(tracked[t]):
                if id(v) in seen:
                    prev[i] = snaps[t - 1][id(v)]
        prev_.append(prev)
        step_.append(t)
    return rows_, act_, crash_, valid_, prev_, step_


def concatenate(parts: list[Windows]) -> Windows:
    """The windows of several recordings of one scene, in order; the meta is the first's, with every
    part's ``transitions`` summed and ``parts`` the list of the parts' metas."""
    scenes = {w.meta["scene"] for w in parts}
    widths = {w.rows.shape[-1] for w in parts}
    if len(scenes) != 1 or len(widths) != 1:
        raise ValueError(f"recordings of one scene and row width only, not {sorted(scenes)} with widths {sorted(widths)}")
    meta = {**parts[0].meta, "transitions": sum(w.meta["transitions"] for w in parts),
            "parts": [w.meta for w in parts]}
    return Windows(*(np.concatenate([getattr(w, f) for w in parts]) for f in ("rows", "actions", "crash", "valid")),
                   meta, np.concatenate([w.prev for w in parts]), np.concatenate([w.step for w in parts]))


def save(windows: Windows, path: str | os.PathLike) -> None:
    import io

    from ..storage import atomic_write

    buf = io.BytesIO()
    np.savez_compressed(buf, rows=windows.rows, actions=windows.actions, crash=windows.crash, valid=windows.valid,
                        prev=windows.prev, step=windows.step,
                        meta=np.array(json.dumps({**windows.meta, "format": FORMAT})))
    atomic_write(path, buf.getvalue())


def load(path: str | os.PathLike) -> Windows:
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(str(f["meta"]))
        version = meta.get("format", 1)
        if version != FORMAT or "prev" not in f.files:
            raise ValueError(
                f"{path}: a driving recording of format {version}, this version reads format {FORMAT} "
                "(format 2 added each vehicle's previous step, which the model needs); re-record it: "
                "delete the file and rerun `gnn-agent compare --scene ...`, or call "
                "gnn_agent.driving.data.record")
        w = Windows(f["rows"], f["actions"], f["crash"], f["valid"], meta, f["prev"], f["step"])
    if w.rows.shape[-1] != row_width(w.intent):
        raise ValueError(f"{path}: rows of {w.rows.shape[-1]} columns, but its meta says intent={w.intent} "
                         f"({row_width(w.intent)} columns)")
    return w
