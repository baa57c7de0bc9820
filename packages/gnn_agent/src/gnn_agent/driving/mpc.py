"""MPC in traffic: the env's own reward terms as a planner cost, policies, seeded episodes
(docs/driving.md section 3).

The cost of a predicted sequence is minus its expected return under the model's
collision probabilities: with p_t the probability of a crash in step t and
``alive_t = prod_{s<=t} (1 - p_s)``,

    cost_t = -alive_{t-1} (1 - p_t) r_t + crash_cost * alive_{t-1} p_t

where r_t is the env's reward of a crash-free step computed from the predicted ego
row (highway: speed and right-lane terms, normalized as highway-env does;
intersection: the speed term) and ``crash_cost`` stands for the episode the crash
ends (highway-env terminates at a crash). Two optional terms, off by default
(docs/driving.md section 3; measured in docs/driving-log.md section 3.1):
``progress_reward`` adds to r_t the ego's progress along its route in the step as a
fraction of a step at the scene's top speed (the ego follows its route, its
meta-actions set only its speed, so the progress is its predicted speed times the
step; a continuous ego's progress on the highway counts only forward);
``arrival_reward`` (intersection) adds a bonus at
the first predicted step in which the ego has arrived by highway-env's rule (on an
exit lane, 25 m or more past its start), and counts nothing after it, as the
episode ends there. ``overlap`` (off by default; on in the continuous intersection's
documented command, docs/driving.md section 3.4) joins p_t by noisy-or with
:func:`overlap_probability`, a geometric test of the predicted rows: whether the
ego's box and another vehicle's touch at a few times within the step. The learned
collision head, trained on the data policy's windows, gave 0.02 or less to every
step of the continuous intersection's chosen plans that crashed within 5 steps in
a copy of the env (docs/driving-log.md section 3.5). The planner is the package's CEM
(categorical over the meta-actions) through its cost-function interface; nothing
in the planner is driving-specific. A continuous scene (``highway-continuous``,
``intersection-continuous``) plans Gaussian CEM over ``[acceleration, steering]`` in [-1, 1]
with its base scene's cost, r_t (the reward and the progress term) times highway-env's on-road
factor, which only a continuous ego can make 0 (docs/driving.md sections 3.3 and 3.4).
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..extras import require
from ..planning import CEMConfig, CEMPlanner
from ..planning.objective import CostFunction
from .adapter import EGO_APPROACH, align_previous, lane_points, make_env, render, reset_env, scene

#: bytes of freed memory that :func:`reserve_heap` asks malloc to keep at the top of the heap
HEAP_PAD = 64 << 20
#: blocks below this size come from the heap, not from a mapping of their own (glibc's largest threshold)
MMAP_THRESHOLD = 32 << 20


def reserve_heap(pad: int = HEAP_PAD) -> bool:
    """Ask glibc's malloc to keep ``pad`` bytes of freed memory at the top of the heap and to serve
    blocks under 32 MB from the heap (``mallopt(M_TOP_PAD)`` and ``mallopt(M_MMAP_THRESHOLD)``, settings
    of the whole process). The vehicle GNN's rollouts allocate and free edge tensors of a few MB per
    step; glibc's default hands that memory back to the system after each and takes it again with a
    page fault per 4 KB page, which on the 2-core VM was 40% of a rollout's time (docs/driving.md
    section 3). The threshold is set too because setting the pad alone freezes glibc's self-adjusting
    threshold wherever it stands, which depends on what the process allocated before. The driving
    comparison calls it; call it once in a process that plans in traffic. Returns whether both were
    set: False off Linux, where there is no ``mallopt`` (not glibc), or where it refused."""
    if not 0 <= pad < 2**31:
        raise ValueError(f"pad: bytes in [0, 2**31), got {pad}")
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    # -3: M_MMAP_THRESHOLD, -2: M_TOP_PAD in glibc's malloc.h
    return bool(mallopt(-3, MMAP_THRESHOLD)) and bool(mallopt(-2, int(pad)))


def _lmap01(x: np.ndarray, low: float, high: float) -> np.ndarray:
    return np.clip((x - low) / (high - low), 0.0, 1.0)


def highway_reward(states: np.ndarray, lanes: int = 3, speed_range=(20.0, 30.0)) -> np.ndarray:
    """highway-env's normalized reward of a crash-free step from predicted rows (B, H, n, 7):
    (1 + 0.4 speed + 0.1 right lane) / 1.5 with the forward speed mapped from ``speed_range``. On a
    continuous scene the cost multiplies it by whether the ego is on the road (:func:`driving_cost`)."""
    ego = states[..., 0, :]
    speed = _lmap01(ego[..., 3], *speed_range)  # forward speed: vx on the straight road
    lane = np.clip(np.round(ego[..., 2] / 4.0), 0, lanes - 1) / max(lanes - 1, 1)
    return (1.0 + 0.4 * speed + 0.1 * lane) / 1.5


def on_highway(states: np.ndarray, lanes: int = 3) -> np.ndarray:
    """Whether the ego of states ``(..., n, w)`` is within half a lane, 2 m, of one of the highway's lane
    centres (y = 0, 4, ..., 4 (lanes - 1) m)."""
    y = states[..., 0, 2]
    return (y >= -2.0) & (y <= 4.0 * (lanes - 1) + 2.0)


def intersection_reward(states: np.ndarray, speed_range=(7.0, 9.0)) -> np.ndarray:
    """intersection-v0's reward of a crash-free step before arrival: the speed term. On a continuous
    scene the cost multiplies it by whether the ego is on the road (:func:`driving_cost`)."""
    ego = states[..., 0, :]
    return _lmap01(np.hypot(ego[..., 3], ego[..., 4]), *speed_range)


@functools.cache
def road_points(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Points along every lane centre of a scene's road, 0.5 m apart, and their half lane widths
    (:func:`~gnn_agent.driving.adapter.lane_points`)."""
    with reset_env(name) as env:
        return lane_points(env)


def on_road(states: np.ndarray, name: str) -> np.ndarray:
    """Whether the ego (row 0, road coordinates) of states ``(..., n, w)`` is within half a lane width of
    a lane centre of the scene's road: highway-env's ``on_road`` (``lane.on_lane`` of the closest lane)
    up to its choice of the closest lane, which weighs the heading too."""
    points, half = road_points(name)
    xy = states[..., 0, 1:3].reshape(-1, 2)
    inside = np.zeros(len(xy), dtype=bool)
    for c0 in range(0, len(xy), 256):  # (256, P) distances at a time
        d2 = ((xy[c0:c0 + 256, None, :] - points[None]) ** 2).sum(-1)
        inside[c0:c0 + 256] = (d2 <= half[None] ** 2).any(-1)
    return inside.reshape(states.shape[:-2])


#: the reward of a crash-free step of each base scene, from predicted rows
REWARDS: dict[str, Callable[[np.ndarray], np.ndarray]] = {"highway": highway_reward,
                                                           "intersection": intersection_reward}
#: the ego's top speed of a scene (m/s: the highest target speed of its meta-actions), the unit of progress
TOP_SPEED = {"highway": 30.0, "intersection": 9.0}
#: highway-env's IntersectionEnv.has_arrived: on an exit lane, at least this far along it (m)
EXIT_DISTANCE = 25.0
#: the name of :func:`has_arrived`'s rule on continuous intersection scenes, in their episodes' keys
ARRIVAL_RULE = "not-own-approach"


@functools.cache
def exit_lanes(name: str) -> np.ndarray:
    """The scene's exit lanes as rows ``[start x, start y, direction x, direction y, length, width]``,
    read from highway-env's road network (``il*`` to ``o*`` lanes, all straight); on a continuous scene
    not the ego's own approach's (:data:`~gnn_agent.driving.adapter.EGO_APPROACH`)."""
    rows = []
    own = EGO_APPROACH if scene(name).free_ego_at_exits else None
    with reset_env(name) as env:
        for (a, b, _), lane in env.unwrapped.road.network.lanes_dict().items():
            if a.startswith("il") and b.startswith("o") and b != own:
                start, end = np.asarray(lane.start, float), np.asarray(lane.end, float)
                rows.append([*start, *((end - start) / lane.length), lane.length, lane.width_at(0)])
    if not rows:
        raise ValueError(f"scene {name!r} has no exit lanes (il* -> o*) to arrive on")
    return np.asarray(rows)


def arrived(states: np.ndarray, lanes: np.ndarray) -> np.ndarray:
    """Whether the ego (row 0, road coordinates) of states ``(..., n, w)`` has arrived: within an
    exit lane's width and :data:`EXIT_DISTANCE` to its end along it."""
    xy = states[..., 0, 1:3][..., None, :] - lanes[:, :2]  # (..., L, 2)
    along = (xy * lanes[:, 2:4]).sum(-1)
    across = xy[..., 0] * lanes[:, 3] - xy[..., 1] * lanes[:, 2]
    inside = (along >= EXIT_DISTANCE) & (along <= lanes[:, 4]) & (np.abs(across) <= lanes[:, 5] / 2)
    return inside.any(-1)


def progress(states: np.ndarray, top_speed: float, forward_only: bool = False) -> np.ndarray:
    """The ego's progress along its route in a step, as a fraction of a step at ``top_speed``: its speed;
    with ``forward_only`` (a continuous highway ego, which steers itself) only its forward speed (vx, the
    road runs along x), so that the term cannot pay for speed backwards or across the road. Off the road
    it pays nothing, as the reward: :func:`driving_cost` multiplies both by the road factor
    (docs/driving-log.md section 3.8)."""
    ego = states[..., 0, :]
    if forward_only:
        return np.maximum(ego[..., 3], 0.0) / top_speed
    return np.hypot(ego[..., 3], ego[..., 4]) / top_speed


def driving_cost(name: str, crash_cost: float = 10.0, progress_reward: float = 0.0,
                 arrival_reward: float = 0.0, overlap: bool = False, dt: float = 1.0) -> CostFunction:
    """The planner cost of a scene (module docstring); the two optional terms are off at 0, the overlap
    term (with the model's step ``dt``, s) where ``overlap``."""
    s = scene(name)
    reward = REWARDS[s.base]
    lanes = exit_lanes(s.name) if arrival_reward else None
    top_speed = TOP_SPEED[s.base]
    # only a continuous ego can leave the road (a meta-action's controller keeps it on a lane); highway-env
    # pays nothing off it (``on_road_reward``), so the discrete scenes' cost leaves the factor out
    road = None
    if s.continuous:
        road = on_highway if s.base == "highway" else functools.partial(on_road, name=s.name)
    forward_only = s.continuous and s.base == "highway"

    def cost(states: np.ndarray, p: np.ndarray) -> np.ndarray:
        p = np.clip(p, 0.0, 1.0)
        alive_before = np.concatenate([np.ones_like(p[:, :1]), np.cumprod(1 - p, axis=1)[:, :-1]], axis=1)
        r = reward(states)
        if progress_reward:
            r = r + progress_reward * progress(states, top_speed, forward_only)
        if road is not None:
            r = r * road(states)
        if lanes is not None:
            now = arrived(states, lanes)
            before = np.concatenate([np.zeros_like(now[:, :1]), np.cumsum(now, axis=1)[:, :-1] > 0], axis=1)
            r = r + arrival_reward * (now & ~before)
            alive_before = alive_before * ~before  # the episode ended at the arrival: nothing counts after it
        return alive_before * (crash_cost * p - (1 - p) * r)

    if not overlap:
        return cost

    def cost_with_overlap(states: np.ndarray, p: np.ndarray) -> np.ndarray:
        return cost(states, with_overlap(p, states, dt))

    return cost_with_overlap


def with_overlap(p: np.ndarray, states: np.ndarray, dt: float = 1.0) -> np.ndarray:
    """The crash probability ``p`` (...) of the collision head joined by noisy-or with
    :func:`overlap_probability` of the predicted ``states`` (..., n, w): the planner's with ``overlap``."""
    return 1.0 - (1.0 - np.clip(p, 0.0, 1.0)) * (1.0 - overlap_probability(states, dt))


#: times within a step (fractions of it, back from its end) at which :func:`overlap_probability` tests the boxes
OVERLAP_TIMES = (0.0, 0.25, 0.5, 0.75)
#: the width of :func:`overlap_probability`'s logistic edge, in units of the boxes' summed half extents
OVERLAP_SOFTNESS = 0.05


@functools.cache
def vehicle_size() -> tuple[float, float]:
    """highway-env's vehicle length and width (m), the boxes of :func:`overlap_probability`."""
    require("driving")
    from highway_env.vehicle.kinematics import Vehicle

    return float(Vehicle.LENGTH), float(Vehicle.WIDTH)


def overlap_probability(states: np.ndarray, dt: float = 1.0, times: tuple[float, ...] = OVERLAP_TIMES,
                        softness: float = OVERLAP_SOFTNESS) -> np.ndarray:
    """States ``(..., n, w)`` (rows as :mod:`~gnn_agent.driving.adapter` gives them: every other row's
    position and velocity relative to the ego, headings absolute) -> ``(...)`` a probability that the
    ego's box touches another vehicle's within the step that ends at the state.

    At each time ``tau`` of ``times`` (fractions of the step ``dt``, back from its end) every other
    vehicle's relative position is taken back along its relative velocity, ``r - tau dt v``, and read in
    the ego's heading frame; against it stand the half extents of the two boxes' Minkowski sum's bounding
    box in that frame (``L/2 + L/2 |cos phi| + W/2 |sin phi|`` along, ``W/2 + L/2 |sin phi| + W/2 |cos phi|``
    across, ``phi`` the headings' difference, ``L, W`` :func:`vehicle_size`), exact for parallel and
    perpendicular headings and larger than the true overlap region between them. ``q``, the larger of the
    two ratios, is under 1 where the bounding boxes overlap; a vehicle's probability is a logistic of
    ``(1 - q) / softness`` at its closest time, 0 where it is absent, and the vehicles combine by noisy-or.
    Within the step every vehicle is taken to move straight at its end-of-step relative velocity (a turning
    ego's yaw and slip are not followed), and a touch between two of the ``times`` can be missed
    (docs/driving.md section 3.4)."""
    length, width = vehicle_size()
    states = np.asarray(states, dtype=np.float64)
    ego, other = states[..., 0, :], states[..., 1:, :]
    cos_e, sin_e = ego[..., 5:6], ego[..., 6:7]
    cos_phi = np.abs(cos_e * other[..., 5] + sin_e * other[..., 6])
    sin_phi = np.abs(cos_e * other[..., 6] - sin_e * other[..., 5])
    along_extent = length / 2 * (1 + cos_phi) + width / 2 * sin_phi
    across_extent = width / 2 * (1 + cos_phi) + length / 2 * sin_phi
    q = np.full(other.shape[:-1], np.inf)
    for tau in times:
        x = other[..., 1] - tau * dt * other[..., 3]
        y = other[..., 2] - tau * dt * other[..., 4]
        along, across = np.abs(x * cos_e + y * sin_e), np.abs(y * cos_e - x * sin_e)
        q = np.minimum(q, np.maximum(along / along_extent, across / across_extent))
    p = 0.5 * (1.0 + np.tanh((1.0 - q) / (2.0 * softness)))  # the logistic, without overflow
    p = np.where(other[..., 0] > 0.5, p, 0.0)
    return 1.0 - np.prod(1.0 - p, axis=-1)


# ------------------------------------------------------------------ policies
class RandomDriver:
    """Uniform random actions: a meta-action, or with ``continuous`` a vector of ``actions`` values in [-1, 1]."""

    def __init__(self, actions: int, seed: int = 0, continuous: bool = False) -> None:
        self.actions, self.rng, self.continuous = actions, np.random.default_rng(seed), continuous

    def __call__(self, obs: np.ndarray):
        if self.continuous:
            return self.rng.uniform(-1.0, 1.0, self.actions)
        return int(self.rng.integers(self.actions))

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)


class ConstantDriver:
    def __init__(self, action) -> None:
        self.action = action

    def __call__(self, obs: np.ndarray):
        return np.array(self.action) if isinstance(self.action, np.ndarray) else self.action

    def reset(self, seed: int) -> None:
        pass


class MPCDriver:
    """CEM on a world model with :func:`driving_cost`; the observation is the model's state.

    For a model with ``history`` (driving.model) the driver keeps the last observation of the
    episode and hands the planner the state with history: the observation and, aligned to its
    vehicles (:func:`~gnn_agent.driving.adapter.align_previous`), the previous one. For a model with
    ``intent`` the observation must have the intent columns (an env made with ``intent=True``;
    :func:`run_episode` makes it so from the driver's ``intent``); a mismatch raises."""

    def __init__(self, model, name: str, cem: CEMConfig | None = None, crash_cost: float = 10.0,
                 seed: int = 0, progress_reward: float = 0.0, arrival_reward: float = 0.0,
                 overlap: bool = False) -> None:
        self.dt = float(getattr(getattr(model, "config", None), "dt", 1.0))
        self.planner = CEMPlanner(model, cem or CEMConfig(horizon=5, population=64, elites=8, iterations=3),
                                  seed=seed, cost=driving_cost(name, crash_cost, progress_reward, arrival_reward,
                                                               overlap, self.dt))
        self.seed = seed
        self.history = bool(getattr(model, "history", False))
        #: whether the model reads intent: the env must then observe it (run_episode)
        self.intent = bool(getattr(model, "intent", False))
        self._check_width = getattr(model, "check_width", None)
        self.last: np.ndarray | None = None

    def state(self, obs: np.ndarray) -> np.ndarray:
        """The planner's state of an observation (and of the episode's previous one, remembered)."""
        from .model import with_previous

        obs = np.asarray(obs, dtype=np.float64)
        if self._check_width is not None:  # the env's observation and the model's rows agree on intent
            self._check_width(obs.shape[-1])
        if not self.history:
            return obs
        previous = None if self.last is None else align_previous(self.last, obs, self.dt)
        self.last = obs
        return with_previous(obs, previous)

    def __call__(self, obs: np.ndarray):
        first = self.planner.plan(self.state(obs)[None])[0]
        return int(np.argmax(first)) if self.planner.discrete else first  # continuous: the values, within the bound

    def reset(self, seed: int) -> None:
        self.planner.reset()
        self.planner.rng = np.random.default_rng(seed)
        self.last = None


@dataclass
class Episode:
    ret: float
    crashed: bool
    arrived: bool
    steps: int
    latencies: list[float] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list, repr=False)


def has_arrived(env, name: str) -> bool:
    """Whether the env's ego has arrived (scenes with exits; False elsewhere): highway-env's
    ``has_arrived``, which reads the ego's closest lane, and on a continuous scene only on the road,
    as its reward pays the arrival (a free-steering ego can be metres off the exit lane it is closest
    to; a meta-action's controller keeps the ego on its lane), and not on its own approach's exit
    (:data:`~gnn_agent.driving.adapter.EGO_APPROACH`: highway-env's rule pays a free-steering ego for swerving into the oncoming
    lane beside its start, which SB3's PPO learned; a meta-action's route never goes there). The env
    itself still ends such an episode and pays its arrival reward: the episode's return includes it."""
    u = env.unwrapped
    if not hasattr(u, "has_arrived"):
        return False
    if not scene(name).free_ego_at_exits:
        return bool(u.has_arrived(u.vehicle))
    return bool(u.has_arrived(u.vehicle) and u.vehicle.on_road and u.vehicle.lane_index[1] != EGO_APPROACH)


def run_episode(name: str, policy, seed: int, record: bool = False, env=None) -> Episode:
    """One seeded episode (``env.reset(seed=seed)``); ``policy(obs) -> action``. The env made here
    observes intent where the policy's ``intent`` is True (MPCDriver on a model with intent)."""
    own = env is None
    if own:
        env = make_env(name, render_mode="rgb_array" if record else None, intent=getattr(policy, "intent", False))
    obs, _ = env.reset(seed=seed)
    policy.reset(seed)
    if hasattr(policy, "bind"):  # a policy that plans on the env itself (driving.oracle)
        policy.bind(env)
    ep = Episode(0.0, False, False, 0)
    if record:
        ep.frames.append(render(env))
    done = False
    while not done:
        start = time.perf_counter()
        action = policy(obs)
        ep.latencies.append(time.perf_counter() - start)
        obs, reward, terminated, truncated, info = env.step(action)
        ep.ret += float(reward)
        ep.steps += 1
        ep.crashed = ep.crashed or bool(info["crashed"])
        done = terminated or truncated
        if record:
            ep.frames.append(render(env))
    ep.arrived = has_arrived(env, name)
    if own:
        env.close()
    return ep


def mean_ci(x) -> tuple[float, float]:
    """Mean and the half-width of its normal 95% interval."""
    x = np.asarray(x, float)
    if len(x) < 2:
        return float(x.mean()), float("nan")
    return float(x.mean()), float(1.96 * x.std(ddof=1) / np.sqrt(len(x)))


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson 95% interval of a rate k / n."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, float(centre - half)), min(1.0, float(centre + half))  # no -0.00 from rounding


def summarize(method: str, episodes: list[Episode]) -> dict:
    rets = [e.ret for e in episodes]
    crashes = sum(e.crashed for e in episodes)
    arrivals = sum(e.arrived for e in episodes)
    lat = np.concatenate([e.latencies for e in episodes]) * 1e3
    m, ci = mean_ci(rets)
    return {"method": method, "episodes": len(episodes), "return": m, "return_ci": ci,
            "crash_rate": crashes / len(episodes), "crash_ci": wilson(crashes, len(episodes)),
            "arrival_rate": arrivals / len(episodes), "arrival_ci": wilson(arrivals, len(episodes)),
            "steps": float(np.mean([e.steps for e in episodes])),
            "latency_median_ms": float(np.median(lat)), "latency_p95_ms": float(np.percentile(lat, 95))}
