"""Training and the world-model figures of the driving GNN (docs/driving.md section 2; the figures
themselves: docs/driving-log.md section 2).

The loss unrolls the network for ``unroll`` steps from each window's first state
on its own predictions (open loop, as a planner uses it) and measures every present
vehicle's frame error in units of the 1-step residual std against constant velocity
(ego and others apart), plus the BCE of the collision probability of each step. The
state of a crash step is not fitted (highway-env stops crashed vehicles at once;
the episode ends there).

Figures (:func:`evaluate`): the mean position error (metres) of the other vehicles
and of the ego after 1 and 5 steps against the constant-velocity baseline, and the
collision AUC of the 1-step prediction from recorded states, the head's and with the
overlap term, each with a bootstrap interval over the recording's episodes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..training.metrics import auc, auc_interval
from .adapter import DEFAULT_INTENT, kinematic_parameters, scene
from .data import Windows, kinematics_rows
from .model import (
    FRAME,
    INTENT,
    ROW,
    DrivingModelConfig,
    VehicleGNN,
    advance,
    collision_bce,
    collision_probability,
    constant_velocity,
    frame_to_rows,
    prior_frame,
    rows_to_frame,
)
from .mpc import with_overlap

#: the loss weights of the frame's features: the headings' residuals (lane changes that other
#: vehicles start on their own) are the least predictable and matter least to a planner
FEATURE_WEIGHTS = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.25, 0.25])


@dataclass
class TrainConfig:
    steps: int = 1500
    batch: int = 128
    lr: float = 5e-3
    unroll: int = 2
    hidden: int = 64
    crash_weight: float = 1.0
    seed: int = 0
    max_seconds: float = 600.0
    #: whether the network reads each vehicle's previous step (driving.model)
    history: bool = True
    #: whether the ego's node reads its previous step too (driving.model)
    ego_history: bool = False
    #: whether each node reads the vehicle ahead in its lane (driving.model.leader_features)
    leader: bool = False
    #: 0: squared errors; > 0: pseudo-Huber of each vehicle's error with this threshold (in residual stds)
    huber: float = 1.0
    #: whether the network reads each vehicle's intent (the recording's cos_d, sin_d; driving.model)
    intent: bool = DEFAULT_INTENT


@dataclass
class Batch:
    frame: torch.Tensor  # (B, K+1, n, 6) in the window's first frame (positions relative to the first ego)
    mask: torch.Tensor  # (B, K+1, n)
    origin: torch.Tensor  # (B, 2) the first ego's road position
    actions: torch.Tensor  # (B, K, A) one-hot, or a continuous scene's values
    crash: torch.Tensor  # (B, K)
    valid: torch.Tensor  # (B, K)
    prev: torch.Tensor  # (B, n, 6) the same vehicles at t - 1, in the window's first frame
    prev_mask: torch.Tensor  # (B, n) where the previous row exists
    intent: torch.Tensor  # (B, n, 2) the first state's cos_d, sin_d (zeros in a recording without intent)

    FIELDS = ("frame", "mask", "origin", "actions", "crash", "valid", "prev", "prev_mask", "intent")

    def __getitem__(self, idx) -> Batch:
        return Batch(*(getattr(self, f)[idx] for f in self.FIELDS))


def to_batch(w: Windows, actions: int, continuous: bool = False) -> Batch:
    """Windows -> tensors in each window's first frame (float64 for the subtraction, then float32)."""
    rows = torch.as_tensor(kinematics_rows(w.rows[:, :1]), dtype=torch.float64)
    _, _, origin = rows_to_frame(rows[:, 0])
    absolute = torch.as_tensor(w.rows, dtype=torch.float64)
    mask = absolute[..., 0] > 0.5
    pos = (absolute[..., 1:3] - origin[:, None, None]) * mask[..., None]
    frame = torch.cat([pos, absolute[..., 3:7] * mask[..., None]], dim=-1)
    if continuous:  # (N, K, 2) [acceleration, steering] as recorded
        acts = torch.as_tensor(w.actions, dtype=torch.float32)
    else:
        acts = torch.nn.functional.one_hot(torch.as_tensor(w.actions), actions).float()
    prev_abs = torch.as_tensor(w.prev, dtype=torch.float64)
    prev_mask = prev_abs[..., 0] > 0.5
    prev = torch.cat([(prev_abs[..., 1:3] - origin[:, None]), prev_abs[..., 3:7]], dim=-1) * prev_mask[..., None]
    first = w.rows[:, 0]
    intent = first[..., ROW:ROW + INTENT] if w.intent else np.zeros((*first.shape[:-1], INTENT))
    return Batch(frame.float(), mask, origin.float(), acts, torch.as_tensor(w.crash, dtype=torch.float32),
                 torch.as_tensor(w.valid), prev.float(), prev_mask, torch.as_tensor(intent, dtype=torch.float32))


def check_recording(config: DrivingModelConfig, w: Windows) -> None:
    """A model that reads intent needs a recording with it (one without intent ignores the columns)."""
    if config.intent and not w.intent:
        raise ValueError("this driving model reads intent (cos_d, sin_d) and the recording has none: record with "
                         "intent=True (`gnn-agent compare --scene ... --intent`, driving.data.record(..., intent=True))")


def residual_std(b: Batch, config: DrivingModelConfig) -> list[list[float]]:
    """Std of the 1-step residuals against the network's prior (constant velocity; the ego's kinematic
    bicycle with ``config.ego_kinematics``), rows ego / others (crash steps left out)."""
    ok = b.valid[:, 0] & (b.crash[:, 0] < 0.5)
    res = b.frame[ok, 1] - prior_frame(b.frame[ok, 0], b.actions[ok, 0], config)
    both = b.mask[ok, 0] & b.mask[ok, 1]
    out = []
    for nodes in (slice(0, 1), slice(1, None)):
        r, m = res[:, nodes], both[:, nodes]
        std = r[m].std(0) if m.any() else torch.ones(FRAME)
        out.append([max(float(x), 1e-2) for x in std])
    return out


def unroll(net: VehicleGNN, b: Batch, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """k open-loop steps from each window's first state -> frames (B, k, n, 6) in the first frame
    and log(1 - p_collision) (B, k). The previous frame of the first step is the recorded one
    (``b.prev``), of step t + 1 the state of step t (the prediction for t >= 1), as in
    :meth:`DrivingWorldModel.rollout`."""
    frame, mask, origin = b.frame[:, 0], b.mask[:, 0], b.origin
    prev, prev_mask = b.prev, b.prev_mask
    offset = torch.zeros_like(origin)
    frames, logs = [], []
    for t in range(k):
        nxt, log_no = net.step(frame, mask, origin + offset, b.actions[:, t], prev, prev_mask,
                               b.intent if net.config.intent else None)  # the first state's, at every step
        frames.append(nxt + torch.cat([offset, torch.zeros_like(nxt[..., 2:])[:, 0]], dim=-1)[:, None] * mask[..., None])
        logs.append(log_no)
        frame, new_origin, prev = advance(frame, nxt, origin + offset, mask)
        prev_mask = mask
        offset = new_origin - origin
    return torch.stack(frames, 1), torch.stack(logs, 1)


def loss_terms(net: VehicleGNN, b: Batch, k: int, huber: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    pred, log_no = unroll(net, b, k)
    n = pred.shape[2]
    alive = torch.cumprod((b.crash[:, :k] < 0.5).float(), 1) * b.valid[:, :k]  # steps with a state to fit
    m = b.mask[:, 1:k + 1] & b.mask[:, :1] & (alive[..., None] > 0)
    err = (((pred - b.frame[:, 1:k + 1]) / net.node_std(n)) ** 2 * FEATURE_WEIGHTS).sum(-1)
    if huber:  # per vehicle: squared near 0, the error's norm beyond ``huber`` std (a median, not a mean)
        err = huber * (torch.sqrt(1 + err / huber**2) - 1)
    state = (err * m).sum() / m.sum().clamp_min(1)
    # the collision of step t is predicted only while the ego is alive and the step happened
    seen = b.valid[:, :k] & (torch.cumsum(b.crash[:, :k], 1) - b.crash[:, :k] < 0.5)
    bce = (collision_bce(log_no, b.crash[:, :k]) * seen).sum() / seen.sum().clamp_min(1)
    return state, bce


def train(windows: Windows, cfg: TrainConfig | None = None, log: Callable[[str], None] | None = print) -> VehicleGNN:
    cfg = cfg or TrainConfig()
    s = scene(windows.meta["scene"])
    torch.manual_seed(cfg.seed)
    full = to_batch(windows, s.actions, s.continuous)
    model_cfg = DrivingModelConfig(scene=s.name, actions=s.actions, absolute_axes=list(s.absolute_axes),
                                   absolute_scale=s.absolute_scale, hidden=cfg.hidden, history=cfg.history,
                                   ego_history=cfg.ego_history, leader=cfg.leader, intent=cfg.intent,
                                   continuous=s.continuous,
                                   ego_kinematics=kinematic_parameters(s) if s.ego_kinematics else None)
    check_recording(model_cfg, windows)
    model_cfg.delta_std = residual_std(full, model_cfg)
    net = VehicleGNN(model_cfg)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    k = min(cfg.unroll, windows.actions.shape[1])
    start = time.perf_counter()
    net.train()
    net.steps_trained = 0  # the steps run, fewer than cfg.steps where max_seconds cut the run (kept by save_model)
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        idx = torch.randint(len(windows), (cfg.batch,), generator=gen)
        b = full[idx]
        state, bce = loss_terms(net, b, k, cfg.huber)
        loss = state + cfg.crash_weight * bce
        if not torch.isfinite(loss):
            raise FloatingPointError(f"the loss is not finite at step {step}")
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        net.steps_trained = step + 1
        if log and (step % 250 == 0 or step == cfg.steps - 1):
            log(f"step {step}: state {state.item():.4f} collision {bce.item():.4f}")
        if time.perf_counter() - start > cfg.max_seconds:
            if log:
                log(f"stopped by the {cfg.max_seconds:g} s cap after {step + 1} of {cfg.steps} steps")
            break
    return net.eval()


@torch.no_grad()
def evaluate(net: VehicleGNN, windows: Windows, ks: tuple[int, ...] = (1, 5)) -> dict[str, float]:
    """Position errors (m) of the GNN and of constant velocity after each k, and the collision AUC of the
    first step: the head's (``collision_auc``) and, as the planner reads it with the overlap term, the head's
    joined with :func:`~gnn_agent.driving.mpc.overlap_probability` of the predicted rows
    (``collision_auc_overlap``), each with a bootstrap 95% interval over the test recording's episodes
    (``_low``, ``_high``; only where two episodes or more have a crash and two a step without one)."""
    check_recording(net.config, windows)
    b = to_batch(windows, net.config.actions, net.config.continuous)
    kmax = min(max(ks), windows.actions.shape[1])
    pred, log_no = unroll(net, b, kmax)
    cv = b.frame[:, :1].clone()
    cvs = []
    for _ in range(kmax):
        cv = constant_velocity(cv, net.config.dt)
        cvs.append(cv[:, 0])
    cvs = torch.stack(cvs, 1)
    alive = torch.cumprod((b.crash[:, :kmax] < 0.5).float(), 1) * b.valid[:, :kmax]
    out: dict[str, float] = {}
    for k in ks:
        if k > kmax:
            continue
        m = b.mask[:, k] & b.mask[:, 0] & (alive[:, k - 1, None] > 0)
        for who, nodes in (("vehicles", slice(1, None)), ("ego", slice(0, 1))):
            mm = m[:, nodes]
            for name, p in (("gnn", pred), ("cv", cvs)):
                e = (p[:, k - 1, nodes, :2] - b.frame[:, k, nodes, :2]).norm(dim=-1)
                out[f"{who}_{k}step_{name}_m"] = float(e[mm].mean())
            out[f"{who}_{k}step_ratio"] = out[f"{who}_{k}step_gnn_m"] / max(out[f"{who}_{k}step_cv_m"], 1e-9)
        out[f"{k}step_windows"] = int(m[:, 1:].any(-1).sum())
    first = b.valid[:, 0].numpy()
    head = collision_probability(log_no[:, 0]).numpy()
    # the planner's crash probability with the geometric term (driving.mpc, --overlap), on the predicted rows of the
    # first state's vehicles
    rows = frame_to_rows(pred[:, 0].double(), b.mask[:, 0], b.origin.double()).numpy()
    joined = with_overlap(head, rows, net.config.dt)
    y1 = b.crash[:, 0].numpy()[first]
    # a new episode where step restarts (a pair recording's two cars are two; docs/driving-log.md section 3.6)
    episode = np.cumsum(np.r_[True, windows.step[1:] <= windows.step[:-1]])[first]
    # an interval only where at least two episodes have a crash and two a step without one
    spread = min(len(np.unique(episode[y1 > 0.5])), len(np.unique(episode[y1 < 0.5]))) >= 2
    for name, p in (("collision_auc", head), ("collision_auc_overlap", joined)):
        out[name] = auc(p[first], y1)
        if spread:
            out[f"{name}_low"], out[f"{name}_high"] = auc_interval(p[first], y1, episode)
    out["collision_positives"] = int(y1.sum())
    out["collision_samples"] = int(len(y1))
    out["collision_episodes"] = int(len(np.unique(episode)))
    return out


def split(windows: Windows, test_fraction: float = 0.2) -> tuple[Windows, Windows]:
    """Train / test by episode order (the last episodes' windows are the test split)."""
    n = len(windows)
    cut = int(round(n * (1 - test_fraction)))
    return windows.subset(np.arange(cut)), windows.subset(np.arange(cut, n))
