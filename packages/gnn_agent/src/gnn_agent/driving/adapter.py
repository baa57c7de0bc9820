"""highway-env scenes as the graph states the driving world model takes (docs/driving.md section 1).

A state is highway-env's own Kinematics observation, unnormalized: ``(n, 7)`` rows
``[presence, x, y, vx, vy, cos_h, sin_h]``, the ego first, in the env's convention
(``absolute=False``): the ego row in road coordinates, every other row's position and
velocity relative to the ego; rows of absent vehicles are zeros (presence 0). The
vehicles are the ``n - 1`` nearest by lane distance within the env's perception
distance, behind the ego too (``see_behind=True``: a tailgater is a collision risk).

:func:`make_env` configures that observation, so a policy reads the env's observation
as the model's state; :func:`road_rows` builds the same rows from the road's vehicles
(and returns them, so the recorder can follow each vehicle over the next steps), and
:func:`graph` turns rows into the model's frame: positions relative to the ego,
absolute velocities and headings, a presence mask and the ego's road position.

Intent (``intent=True``, off by default; docs/driving.md section 2.2): each row also gets
``cos_d, sin_d``, the unit direction from the vehicle to the end of its planned route
(zeros for a vehicle with none), as highway-env's own Kinematics observation gives them with
``observe_intentions=True``: an extra observation (a turn signal, in effect) that the
default intersection-v0 observation does not give.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..extras import require

#: the Kinematics features of a row, in order
FEATURES = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
N_FEATURES = len(FEATURES)
#: the intent features a row gets with ``intent=True``: the direction to the end of the vehicle's route
INTENT_FEATURES = ("cos_d", "sin_d")
#: whether the rows, recordings, model and comparison use intent unless told (docs/driving.md section 2.2:
#: off on both scenes, an observation the default envs do not give)
DEFAULT_INTENT = False


def row_width(intent: bool) -> int:
    """Columns of a row: the Kinematics features, and the intent features where ``intent``."""
    return N_FEATURES + (len(INTENT_FEATURES) if intent else 0)


#: the continuous scene's steering at action 1 (rad): highway-env's default, pi/4, turns the ego by about 4 rad in
#: one 1 s decision step at 25 m/s (docs/driving.md section 3.3)
STEERING_RANGE = float(np.pi / 36)
#: the continuous intersection's steering at action 1 (rad): highway-env's bicycle turns on a radius that does not
#: depend on the speed, and the right turn's lane (radius 9 m) needs 0.524 rad, pi/6 to within the lane's width, the
#: left turn's (13 m) 0.37 (docs/driving.md section 3.4; highway-env's own intersection-v1 steers +-pi/3)
INTERSECTION_STEERING_RANGE = float(np.pi / 6)
#: the intersection's arm the ego starts on: highway-env starts its first controlled vehicle (the ego; in the two-car
#: scene the second starts on arm 1) on the lane ``o0 -> ir0``, and its destination is never ``o0`` (the config sets
#: ``o1``; ``IntersectionEnv._make_vehicles`` draws from ``o1``..``o3`` where it sets none)
EGO_ARM = 0
#: the node of the ego's own approach; on a continuous scene the exit ``il0 -> o0`` is a turn back, not an arrival
#: (driving.mpc.has_arrived, driving.mpc.exit_lanes)
EGO_APPROACH = f"o{EGO_ARM}"


@dataclass(frozen=True)
class Scene:
    """A highway-env scene as the driving code uses it."""

    name: str
    env_id: str
    #: nodes of the graph (the ego and up to nodes - 1 vehicles)
    nodes: int
    #: the ego's action width (discrete: the meta-actions, one-hot; continuous: acceleration and steering)
    #: and the index of IDLE (continuous: unused, the zero action stands for it, :meth:`idle_action`)
    actions: int
    idle: int
    #: road coordinates the model sees as node features (highway: y, the lane; the road is
    #: the same along x) and their scale in metres
    absolute_axes: tuple[int, ...]
    absolute_scale: float
    #: the env's own config keys that the driving code overrides (beside the observation)
    overrides: tuple[tuple[str, Any], ...] = ()
    #: whether the model starts the ego from highway-env's kinematic bicycle under the action (a continuous
    #: scene's ego, a plain Vehicle; :func:`kinematic_parameters`) rather than from constant velocity
    ego_kinematics: bool = False

    @property
    def continuous(self) -> bool:
        """Whether the env's actions are highway-env's ContinuousAction (read from :attr:`overrides`)."""
        return dict(self.overrides).get("action", {}).get("type") == "ContinuousAction"

    @property
    def base(self) -> str:
        """The scene whose reward and road this one shares (itself, or ``highway`` for ``highway-continuous``,
        ``intersection`` for ``intersection-continuous``)."""
        return self.name.removesuffix("-continuous")

    @property
    def free_ego_at_exits(self) -> bool:
        """Whether the ego steers itself at an intersection's exits (a continuous intersection scene): there
        an arrival counts only on the road and not back on its own approach (driving.mpc.has_arrived)."""
        return self.continuous and self.base == "intersection"

    @property
    def steering_range(self) -> float:
        """A continuous scene's steering at action 1 (rad), read from :attr:`overrides`."""
        if not self.continuous:
            raise ValueError(f"scene {self.name!r} has meta-actions: no steering range")
        return float(dict(self.overrides)["action"]["steering_range"][1])

    def idle_action(self):
        """The action that keeps the ego as it goes: IDLE, or zeros (no acceleration, no steering)."""
        return np.zeros(self.actions) if self.continuous else self.idle


SCENES = {
    "highway": Scene("highway", "highway-fast-v0", nodes=10, actions=5, idle=1, absolute_axes=(1,),
                     absolute_scale=4.0),
    "intersection": Scene("intersection", "intersection-v0", nodes=10, actions=3, idle=1, absolute_axes=(0, 1),
                          absolute_scale=50.0),
    # highway-env's ContinuousAction: [acceleration, steering] in [-1, 1], mapped linearly to +-5 m/s^2 and to
    # +-STEERING_RANGE rad (docs/driving.md section 3.3; highway-env's default steering range is +-pi/4)
    "highway-continuous": Scene("highway-continuous", "highway-fast-v0", nodes=10, actions=2, idle=-1,
                                absolute_axes=(1,), absolute_scale=4.0,
                                overrides=(("action", {"type": "ContinuousAction",
                                                       "steering_range": [-STEERING_RANGE, STEERING_RANGE]}),)),
    # intersection-v0 with the same ContinuousAction (a plain kinematic ego, no route of its own), steering
    # +-INTERSECTION_STEERING_RANGE (docs/driving.md section 3.4)
    "intersection-continuous": Scene("intersection-continuous", "intersection-v0", nodes=10, actions=2, idle=-1,
                                     absolute_axes=(0, 1), absolute_scale=50.0,
                                     overrides=(("action", {"type": "ContinuousAction", "steering_range": [
                                         -INTERSECTION_STEERING_RANGE, INTERSECTION_STEERING_RANGE]}),),
                                     ego_kinematics=True),
}


def scene(name: str | Scene) -> Scene:
    if isinstance(name, Scene):
        return name
    if name not in SCENES:
        raise ValueError(f"unknown driving scene {name!r}; available: {sorted(SCENES)}")
    return SCENES[name]


def kinematic_parameters(name: str | Scene) -> list[float]:
    """The parameters of the model's kinematic prior for a continuous scene's ego (driving.model.kinematic_prior),
    read from highway-env: simulation steps per decision, the acceleration and steering at action 1, half
    the ego's length."""
    s = scene(name)
    if not s.continuous:
        raise ValueError(f"scene {s.name!r} has meta-actions: its ego follows a controller, not the kinematic bicycle")
    with reset_env(s) as env:
        u = env.unwrapped
        substeps = u.config["simulation_frequency"] // u.config["policy_frequency"]
        for name, (low, high) in (("acceleration", u.action_type.acceleration_range),
                                  ("steering", u.action_type.steering_range)):
            if low != -high:  # the prior maps action 1 to ``high`` and -1 to ``-high``
                raise ValueError(f"scene {s.name!r}: the {name} range {low, high} is not symmetric")
        return [float(substeps), float(u.action_type.acceleration_range[1]), float(u.action_type.steering_range[1]),
                float(u.vehicle.LENGTH) / 2]


def kinematics_config(nodes: int, intent: bool = DEFAULT_INTENT) -> dict[str, Any]:
    """highway-env's observation config whose rows are the model's states (with ``intent``, the
    destination directions too)."""
    features = list(FEATURES) + (list(INTENT_FEATURES) if intent else [])
    return {"type": "Kinematics", "vehicles_count": nodes, "features": features, "absolute": False,
            "normalize": False, "clip": False, "see_behind": True, "order": "sorted", "observe_intentions": intent}


def make_env(name: str | Scene, render_mode: str | None = None, intent: bool = DEFAULT_INTENT, **config: Any):
    """``gym.make`` of the scene with the Kinematics rows as its observation (with ``intent``, the
    rows' intent columns too; ``config`` updates the env's config)."""
    require("driving")
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)

    s = scene(name)
    full = {"observation": kinematics_config(s.nodes, intent), **dict(s.overrides), **config}
    if render_mode == "rgb_array":  # highway-env draws on a display surface otherwise (black with no display)
        full.setdefault("offscreen_rendering", True)
    return gym.make(s.env_id, config=full, render_mode=render_mode)


@contextlib.contextmanager
def reset_env(name: str | Scene):
    """The scene's env, reset with seed 0 and closed after: for reading its road and settings."""
    env = make_env(name)
    try:
        env.reset(seed=0)
        yield env
    finally:
        env.close()


def render(env) -> np.ndarray:
    """``env.render()`` of an env made with ``render_mode="rgb_array"``, drawn offscreen.

    highway-env's viewer turns itself off when ``SDL_VIDEODRIVER=dummy`` (as the test suite
    and the Makefile run), which leaves black frames; offscreen drawing needs no display, so
    the viewer is turned back on."""
    frame = env.render()
    viewer = getattr(env.unwrapped, "viewer", None)
    if viewer is not None and not viewer.enabled and viewer.offscreen:
        viewer.enabled = True
        frame = env.render()
    return frame


def lane_points(env, keys=None, spacing: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Points along lane centres of the env's road, ``spacing`` metres apart (each lane's end too), and
    each point's half lane width: the lanes ``keys`` (lane indices, in order: a route's centreline), or
    every lane of the road network."""
    network = env.unwrapped.road.network
    lanes = [network.get_lane(k) for k in keys] if keys is not None else list(network.lanes_dict().values())
    points, half = [], []
    for lane in lanes:
        s = np.append(np.arange(0.0, lane.length, spacing), lane.length)
        points.append(np.array([lane.position(x, 0.0) for x in s]))
        half.append(np.array([lane.width_at(x) / 2 for x in s]))
    return np.concatenate(points), np.concatenate(half)


def vehicle_row(vehicle, origin=None, intent: bool = DEFAULT_INTENT) -> np.ndarray:
    """One Kinematics row of a vehicle, relative to ``origin`` (a vehicle) in position and velocity;
    with ``intent`` also the direction to the end of its route (not relative: a unit vector)."""
    row = np.array([1.0, *vehicle.position, *vehicle.velocity, *vehicle.direction,
                    *(vehicle.destination_direction if intent else ())])
    if origin is not None:
        row[1:5] -= np.array([*origin.position, *origin.velocity])
    return row


def road_rows(env, nodes: int, vehicle=None, intent: bool = DEFAULT_INTENT) -> tuple[np.ndarray, list]:
    """``(rows (nodes, 7 or 9), vehicles)``: the state of the scene around ``vehicle`` (default:
    the env's ego) read from the road, and the vehicles of its rows (the ego first)."""
    u = env.unwrapped
    ego = vehicle if vehicle is not None else u.vehicle
    near = u.road.close_objects_to(ego, u.PERCEPTION_DISTANCE, count=nodes - 1, see_behind=True, sort=True)
    rows = np.zeros((nodes, row_width(intent)))
    rows[0] = vehicle_row(ego, intent=intent)
    for i, v in enumerate(near, start=1):
        rows[i] = vehicle_row(v, ego, intent)
    return rows, [ego, *near]


@dataclass
class Graph:
    """The model's view of rows: ``nodes`` (n, 6) = [x, y, vx, vy, cos_h, sin_h] with positions
    relative to the ego and absolute velocities, ``mask`` (n,) presence, ``origin`` (2,) the ego's
    road position."""

    nodes: np.ndarray
    mask: np.ndarray
    origin: np.ndarray


def graph(rows: np.ndarray) -> Graph:
    """Rows (..., n, 7) -> :class:`Graph` (batched alike)."""
    import torch

    from .model import rows_to_frame

    frame, mask, origin = rows_to_frame(torch.as_tensor(np.asarray(rows, dtype=np.float64)))
    return Graph(frame.numpy(), mask.numpy(), origin.numpy())


def absolute_rows(rows: np.ndarray) -> np.ndarray:
    """Kinematics rows (n, 7 or 9), others relative to the ego -> every row in road coordinates."""
    out = np.array(rows, dtype=np.float64, copy=True)
    present = out[1:, 0] > 0.5
    out[1:, 1:5] += out[:1, 1:5] * present[:, None]
    return out


def align_previous(previous: np.ndarray, rows: np.ndarray, dt: float = 1.0, tolerance: float = 4.0) -> np.ndarray:
    """The previous observation's rows (n, w) reordered to the vehicles of ``rows`` (n, w), the
    observation one step (``dt`` s) later: row i of the result is the previous row of the vehicle
    in row i of ``rows`` (presence 0 where none matches), as the model's history takes it
    (driving.model.with_previous).

    Kinematics rows carry no vehicle ids and are sorted by distance, so vehicles are matched by
    position: each previous vehicle moved on at constant velocity for ``dt``, then the closest
    pairs first, none farther than ``tolerance`` metres (IDM accelerates by at most a few m/s^2;
    lanes are 4 m apart). The ego is row 0 in both."""
    prev, now = absolute_rows(previous), absolute_rows(rows)
    out = np.zeros_like(prev)
    if prev[0, 0] < 0.5 or now[0, 0] < 0.5:
        return out
    out[0] = previous[0]
    pi = np.flatnonzero(prev[1:, 0] > 0.5) + 1
    ci = np.flatnonzero(now[1:, 0] > 0.5) + 1
    if not len(pi) or not len(ci):
        return out
    guess = prev[pi, 1:3] + dt * prev[pi, 3:5]
    dist = np.linalg.norm(now[ci, None, 1:3] - guess[None], axis=-1)  # (current, previous)
    used_c, used_p = set(), set()
    for flat in np.argsort(dist, axis=None):
        c, p = np.unravel_index(flat, dist.shape)
        if dist[c, p] > tolerance:
            break
        if c in used_c or p in used_p:
            continue
        used_c.add(c)
        used_p.add(p)
        out[ci[c]] = previous[pi[p]]
    return out
