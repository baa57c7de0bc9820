"""Action-conditioned GNN dynamics: an interaction network over the pairs of balls.

The choices and their reasons are docs/design.md section 5. In short: nodes are
balls, with the normalized state [x, y, vx, vy], an ego flag, the ego action
(zeros on the other nodes), the commanded velocity and the gaps to the four
walls. Edges (i <- j) join only the pairs that can touch within the step,
gathered into one flat list, with relative position and velocity, distance,
surface gap, closing speed and time to contact; the first edge layer is
factored, ``W_a x_i + W_b x_j + W_c e_ij``. Messages are summed over senders;
a node MLP predicts, normalized, each ball's velocity change and a correction
to free flight with wall bounces; a contact head turns each ego edge into a
logit, and the per-step contact probability is the noisy-or over the other
balls: ``p = 1 - prod_j (1 - sigmoid(l_j))``. The ego's next state mixes that
free branch with a stopped one by p (the env's rule: the ego stops at its
first touch of a ball). Nothing depends on the number of balls, so a model
trained with 3 balls runs on 6.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from billiards_env import BilliardsConfig
from billiards_env.physics import DISCRETE_DIRECTIONS

from .base import action_dim as env_action_dim
from .base import check_rollout_args

NODE_STATE = 4
#: node inputs beside the state and the action: the ego flag and the commanded velocity
NODE_EXTRA = 3
#: edge inputs: relative position (2) and velocity (2), distance, surface gap, closing speed, time to contact
EDGE_FEATURES = 8
WALL_FEATURES = 4
#: the ego's three extra outputs: the stop-time logit and the stopped branch's position correction
STOP_OUTPUTS = 3
#: the widest MLP layer a config may ask for
MAX_HIDDEN = 4096
#: the contact logit of a pair out of reach (p ~ 1e-13: exactly nothing in the noisy-or at float32)
FAR_LOGIT = -30.0
#: the wall gaps and times to contact are clipped at these (radii, env steps): farther is irrelevant
MAX_WALL_GAP = 4.0
MAX_CONTACT_TIME = 2.0
#: box units of slack on the reach of a step (covers the scripted balls' acceleration,
#: at most ``ball_max_accel`` = 0.2 per step in every preset)
LOCAL_MARGIN = 1.0


@dataclass
class GNNConfig:
    """Everything needed to rebuild a model (saved as JSON beside the weights)."""

    env: dict[str, Any]
    hidden: int = 128
    action_dim: int = 2
    vel_scale: float = 1.0
    #: mean and std of the network targets, row 0 for the ego (its free steps), row 1 for the other balls
    delta_mean: list[list[float]] = field(default_factory=lambda: [[0.0] * 4, [0.0] * 4])
    delta_std: list[list[float]] = field(default_factory=lambda: [[1.0] * 4, [1.0] * 4])
    #: the units of the training loss and of the stopped branch's correction, rows as above;
    #: the trainer gives the other balls' std to both rows (docs/design.md section 5)
    loss_std: list[list[float]] = field(default_factory=lambda: [[1.0] * 4, [1.0] * 4])

    @property
    def env_config(self) -> BilliardsConfig:
        return BilliardsConfig.from_dict(self.env)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GNNConfig:
        """Validate a config read from a checkpoint: ValueError naming the first bad field."""
        if not isinstance(data, dict):
            raise ValueError(f"the model config must be an object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown, missing = set(data) - names, {"env"} - set(data)
        if unknown:
            raise ValueError(f"unknown GNN config field(s) {sorted(unknown)}")
        if missing:
            raise ValueError(f"missing GNN config field(s) {sorted(missing)}")
        config = cls(**data)
        config.validate()
        return config

    def validate(self) -> None:
        if not isinstance(self.env, dict):
            raise ValueError("env must be an object (a BilliardsConfig's fields)")
        env = self.env_config  # raises InvalidConfigError (a ValueError) on a bad env
        for name, top in (("hidden", MAX_HIDDEN), ("action_dim", None)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= (top or value):
                raise ValueError(f"{name} must be an int in [1, {top or 'inf'}], got {value!r}")
        if self.action_dim != env_action_dim(env):
            raise ValueError(f"action_dim {self.action_dim} does not fit the env's {env.action_mode} actions")
        if not _positive_number(self.vel_scale):
            raise ValueError(f"vel_scale must be a positive number, got {self.vel_scale!r}")
        for name in ("delta_mean", "delta_std", "loss_std"):
            table = getattr(self, name)
            ok = (isinstance(table, list) and len(table) == 2
                  and all(isinstance(row, list) and len(row) == NODE_STATE for row in table))
            if not ok or not all(_finite_number(x) for row in table for x in row):
                raise ValueError(f"{name} must be 2 rows of {NODE_STATE} finite numbers, got {table!r}")
            if name != "delta_mean" and not all(x > 0 for row in table for x in row):
                raise ValueError(f"{name} must be positive, got {table!r}")


def _finite_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _positive_number(x: object) -> bool:
    return _finite_number(x) and x > 0


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class InteractionNetwork(nn.Module):
    """One round of message passing over the pairs within reach; :meth:`step` is one env step."""

    def __init__(self, config: GNNConfig) -> None:
        super().__init__()
        self.config = config
        env = config.env_config
        h = config.hidden
        self.node_in = node_in = NODE_STATE + config.action_dim + NODE_EXTRA + WALL_FEATURES
        self.w_recv = nn.Linear(node_in, h)
        self.w_send = nn.Linear(node_in, h, bias=False)
        self.w_edge = nn.Linear(EDGE_FEATURES, h, bias=False)
        self.edge_mlp = _mlp([h, h, h])
        # three more outputs, read on the ego only: the stop time tau (a logit) and the
        # stopped branch's position correction
        self.node_mlp = _mlp([node_in + h, h, h, NODE_STATE + STOP_OUTPUTS])
        self.contact_mlp = _mlp([h, h, 1])
        self.register_buffer("half_size", torch.tensor(env.size / 2))
        self.register_buffer("ball_radius", torch.tensor(env.radius))
        self.register_buffer("box_size", torch.tensor(env.size))
        self.register_buffer("vel_scale", torch.tensor(config.vel_scale))
        self.register_buffer("delta_mean", torch.tensor(config.delta_mean))
        self.register_buffer("delta_std", torch.tensor(config.delta_std))
        self.register_buffer("loss_std", torch.tensor(config.loss_std), persistent=False)
        # continuous actions enter as a / bound in [-1, 1]; one-hot rows as they are
        self.register_buffer("action_scale", torch.tensor(env.ego_action_bound if config.action_dim == 2 else 1.0))
        self.register_buffer("directions", torch.tensor(DISCRETE_DIRECTIONS * env.action_force, dtype=torch.float32),
                             persistent=False)
        self.accel_scale, self.max_ego_speed = env.ego_accel_scale, env.ego_max_speed

    def commanded_velocity(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, n, 2): the ego's velocity after its action, before any contact or wall (the env's
        documented action rule: discrete, set to action_force x direction; continuous,
        v + ego_accel_scale x a, speed capped at ego_max_speed); the others' current velocities."""
        vel = state[..., 2:]
        u = ego_command(vel[:, 0], action, self.directions, self.accel_scale, self.max_ego_speed)
        return torch.cat([u[:, None], vel[:, 1:]], dim=1)

    # -------------------------------------------------------------- features
    def node_features(self, state: torch.Tensor, action: torch.Tensor, moving: torch.Tensor) -> torch.Tensor:
        """state (B, n, 4) raw, action (B, A), commanded velocities ``moving`` (B, n, 2) -> nodes (B, n, F)."""
        b, n, _ = state.shape
        pos = (state[..., :2] - self.half_size) / self.half_size
        vel = state[..., 2:] / self.vel_scale
        ego = torch.zeros(b, n, 1, dtype=state.dtype, device=state.device)
        ego[:, 0] = 1.0
        act = torch.zeros(b, n, self.config.action_dim, dtype=state.dtype, device=state.device)
        act[:, 0] = action / self.action_scale
        r, p = self.ball_radius, state[..., :2]
        walls = torch.cat([p - r, self.box_size - r - p], dim=-1) / r
        return torch.cat([pos, vel, ego, act, moving / self.vel_scale, walls.clamp(0.0, MAX_WALL_GAP)], dim=-1)

    def edge_features(self, rel_p: torch.Tensor, rel_v: torch.Tensor) -> torch.Tensor:
        """Position and velocity of each sender relative to its receiver, (E, 2) each -> (E, F)."""
        r = self.ball_radius
        dist = torch.sqrt((rel_p**2).sum(-1, keepdim=True) + 1e-9)
        gap = (dist - 2 * r) / r
        dot = (rel_p * rel_v).sum(-1, keepdim=True)
        closing = -dot / dist / self.vel_scale
        # time to contact detached: near grazing its gradient grows like 1/sqrt(discriminant)
        contact = time_to_contact(rel_p.detach(), rel_v.detach(), dot.detach(), 2 * r)
        return torch.cat([rel_p / self.half_size, rel_v / self.vel_scale, dist / self.half_size, gap, closing,
                          contact], dim=-1)

    def edge_mask(self, state: torch.Tensor, action: torch.Tensor, commanded: torch.Tensor | None = None) -> torch.Tensor:
        """(B, n, n) bool, True where j sends to i: i != j and the two can touch within the step.

        ``commanded`` is ``commanded_velocity(state, action)`` if already at hand."""
        b, n = state.shape[:2]
        mask = ~torch.eye(n, dtype=torch.bool, device=state.device).expand(b, n, n)
        # two balls close in by at most the sum of their path lengths in the step,
        # whatever walls or third balls do to their directions on the way
        if commanded is None:
            commanded = self.commanded_velocity(state, action)
        speed = commanded.detach().norm(dim=-1)
        pos = state[..., :2].detach()
        dist = (pos[:, None] - pos[:, :, None]).norm(dim=-1)
        reach = speed[:, None] + speed[:, :, None] + LOCAL_MARGIN
        return mask & (dist - 2 * self.ball_radius <= reach)

    def outputs(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> normalized deltas (B, n, 4 + STOP_OUTPUTS; see :meth:`step`), ego-edge contact
        logits (B, n-1), and the commanded velocities the deltas correct (B, n, 2).

        Messages are computed only for the pairs in :meth:`edge_mask`, gathered into one flat
        list of edges (cheaper than all n x n pairs, most of which are out of reach)."""
        b, n, _ = state.shape
        moving = self.commanded_velocity(state, action)
        nodes = self.node_features(state, action, moving)
        batch, recv, send = self.edge_mask(state, action, moving).nonzero(as_tuple=True)
        flat_r, flat_s = batch * n + recv, batch * n + send
        pos, vel = state[..., :2].reshape(b * n, 2), moving.reshape(b * n, 2)
        edges = self.edge_features(pos[flat_s] - pos[flat_r], vel[flat_s] - vel[flat_r])
        h = self.config.hidden
        pre = self.w_recv(nodes).reshape(b * n, h)[flat_r] + self.w_send(nodes).reshape(b * n, h)[flat_s]
        msg = self.edge_mlp(torch.relu(pre + self.w_edge(edges)))  # (E, H), message j -> i
        # sum over senders through a dense (B n, n, H) scatter: deterministic on every device
        # (index_add is not on CUDA) and the same summation order as the dense layout
        agg = msg.new_zeros(b * n, n, h).index_put((flat_r, send), msg).sum(1).reshape(b, n, h)
        delta = self.node_mlp(torch.cat([nodes, agg], dim=-1))
        ego = recv == 0  # edges ego <- j; pairs out of reach keep FAR_LOGIT
        logits = torch.full((b, n - 1), FAR_LOGIT, dtype=msg.dtype, device=state.device)
        logits = logits.index_put((batch[ego], send[ego] - 1), self.contact_mlp(msg[ego]).squeeze(-1))
        return delta, logits, moving

    def node_std(self, n: int, table: torch.Tensor | None = None) -> torch.Tensor:
        """(n, 4) rows of ``table`` (default: the std of the targets) for each node: the ego's
        row, then the others'."""
        table = self.delta_std if table is None else table
        return torch.cat([table[:1], table[1:].expand(n - 1, 4)])

    def node_mean(self, n: int) -> torch.Tensor:
        return self.node_std(n, self.delta_mean)

    def loss_scale(self, n: int) -> torch.Tensor:
        """(n, 4) the units in which the training loss measures state errors."""
        return self.node_std(n, self.loss_std)

    def prior(self, state: torch.Tensor, moving: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, n, 2) positions and velocities the network's corrections apply to: one step of
        free flight from the commanded velocities ``moving``, bouncing off the walls."""
        return free_flight(state[..., :2], moving, 1.0, self.ball_radius, self.box_size)

    def targets(self, state: torch.Tensor, action: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
        """The raw deltas (B, n, 4) that take ``state`` to ``nxt`` in :meth:`step`'s free branch."""
        pos, vel = self.prior(state, self.commanded_velocity(state, action))
        return torch.cat([nxt[..., :2] - pos, nxt[..., 2:] - vel], dim=-1)

    def step(self, state: torch.Tensor, action: torch.Tensor,
             contact: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One env step: raw next state (B, n, 4) and log(1 - p_contact) (B,).

        The network predicts the velocity change dv and a position correction c to
        :meth:`prior`: v' = u + dv with u the commanded velocity bounced off the walls, and
        p' = p_prior + c, so that free flight (zero output) is the default and only contacts
        need a correction. The ego's state is (1 - q) x that + q x (free flight with the wall
        bounces for tau of the step + c_stop, velocity 0), q the contact probability, or in
        training the recorded ``contact`` (B,) 0/1, so that each branch learns from its own steps.
        """
        delta, logits, moving = self.outputs(state, action)
        n = state.shape[1]
        out = delta[..., :NODE_STATE] * self.node_std(n) + self.node_mean(n)
        pos, vel = self.prior(state, moving)
        vel = vel + out[..., 2:]
        pos = pos + out[..., :2]
        log_no_contact = -nn.functional.softplus(logits).sum(-1)
        # q is detached: the state loss moves the branches, the contact BCE alone the head
        q = (contact_probability(log_no_contact).detach() if contact is None else contact.to(pos))[:, None]
        tau = torch.sigmoid(delta[:, 0, NODE_STATE])[:, None]
        path = free_flight(state[:, 0, :2], moving[:, 0], tau, self.ball_radius, self.box_size)[0]
        stopped = path + delta[:, 0, NODE_STATE + 1:] * self.loss_std[0, :2]
        pos = torch.cat([(pos[:, :1] * (1 - q[:, None]) + (q * stopped)[:, None]), pos[:, 1:]], dim=1)
        vel = torch.cat([vel[:, :1] * (1 - q[:, None]), vel[:, 1:]], dim=1)
        pos = torch.minimum(torch.maximum(pos, torch.zeros_like(pos)), self.box_size.expand(2))
        return torch.cat([pos, vel], dim=-1), log_no_contact


def ego_command(vel: torch.Tensor, action: torch.Tensor, directions: torch.Tensor, accel_scale: float,
                max_speed: float) -> torch.Tensor:
    """The env's documented action rule (billiards_env.physics): the ego's velocity (B, 2) after
    its action (B, A), before any contact or wall. One-hot rows (A = 9) set it to ``directions``
    (action_force x each direction); a continuous action (A = 2, within its bound) adds
    ``accel_scale`` x a, the speed then capped at ``max_speed``."""
    if action.shape[-1] == 2:
        u = vel + accel_scale * action
        speed = torch.sqrt((u**2).sum(-1, keepdim=True) + 1e-12)
        return u * torch.clamp(max_speed / speed, max=1.0)
    return action @ directions.to(action.dtype)


def free_flight(pos: torch.Tensor, vel: torch.Tensor, t, radius, size) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions and velocities after time ``t`` of straight motion with specular bounces
    off the walls of the box [0, size]^2, for balls of ``radius``."""
    length = size - 2 * radius
    m = torch.remainder(pos - radius + vel * t, 2 * length)
    ahead = m <= length
    return radius + torch.where(ahead, m, 2 * length - m), torch.where(ahead, vel, -vel)


def time_to_contact(rel_p: torch.Tensor, rel_v: torch.Tensor, dot: torch.Tensor, contact_dist: torch.Tensor):
    """Steps until two balls moving at constant velocity touch, clipped to [0, MAX_CONTACT_TIME]
    (the clip value when they never do; 0 when they already overlap)."""
    vv = (rel_v**2).sum(-1, keepdim=True)
    c = (rel_p**2).sum(-1, keepdim=True) - contact_dist**2
    disc = dot**2 - vv * c
    t = (-dot - torch.sqrt(disc.clamp_min(1e-12))) / vv.clamp_min(1e-9)
    hits = (disc > 0) & (dot < 0)
    t = torch.where(hits, t, torch.full_like(t, MAX_CONTACT_TIME))
    t = torch.where(c <= 0, torch.zeros_like(t), t)
    return t.clamp(0.0, MAX_CONTACT_TIME)


def contact_probability(log_no_contact: torch.Tensor) -> torch.Tensor:
    return -torch.expm1(log_no_contact)


def contact_bce(log_no_contact: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of the noisy-or contact probability (numerically stable)."""
    log_p = torch.log(-torch.expm1(torch.clamp(log_no_contact, max=-1e-7)))
    return -(target * log_p + (1 - target) * log_no_contact).mean()


class GNNWorldModel:
    """The :class:`~gnn_agent.models.WorldModel` interface around an :class:`InteractionNetwork`."""

    any_n = True

    def __init__(self, net: InteractionNetwork, device: str | torch.device = "cpu") -> None:
        self.net = net.to(device).eval()
        self.device = torch.device(device)
        self.config = net.config.env_config

    @property
    def action_dim(self) -> int:
        return self.net.config.action_dim

    @torch.inference_mode()
    def rollout(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        states, actions = check_rollout_args(self, states, actions)
        s = torch.as_tensor(states, dtype=torch.float32, device=self.device)
        a = torch.as_tensor(actions, dtype=torch.float32, device=self.device)
        if self.net.config.action_dim == 2:  # the env clips out-of-range actions; so does the model
            a = a.clamp(-self.config.ego_action_bound, self.config.ego_action_bound)
        out, probs = [], []
        for t in range(a.shape[1]):
            s, log_nc = self.net.step(s, a[:, t])
            out.append(s)
            probs.append(contact_probability(log_nc))
        return torch.stack(out, 1).double().cpu().numpy(), torch.stack(probs, 1).double().cpu().numpy()

    def predict(self, state: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, float]:
        s, p = self.rollout(np.asarray(state)[None], np.asarray(action, dtype=np.float32)[None, None])
        return s[0, 0], float(p[0, 0])
