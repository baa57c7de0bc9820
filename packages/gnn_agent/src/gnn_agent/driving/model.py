"""A vehicle interaction network: the driving world model (docs/driving.md section 2).

The same architecture as the billiards GNN (docs/design.md section 5) where the
physics allows it: one round of messages, a factored first edge layer
``W_r x_i + W_s x_j + W_e e_ij``, summed messages, a node MLP that corrects a
physical prior (here constant velocity; on the continuous intersection the ego's is
highway-env's kinematic bicycle under the action, :func:`kinematic_prior`), and a contact
head on the ego's edges combined by noisy-or into the step's collision probability. It is a separate
module because the billiards network's priors do not hold on a road: no box and
no walls to bounce off, no ego that stops at its first touch, no commanded
velocity to start the ego from (a meta-action sets a controller's target, not a
velocity), and vehicles come and go (a presence mask instead of a fixed set).

States are highway-env's Kinematics rows (:mod:`gnn_agent.driving.adapter`); the
network works in the ego's frame of the current step: positions relative to the
ego, absolute velocities and headings, a presence mask, and the ego's road
position (``origin``), of which only the axes the scene names enter as features.

History (``history=True``, checkpoint format 2): a Kinematics frame shows where each
vehicle is and how fast it goes, not how its IDM controller is accelerating or
whether it has begun a lane change. So the network also takes the same vehicles'
rows one step earlier (:func:`with_previous`: a state of ``2 * 7`` columns, the rows
and, aligned to them, the previous rows; presence 0 where a vehicle was not seen)
and gives each node its change of velocity and of heading over that step and its
last step's residual against constant velocity, in its own heading frame, with a
flag where the previous row exists. In a rollout the previous state of step k + 1 is
the model's own prediction of step k. The ego's own node reads none of it unless
``ego_history``: trained on sticky random actions, where the last action predicts the
next, a model whose ego saw its own last step predicted the ego better but planned
worse (docs/driving-log.md section 2.1).

Intent (``intent=True``, off by default; docs/driving.md section 2.2): rows of 9 columns, the
Kinematics rows and each vehicle's ``cos_d, sin_d`` (the direction to the end of its planned
route, highway-env's ``observe_intentions``; zeros where a vehicle has none). Each node reads
that direction in its own heading frame (along and across its heading) and a flag where it
exists, as an input, not a predicted target: a rollout carries the first state's intent columns
unchanged to every predicted step (a route does not change within a few steps; the direction to
its end turns slowly as the vehicle moves, which the model does not follow).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from ..models.gnn import _mlp  # the same layer stack as the billiards GNN
from ..planning.objective import ActionSpec
from .adapter import INTENT_FEATURES, N_FEATURES, row_width

#: per node: x, y, vx, vy, cos_h, sin_h (positions relative to the ego)
FRAME = 6
#: edge inputs: relative position and velocity, both also in the receiver's heading frame,
#: distance now and after a step at constant velocity
EDGE_FEATURES = 10
#: history node inputs: velocity change (2) and last step's position residual (2) in the vehicle's
#: heading frame, heading change (1), a flag where the previous row exists (1)
HISTORY_FEATURES = 6
#: intent node inputs: the direction to the route's end in the vehicle's heading frame (2), a flag where
#: the vehicle has a route (1)
INTENT_INPUTS = 3
#: leader node inputs: a flag where a vehicle has one, the gap, its inverse, the closing speed
LEADER_FEATURES = 4
#: half the width of the corridor ahead in which a vehicle is a leader (m; lanes are 4 m wide)
LEADER_HALF_WIDTH = 2.0
FAR_LOGIT = -30.0
FORMAT = "gnn-agent/driving-gnn/2"
#: columns of a state row (``[presence, x, y, vx, vy, cos_h, sin_h]``, driving.adapter.FEATURES); a state with
#: history has twice as many
ROW = N_FEATURES
#: columns of the intent (``cos_d, sin_d``, driving.adapter.INTENT_FEATURES) after a row's Kinematics columns
INTENT = len(INTENT_FEATURES)


@dataclass
class DrivingModelConfig:
    scene: str
    actions: int
    absolute_axes: list[int]
    absolute_scale: float
    hidden: int = 64
    dt: float = 1.0  # seconds per env step (policy_frequency 1 Hz in both scenes)
    pos_scale: float = 20.0
    vel_scale: float = 10.0
    #: std of the 1-step residuals against constant velocity, rows ego / others, columns as FRAME
    delta_std: list[list[float]] = field(default_factory=lambda: [[1.0] * FRAME, [1.0] * FRAME])
    #: whether the network reads each vehicle's previous step (module docstring)
    history: bool = True
    #: scales of the history inputs: velocity change (m/s), position residual (m), heading change (rad)
    history_scale: list[float] = field(default_factory=lambda: [1.0, 1.0, 0.05])
    #: whether the ego's own node reads its previous step too (off: the other vehicles' only; module docstring)
    ego_history: bool = False
    #: whether each node also reads the vehicle ahead of it in its lane (IDM's input; :func:`leader_features`)
    leader: bool = False
    #: whether the rows have the intent columns and the nodes read them (module docstring); False, not
    #: adapter.DEFAULT_INTENT: a checkpoint written before this field has no intent
    intent: bool = False
    #: whether the ego's action is a continuous vector (highway-env's ContinuousAction: acceleration and
    #: steering in [-1, 1]) instead of a one-hot meta-action; False: a checkpoint written before this field
    continuous: bool = False
    #: the ego's prior on a continuous scene whose ego is highway-env's kinematic bicycle (``Scene.ego_kinematics``):
    #: [substeps per decision, acceleration at action 1 (m/s^2), steering at action 1 (rad), half the car's length
    #: (m)] (:func:`kinematic_prior`); None: constant velocity, as for every other vehicle
    ego_kinematics: list[float] | None = None

    @property
    def row(self) -> int:
        """Columns of a state's rows (a state with history has twice as many)."""
        return row_width(self.intent)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DrivingModelConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(data, dict) or set(data) - names:
            raise ValueError(f"not a driving model config: {data!r}")
        return cls(**data)


# ------------------------------------------------------------------ frames
def rows_to_frame(rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Kinematics rows (..., n, 7) -> frame (..., n, 6), presence mask (..., n) bool, origin (..., 2).

    The ego's row is in road coordinates, the others relative to it in position and
    velocity; the frame keeps positions relative (the ego at 0) and makes velocities absolute."""
    mask = rows[..., 0] > 0.5
    mask = torch.cat([torch.ones_like(mask[..., :1]), mask[..., 1:]], dim=-1)
    ego = rows[..., :1, 1:]
    pos = torch.cat([torch.zeros_like(ego[..., :2]), rows[..., 1:, 1:3]], dim=-2)
    vel = torch.cat([ego[..., 2:4], rows[..., 1:, 3:5] + ego[..., 2:4]], dim=-2)
    frame = torch.cat([pos, vel, rows[..., 5:7]], dim=-1) * mask[..., None]
    return frame, mask, rows[..., 0, 1:3]


def frame_to_rows(frame: torch.Tensor, mask: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`rows_to_frame` for a frame whose ego may have moved off 0 (a
    predicted step): rows relative to the ego's new position."""
    ego = frame[..., :1, :]
    rel = torch.cat([frame[..., :4] - ego[..., :4], frame[..., 4:]], dim=-1)
    ego_row = torch.cat([origin[..., None, :] + ego[..., :2], ego[..., 2:]], dim=-1)
    body = torch.cat([ego_row, rel[..., 1:, :]], dim=-2) * mask[..., None]
    return torch.cat([mask[..., None].to(frame.dtype), body], dim=-1)


def constant_velocity(frame: torch.Tensor, dt: float) -> torch.Tensor:
    return torch.cat([frame[..., :2] + dt * frame[..., 2:4], frame[..., 2:]], dim=-1)


def kinematic_prior(frame: torch.Tensor, action: torch.Tensor, params: list[float], dt: float) -> torch.Tensor:
    """The ego's row (..., 6) of ``frame`` (..., n, 6) moved by highway-env's kinematic bicycle
    (``Vehicle.step``) under ``action`` (..., 2) = [acceleration, steering] in [-1, 1], held for the
    decision's ``substeps`` of ``dt / substeps`` s: slip angle beta = atan(tan(steering) / 2), position
    += speed (cos(h + beta), sin(h + beta)) dt', heading += speed sin(beta) / half length dt', speed
    += acceleration dt'. The speed is signed (the velocity along the heading: highway-env lets a plain
    Vehicle reverse); its velocity row is speed (cos h, sin h), as the Kinematics rows give it. The same
    as the env where the ego has no crash and no speed clip (|speed| < 40 m/s)."""
    substeps, accel, steer, half = int(params[0]), float(params[1]), float(params[2]), float(params[3])
    ego = frame[..., 0, :]
    a = action.clamp(-1.0, 1.0)
    h = torch.atan2(ego[..., 5], ego[..., 4])
    speed = ego[..., 2] * ego[..., 4] + ego[..., 3] * ego[..., 5]
    beta = torch.atan(0.5 * torch.tan(a[..., 1] * steer))
    x, y, tau = ego[..., 0], ego[..., 1], dt / substeps
    for _ in range(substeps):
        x = x + speed * torch.cos(h + beta) * tau
        y = y + speed * torch.sin(h + beta) * tau
        h = h + speed * torch.sin(beta) / half * tau
        speed = speed + a[..., 0] * accel * tau
    c, s = torch.cos(h), torch.sin(h)
    return torch.stack([x, y, speed * c, speed * s, c, s], dim=-1)


def prior_frame(frame: torch.Tensor, action: torch.Tensor, config: DrivingModelConfig) -> torch.Tensor:
    """The next frame (B, n, 6) the network corrects: constant velocity, and for the ego with
    ``config.ego_kinematics`` highway-env's kinematic bicycle under the action (:func:`kinematic_prior`)."""
    prior = constant_velocity(frame, config.dt)
    if config.ego_kinematics is None:
        return prior
    ego = kinematic_prior(frame, action, config.ego_kinematics, config.dt)
    return torch.cat([ego[:, None], prior[:, 1:]], dim=1)


def with_previous(rows: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
    """A state with history: rows (..., n, 7) and the same vehicles' Kinematics rows one step
    earlier (..., n, 7), row i of ``previous`` the vehicle of row i (presence 0 where it was not
    seen; ``None``: no previous step, an episode's first) -> (..., n, 14)."""
    rows = np.asarray(rows, dtype=np.float64)
    prev = np.zeros_like(rows) if previous is None else np.asarray(previous, dtype=np.float64)
    if prev.shape != rows.shape:
        raise ValueError(f"previous rows {prev.shape} do not match the rows {rows.shape}")
    return np.concatenate([rows, prev], axis=-1)


def previous_frame(prev_rows: torch.Tensor, origin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Previous Kinematics rows (B, n, 7) -> their frame (B, n, 6) in the coordinates of the
    current frame (positions relative to ``origin``, the current ego's road position) and their
    presence (B, n); the ego's row counts only where its presence is 1."""
    present = prev_rows[..., 0] > 0.5
    frame, _, prev_origin = rows_to_frame(prev_rows)
    shift = (prev_origin - origin)[:, None]
    frame = torch.cat([frame[..., :2] + shift, frame[..., 2:]], dim=-1) * present[..., None]
    return frame, present


def history_features(frame: torch.Tensor, prev: torch.Tensor, seen: torch.Tensor, dt: float,
                     scale) -> torch.Tensor:
    """(B, n, HISTORY_FEATURES): each vehicle's change over its previous step (module docstring),
    zeros where ``seen`` (B, n) is False."""
    c, s = frame[..., 4:5], frame[..., 5:6]

    def own(v):  # into the vehicle's heading frame: longitudinal, lateral
        return torch.cat([c * v[..., :1] + s * v[..., 1:], -s * v[..., :1] + c * v[..., 1:]], dim=-1)

    dv = own(frame[..., 2:4] - prev[..., 2:4]) / scale[0]
    res = own(frame[..., :2] - prev[..., :2] - dt * prev[..., 2:4]) / scale[1]
    turn = (prev[..., 4:5] * s - prev[..., 5:6] * c) / scale[2]  # sin of the heading change
    out = torch.cat([dv, res, turn, torch.ones_like(turn)], dim=-1)
    return out * seen[..., None]


def intent_features(frame: torch.Tensor, intent: torch.Tensor) -> torch.Tensor:
    """(B, n, INTENT_INPUTS): each vehicle's route direction ``intent`` (B, n, 2; zeros: no route)
    in its heading frame (along, across) and a flag where it has one."""
    c, s = frame[..., 4:5], frame[..., 5:6]
    dx, dy = intent[..., :1], intent[..., 1:2]
    has = ((dx**2 + dy**2) > 0.25).to(frame.dtype)
    return torch.cat([c * dx + s * dy, -s * dx + c * dy, has], dim=-1)


def leader_features(frame: torch.Tensor, mask: torch.Tensor, pos_scale: float, vel_scale: float) -> torch.Tensor:
    """(B, n, LEADER_FEATURES): for each vehicle the nearest present vehicle ahead of it within
    ``LEADER_HALF_WIDTH`` of its heading line (the car its IDM follows, where the graph has it):
    a flag, the gap, ``pos_scale / gap`` and the closing speed along its heading."""
    b, n, _ = frame.shape
    rel_p = frame[:, None, :, :2] - frame[:, :, None, :2]  # [:, i, j]: j relative to i
    rel_v = frame[:, None, :, 2:4] - frame[:, :, None, 2:4]
    c, s = frame[:, :, None, 4], frame[:, :, None, 5]
    lon = c * rel_p[..., 0] + s * rel_p[..., 1]
    lat = -s * rel_p[..., 0] + c * rel_p[..., 1]
    closing = -(c * rel_v[..., 0] + s * rel_v[..., 1])
    ok = mask[:, :, None] & mask[:, None, :] & ~torch.eye(n, dtype=torch.bool, device=frame.device)
    ok = ok & (lon > 0) & (lat.abs() < LEADER_HALF_WIDTH)
    gap = torch.where(ok, lon, torch.full_like(lon, 1e6))
    best, j = gap.min(-1)
    has = ok.any(-1)
    best = torch.where(has, best, torch.zeros_like(best))
    close = torch.gather(closing, -1, j[..., None])[..., 0] * has
    inv = torch.where(has, pos_scale / best.clamp_min(1.0), torch.zeros_like(best))
    out = torch.stack([has.to(frame.dtype), best.clamp(max=100.0) / pos_scale, inv.clamp(max=20.0), close / vel_scale],
                      dim=-1)
    return out * mask[..., None]


class VehicleGNN(nn.Module):
    """:meth:`step` is one env step of every vehicle in the frame, and the ego's collision log-odds."""

    def __init__(self, config: DrivingModelConfig) -> None:
        super().__init__()
        self.config = config
        h = config.hidden
        self.node_in = node_in = (4 + 2 + config.actions + len(config.absolute_axes)
                                  + (HISTORY_FEATURES if config.history else 0)
                                  + (LEADER_FEATURES if config.leader else 0)
                                  + (INTENT_INPUTS if config.intent else 0))
        self.w_recv = nn.Linear(node_in, h)
        self.w_send = nn.Linear(node_in, h, bias=False)
        self.w_edge = nn.Linear(EDGE_FEATURES, h, bias=False)
        self.edge_mlp = _mlp([h, h, h])
        self.node_mlp = _mlp([node_in + h, h, h, FRAME])
        self.contact_mlp = _mlp([h, h, 1])
        self.register_buffer("delta_std", torch.tensor(config.delta_std, dtype=torch.float32))

    def node_std(self, n: int) -> torch.Tensor:
        return torch.cat([self.delta_std[:1], self.delta_std[1:].expand(n - 1, FRAME)])

    def node_features(self, frame, mask, origin, action, prev=None, prev_mask=None, intent=None) -> torch.Tensor:
        """``prev`` (B, n, 6) the same vehicles' previous frame in the coordinates of ``frame`` and
        ``prev_mask`` (B, n) where it exists (both None: no previous step); used when the config
        has ``history``. ``intent`` (B, n, 2) the rows' ``cos_d, sin_d``, needed when the config has
        ``intent``."""
        cfg = self.config
        b, n, _ = frame.shape
        flags = torch.zeros(b, n, 2, dtype=frame.dtype, device=frame.device)
        flags[:, 0, 0] = 1.0
        flags[..., 1] = mask.to(frame.dtype)
        act = torch.zeros(b, n, cfg.actions, dtype=frame.dtype, device=frame.device)
        act[:, 0] = action
        road = (frame[..., :2] + origin[:, None])[..., cfg.absolute_axes] / cfg.absolute_scale
        parts = [frame[..., 2:4] / cfg.vel_scale, frame[..., 4:6], flags, act, road]
        if cfg.history:
            if prev is None:
                hist = torch.zeros(b, n, HISTORY_FEATURES, dtype=frame.dtype, device=frame.device)
            else:
                seen = prev_mask & mask
                if not cfg.ego_history:
                    seen = torch.cat([torch.zeros_like(seen[:, :1]), seen[:, 1:]], dim=1)
                hist = history_features(frame, prev, seen, cfg.dt,
                                        torch.as_tensor(cfg.history_scale, dtype=frame.dtype))
            parts.append(hist)
        if cfg.leader:
            parts.append(leader_features(frame, mask, cfg.pos_scale, cfg.vel_scale))
        if cfg.intent:
            if intent is None:
                raise ValueError("this driving model reads intent (cos_d, sin_d): pass the rows' intent columns")
            parts.append(intent_features(frame, intent))
        x = torch.cat(parts, dim=-1)
        return x * mask[..., None]

    def edge_features(self, frame: torch.Tensor) -> torch.Tensor:
        """(B, n, n, EDGE_FEATURES): edge i <- j at [:, i, j]."""
        cfg = self.config
        rel_p = frame[:, None, :, :2] - frame[:, :, None, :2]
        rel_v = frame[:, None, :, 2:4] - frame[:, :, None, 2:4]
        c, s = frame[:, :, None, 4:5], frame[:, :, None, 5:6]  # the receiver's heading

        def rotate(v):
            return torch.cat([c * v[..., :1] + s * v[..., 1:], -s * v[..., :1] + c * v[..., 1:]], dim=-1)

        dist = torch.sqrt((rel_p**2).sum(-1, keepdim=True) + 1e-6)
        after = rel_p + cfg.dt * rel_v
        dist1 = torch.sqrt((after**2).sum(-1, keepdim=True) + 1e-6)
        return torch.cat([rel_p / cfg.pos_scale, rel_v / cfg.vel_scale, rotate(rel_p) / cfg.pos_scale,
                          rotate(rel_v) / cfg.vel_scale, dist / cfg.pos_scale, dist1 / cfg.pos_scale], dim=-1)

    def step(self, frame: torch.Tensor, mask: torch.Tensor, origin: torch.Tensor,
             action: torch.Tensor, prev: torch.Tensor | None = None,
             prev_mask: torch.Tensor | None = None, intent: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """frame (B, n, 6), mask (B, n), origin (B, 2), action (B, A) one-hot (continuous: the values), optionally the previous
        frame and its mask and the intent (:meth:`node_features`) -> the next frame in the same
        coordinates (not re-centred on the ego) and log(1 - p_collision) (B,)."""
        b, n, _ = frame.shape
        x = self.node_features(frame, mask, origin, action, prev, prev_mask, intent)
        e = self.edge_features(frame)
        edge_mask = mask[:, :, None] & mask[:, None, :] & ~torch.eye(n, dtype=torch.bool, device=frame.device)
        pre = self.w_recv(x)[:, :, None] + self.w_send(x)[:, None, :] + self.w_edge(e)
        # the edge MLP's last layer is linear, so it commutes with the sum over senders: the sum of the
        # messages j -> i is that layer applied once per receiver to the sum of its edges' hidden
        # activations, plus its bias once per edge; the messages themselves are needed only for the
        # ego's edges (the collision head). The same function as the layer on every edge, at about half
        # the edge MLP's cost (docs/driving.md section 3).
        first, last = self.edge_mlp[0], self.edge_mlp[-1]
        hidden = torch.relu_(first(torch.relu_(pre)))  # (B, n, n, H), edge j -> i (in place: no copies kept)
        weight = edge_mask.to(hidden.dtype)  # the masked sum over senders as one batched matrix product
        h = hidden.shape[-1]
        summed = torch.bmm(weight.reshape(b * n, 1, n), hidden.reshape(b * n, n, h)).reshape(b, n, h)
        agg = nn.functional.linear(summed, last.weight) + weight.sum(2, keepdim=True) * last.bias
        out = self.node_mlp(torch.cat([x, agg], dim=-1)) * self.node_std(n)
        nxt = prior_frame(frame, action, self.config) + out
        head = nxt[..., 4:6]
        head = head / torch.sqrt((head**2).sum(-1, keepdim=True) + 1e-9)
        nxt = torch.cat([nxt[..., :4], head], dim=-1) * mask[..., None]
        logits = self.contact_mlp(last(hidden[:, 0, 1:])).squeeze(-1)  # the ego's messages (absent: replaced)
        logits = torch.where(edge_mask[:, 0, 1:], logits, torch.full_like(logits, FAR_LOGIT))
        return nxt, torch.nn.functional.logsigmoid(-logits).sum(-1)


def shift(frame: torch.Tensor, by: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Positions of a frame minus ``by`` (B, 2), where ``mask``."""
    return torch.cat([(frame[..., :2] - by[:, None]) * mask[..., None], frame[..., 2:]], dim=-1)


def recentre(frame: torch.Tensor, origin: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Move the frame's origin to the ego's position."""
    ego = frame[:, 0, :2]
    return shift(frame, ego, mask), origin + ego


def advance(frame: torch.Tensor, nxt: torch.Tensor, origin: torch.Tensor,
            mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """After a step from ``frame`` to ``nxt`` (both in the coordinates of ``origin``): the next
    step's frame and origin (re-centred on the ego) and its previous frame (``frame``, moved into
    the new coordinates), as both the rollout and the training unroll need them."""
    nxt, new_origin = recentre(nxt, origin, mask)
    return nxt, new_origin, shift(frame, new_origin - origin, mask)


def collision_probability(log_no: torch.Tensor) -> torch.Tensor:
    return -torch.expm1(log_no)


def collision_bce(log_no: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample BCE of the noisy-or probability (numerically stable)."""
    log_p = torch.log(-torch.expm1(torch.clamp(log_no, max=-1e-7)))
    return -(target * log_p + (1 - target) * log_no)


class DrivingWorldModel:
    """The planners' world-model interface on Kinematics rows:

        rollout(states (B, n, 7), actions (B, H, A) one-hot) -> (states (B, H, n, 7), p_collision (B, H))

    (a continuous model, ``config.continuous``: actions (B, H, 2), acceleration and steering in [-1, 1]).

    The vehicles of the first state are followed for the whole horizon (none enter). A model
    with ``history`` also takes states with history, (B, n, 14) (:func:`with_previous`), and
    returns them alike: predicted step k's rows and, aligned, step k - 1's (the first state's
    rows for k = 0). A (B, n, 7) state is one with no previous step. A model with ``intent``
    takes rows of 9 columns instead of 7 (states (B, n, 9) or (B, n, 18)) and carries the first
    state's intent columns to every predicted step.

    ``rollout(..., pinned=(index, rows))`` follows a given trajectory for one vehicle per sequence
    instead of predicting it (driving.multi: the other controlled car's announced plan): ``index``
    (B,) its node (-1: none; not the ego, 0), ``rows`` (B, >= H, 7) its Kinematics rows in road
    coordinates at steps 1..H. The other vehicles and the collision head see it there, step by step."""

    any_n = True

    def __init__(self, net: VehicleGNN, shortcuts: bool = True) -> None:
        self.net = net.eval()
        #: skip what cannot change a rollout (False: compute everything; the tests and
        #: benchmarks/driving_pair_latency.py compare): a sequence that repeats an earlier one of the
        #: batch (the same state, actions and pin: a CEM population over a few meta-actions repeats
        #: itself) is rolled out once, and rows absent from every sequence (masked out of the
        #: features, the messages and the collision logits) are left out of the GNN's edges and put
        #: back as zero rows (docs/driving.md section 3, "Two things a rollout no longer does")
        self.shortcuts = shortcuts
        self.action_spec = ActionSpec(discrete=not net.config.continuous, dim=net.config.actions)
        self.config = net.config

    @property
    def action_dim(self) -> int:
        return self.net.config.actions

    @property
    def history(self) -> bool:
        """Whether the model reads the previous step (states of 14 columns, :func:`with_previous`)."""
        return bool(self.net.config.history)

    @property
    def intent(self) -> bool:
        """Whether the model reads intent (rows of 9 columns: ``cos_d, sin_d`` after the Kinematics ones)."""
        return bool(self.net.config.intent)

    def check_width(self, width: int) -> None:
        """Raise a ValueError that says what is wrong where states of ``width`` columns do not fit the model."""
        row = self.config.row
        widths = (row, 2 * row) if self.history else (row,)
        if width in widths:
            return
        other = ROW if self.intent else ROW + INTENT
        if width in (other, 2 * other):
            raise ValueError(
                f"this driving model {'reads' if self.intent else 'does not read'} intent (rows of {row} columns), "
                f"the states have rows of {other}: "
                + ("make the env and the recordings with intent=True (highway-env's observe_intentions)"
                   if self.intent else "make the env and the recordings without intent, or use a model trained "
                   "with it"))
        raise ValueError(f"states (B, n, {' or '.join(map(str, widths))}) expected, got rows of {width} columns")

    @torch.inference_mode()
    def rollout(self, states: np.ndarray, actions: np.ndarray,
                pinned: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        states, actions = np.asarray(states), np.asarray(actions)
        row = self.config.row
        if states.ndim != 3 or actions.ndim != 3 or actions.shape[0] != states.shape[0] \
                or actions.shape[2] != self.action_dim:
            raise ValueError(f"states (B, n, {row}) and actions (B, H, {self.action_dim}) expected, got "
                             f"{states.shape} and {actions.shape}")
        self.check_width(states.shape[-1])
        b, h = actions.shape[:2]
        self._pins(pinned, b, states.shape[1], h)  # raises on a malformed pin before it is used below
        if self.shortcuts and b > 1:
            key = [states.reshape(b, -1), actions.reshape(b, -1)]
            if pinned is not None:
                key += [np.asarray(pinned[0]).reshape(b, 1), np.asarray(pinned[1])[:, :h].reshape(b, -1)]
            first, inverse = _distinct_rows(np.concatenate(key, 1, dtype=np.float64))
            if len(first) < b:
                pin = None if pinned is None else (np.asarray(pinned[0])[first], np.asarray(pinned[1])[first])
                s, p = self._rollout(states[first], actions[first], pin)
                return s[inverse], p[inverse]
        return self._rollout(states, actions, pinned)

    def _rollout(self, states: np.ndarray, actions: np.ndarray,
                 pinned: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`rollout` of checked inputs, every sequence computed."""
        row = self.config.row
        rows = torch.as_tensor(states, dtype=torch.float64)
        frame, mask, origin = rows_to_frame(rows[..., :ROW])
        intent = rows[..., ROW:row].float() if self.intent else None  # carried unchanged through the rollout
        prev, prev_mask = None, None
        if states.shape[-1] == 2 * row:
            prev, prev_mask = previous_frame(rows[..., row:row + ROW], origin)
            prev = prev.float()
        frame, origin = frame.float(), origin.float()
        a = torch.as_tensor(actions, dtype=torch.float32)
        pin_b, pin_n, pin_rows = self._pins(pinned, states.shape[0], states.shape[1], a.shape[1])
        present = mask.any(0)
        present[pin_n] = True
        dropped = self.shortcuts and not bool(present.all())
        if dropped:
            keep = torch.nonzero(present).squeeze(1)
            frame, mask = frame[:, keep], mask[:, keep]
            prev, prev_mask = (None, None) if prev is None else (prev[:, keep], prev_mask[:, keep])
            intent = None if intent is None else intent[:, keep]
            pin_n = torch.searchsorted(keep, pin_n)
        out, probs = [], []
        last = rows[..., :row].float()
        for t in range(a.shape[1]):
            nxt, log_no = self.net.step(frame, mask, origin, a[:, t], prev, prev_mask, intent)
            if len(pin_b):  # the pinned vehicles' given rows, in this step's coordinates
                r = pin_rows[:, t]
                nxt[pin_b, pin_n] = torch.cat([r[:, 1:3] - origin[pin_b], r[:, 3:ROW]], -1)
            kept = frame_to_rows(nxt, mask, origin)
            if intent is not None:
                kept = torch.cat([kept, intent * mask[..., None]], -1)
            now = kept
            if dropped:  # the absent rows back, as zeros
                now = kept.new_zeros(kept.shape[0], states.shape[1], row)
                now[:, keep] = kept
            out.append(torch.cat([now, last], -1) if states.shape[-1] == 2 * row else now)
            probs.append(collision_probability(log_no))
            last = now
            # the next step's previous frame: this step's (predicted) state
            frame, origin, prev = advance(frame, nxt, origin, mask)
            prev_mask = mask
        return torch.stack(out, 1).double().numpy(), torch.stack(probs, 1).double().numpy()

    @staticmethod
    def _pins(pinned, b: int, n: int, h: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``rollout``'s ``pinned`` -> (sequences, nodes, rows (P, H, 7) float) of the pinned vehicles."""
        if pinned is None:
            return torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long), torch.zeros(0, h, ROW)
        index, given = np.asarray(pinned[0]), np.asarray(pinned[1], dtype=np.float64)
        if index.shape != (b,) or given.ndim != 3 or given.shape[0] != b or given.shape[1] < h \
                or given.shape[2] < ROW:
            raise ValueError(f"pinned: index ({b},) and rows ({b}, >= {h}, {ROW}) expected, got {index.shape} "
                             f"and {given.shape}")
        if ((index == 0) | (index >= n) | (index < -1)).any():
            raise ValueError(f"pinned: node indices must be in 1..{n - 1} (-1: none); the ego (0) is planned")
        pin_b = np.flatnonzero(index >= 0)
        return (torch.as_tensor(pin_b), torch.as_tensor(index[pin_b]),
                torch.as_tensor(given[pin_b, :h, :ROW], dtype=torch.float32))


def _distinct_rows(key: np.ndarray) -> tuple[list[int], np.ndarray]:
    """The first index of each distinct row of ``key`` (B, k), and each row's place among them (B,);
    rows are compared by their bytes (np.unique along an axis was 30 times slower on the planner's batches)."""
    seen: dict[bytes, int] = {}
    first, inverse = [], np.empty(len(key), dtype=np.intp)
    for i, r in enumerate(np.ascontiguousarray(key)):
        inverse[i] = j = seen.setdefault(r.tobytes(), len(first))
        if j == len(first):
            first.append(i)
    return first, inverse


# ------------------------------------------------------------------ files
def save_model(net: VehicleGNN, path, extra: dict[str, Any] | None = None) -> None:
    """One safetensors file with the config and figures in its metadata (written atomically)."""
    import json

    from safetensors.torch import save

    from ..storage import atomic_write

    if getattr(net, "steps_trained", None) is not None:  # driving.train's record of the steps it ran
        extra = {"steps_trained": net.steps_trained, **(extra or {})}
    meta = {"format": FORMAT, "config": json.dumps(net.config.to_dict()), "extra": json.dumps(extra or {})}
    atomic_write(path, save({k: v.contiguous() for k, v in net.state_dict().items()}, metadata=meta))


def load_model(path) -> DrivingWorldModel:
    import json

    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
        if meta.get("format") == "gnn-agent/driving-gnn/1":
            raise ValueError(f"{path}: a driving model of format 1 (no history inputs); this version reads "
                             f"{FORMAT!r}: retrain it (`gnn-agent compare --scene ...` retrains a model whose "
                             "settings changed; delete the file to force it)")
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: not a driving model (format {meta.get('format')!r}, expected {FORMAT!r})")
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no iteration)
    net = VehicleGNN(DrivingModelConfig.from_dict(json.loads(meta["config"])))
    net.load_state_dict(tensors)
    net.steps_trained = json.loads(meta.get("extra", "{}")).get("steps_trained")  # None in older files
    return DrivingWorldModel(net)
