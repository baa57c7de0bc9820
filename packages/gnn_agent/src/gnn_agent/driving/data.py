"""Ground-truth transitions of a driving scene, as windows of K steps (docs/driving.md section 2).

A window starts at a decision step t of an episode with the vehicles of the state
at t (:func:`~gnn_agent.driving.adapter.road_rows`) and follows those same vehicles
for K steps: ``rows`` (N, K+1, n, 7) in road coordinates (every row absolute, so
each step's Kinematics rows are one subtraction away, :func:`kinematics_rows`),
``actions`` (N, K) the ego's meta-actions, ``crash`` (N, K) whether the ego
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

Files: one compressed ``.npz`` (``allow_pickle=False``) with those arrays and a
JSON ``meta`` string (``meta["format"]`` = :data:`FORMAT`), written atomically, as
billiards-env's datasets. Files of format 1 (no ``prev``) are refused with the
command that re-records them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .adapter import DEFAULT_INTENT, make_env, road_rows, row_width, scene, vehicle_row

HORIZON = 5
#: the version of the recording format (1: no ``prev`` and ``step``; its files have no ``format`` key)
FORMAT = 2


@dataclass
class Windows:
    rows: np.ndarray  # (N, K+1, n, 7) absolute rows ((..., 9) with intent)
    actions: np.ndarray  # (N, K) int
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


def sticky_random(n_actions: int, rng: np.random.Generator) -> Callable[[int, int], int]:
    """The data policy: per episode a stickiness q ~ U(0, 1); each step keeps the last action
    with probability q, else draws one uniformly (random actions with runs, as STOVE's)."""
    q = rng.random()

    def act(t: int, last: int) -> int:
        return last if t > 0 and rng.random() < q else int(rng.integers(n_actions))

    return act


def record(name: str, transitions: int, seed: int = 0, horizon: int = HORIZON, policy=None,
           progress: Callable[[int], None] | None = None, intent: bool = DEFAULT_INTENT) -> Windows:
    """Run seeded episodes (seeds seed, seed + 1, ...) until ``transitions`` env steps are
    recorded; one window per step. ``policy(rows, rng) -> action`` overrides the data policy;
    ``intent``: rows with the intent columns (module docstring)."""
    s = scene(name)
    env = make_env(s, intent=intent)
    width = row_width(intent)
    rng = np.random.default_rng(seed)
    out_rows, out_act, out_crash, out_valid, out_prev, out_step = [], [], [], [], [], []
    done_steps, episode = 0, 0
    while done_steps < transitions:
        env.reset(seed=seed + episode)
        episode += 1
        u = env.unwrapped
        act = sticky_random(s.actions, rng)
        snaps, tracked, actions, crashes = [], [], [], []
        last, finished = s.idle, False
        while not finished and done_steps < transitions:
            rows, vehicles = road_rows(env, s.nodes, intent=intent)
            snaps.append({id(v): vehicle_row(v, intent=intent) for v in u.road.vehicles})
            tracked.append(vehicles)
            a = act(len(actions), last) if policy is None else int(policy(rows, rng))
            _, _, terminated, truncated, info = env.step(a)
            actions.append(a)
            crashes.append(bool(info["crashed"]))
            last, finished = a, terminated or truncated
            done_steps += 1
            if progress:
                progress(1)
        snaps.append({id(v): vehicle_row(v, intent=intent) for v in u.road.vehicles})
        steps = len(actions)
        for t in range(steps):
            win = np.zeros((horizon + 1, s.nodes, width))
            for k in range(min(horizon, steps - t) + 1):
                snap = snaps[t + k]
                for i, v in enumerate(tracked[t]):
                    if id(v) in snap:
                        win[k, i] = snap[id(v)]
            n_valid = min(horizon, steps - t)
            a = np.full(horizon, s.idle)
            a[:n_valid] = actions[t:t + n_valid]
            c = np.zeros(horizon)
            c[:n_valid] = crashes[t:t + n_valid]
            out_rows.append(win)
            out_act.append(a)
            out_crash.append(c)
            out_valid.append(np.arange(horizon) < n_valid)
            prev = np.zeros((s.nodes, width))
            if t > 0:  # the vehicles that the observation of t - 1 showed too, as they were then
                seen = {id(v) for v in tracked[t - 1]}
                for i, v in enumerate(tracked[t]):
                    if id(v) in seen:
                        prev[i] = snaps[t - 1][id(v)]
            out_prev.append(prev)
            out_step.append(t)
    env.close()
    meta = {"scene": s.name, "env_id": s.env_id, "nodes": s.nodes, "actions": s.actions, "seed": seed,
            "episodes": episode, "transitions": done_steps, "horizon": horizon, "policy": "sticky-random"
            if policy is None else getattr(policy, "__name__", "custom"), "format": FORMAT}
    if intent:  # only where on: the files without it keep their meta
        meta["intent"] = True
    return Windows(np.stack(out_rows).astype(np.float32), np.stack(out_act).astype(np.int64),
                   np.stack(out_crash).astype(np.float32), np.stack(out_valid), meta,
                   np.stack(out_prev).astype(np.float32), np.array(out_step, dtype=np.int64))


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
