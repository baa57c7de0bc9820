"""The object-centric image model of the pixel world model (docs/pixels.md).

A frame is explained by ``n_slots`` discs of the env's known radius, one per
slot, each with a colour of its own: slot 0 is the ego, drawn in the ego's known
red; the other slots' colours are learned. A small CNN proposes, for slot k, a
heatmap over the pixels whose spatial softmax is the slot's position (in box
units). The slots are inferred one after another (sequential explaining-away):
slot k sees the frame minus what slots 0..k-1 drew, so two balls that look the
same are never both claimed by one slot. The renderer is the env's anti-aliased
disc rasterizer written in torch (differentiable in the positions), and the
model is trained on reconstruction alone: no state label is ever read. At
inference the CNN's positions are refined by gradient steps on the frame's pixel
error through that renderer (:func:`refine_positions`).

Identities over time come from tracking, as in STOVE: a frame's non-ego slots
are reordered by the assignment that best matches the previous frames'
constant-velocity prediction (:func:`track`); velocities come from the
tracked positions and the actions, wall bounces unfolded, the ego's contacts read by the env's rule and,
with ``ball_contacts``, the other balls' contacts inside a step resolved (:func:`velocity_step`). :func:`best_permutation` is the exact
assignment (all permutations, n <= 7), so nothing needs scipy.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from billiards_env import DISCRETE_DIRECTIONS, BilliardsConfig
from billiards_env.render import COLORS

from .gnn import ego_command, free_flight

#: exact assignment by enumeration is used up to this many objects (7! = 5040 permutations)
MAX_ASSIGN = 7
#: Adam steps of the render-and-compare refinement of the CNN's positions (0: the CNN's alone),
#: and their step size in box units (docs/pixels.md, "Refinement")
REFINE_STEPS = 40
REFINE_LR = 0.02
#: the ego's contact rule in :func:`velocity_step` (box units; how they were chosen: docs/pixels.md,
#: "Velocities"): a contact is read where the ego covered more
#: than EGO_SHORTFALL less ground than commanded or ends within EGO_CONTACT_MARGIN of touching a
#: ball; the commanded velocity is taken where the ego ends within EGO_AGREE of where it flies it
EGO_SHORTFALL = 0.05
EGO_CONTACT_MARGIN = 0.03
EGO_AGREE = 0.03
#: the other balls' contacts inside a step in :func:`velocity_step` (docs/pixels.md, "Velocities"): the
#: spread (box units per step) of the velocity after a contact that the contact's physics predicts from the
#: velocities before it, and of one refined position (about the image model's error, 0.0059 to 0.0064 on the
#: three presets), which together weigh that prediction against the velocity the observed displacement implies
CONTACT_VELOCITY_SD = 0.03
POSITION_SD = 0.0064
#: whether the velocities resolve the other balls' contacts inside a step, unless asked otherwise (the shipped
#: continuous model is trained with it, the discrete ones and models of index format 3 without: docs/pixels.md)
BALL_CONTACTS = False


@dataclass
class PerceptionConfig:
    """Everything needed to rebuild an image model (saved as JSON beside the weights)."""

    env: dict[str, Any]
    n_slots: int = 3
    channels: int = 16
    image_size: int = 32
    #: half side (pixels) of the window, centred where the heatmap's softmax mass is largest,
    #: that the spatial softmax runs over; 0: the whole frame. A window picks one of two identical balls instead
    #: of averaging them (their midpoint) and does not break ties by a fixed rule.
    window: int = 0
    #: Adam steps that move the CNN's positions to minimize the frame's pixel error under the
    #: renderer, at inference (:func:`refine_positions`); training of the CNN is unaffected
    refine_steps: int = REFINE_STEPS

    @property
    def env_config(self) -> BilliardsConfig:
        return BilliardsConfig.from_dict(self.env)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PerceptionConfig:
        if not isinstance(data, dict) or set(data) - {f.name for f in dataclasses.fields(cls)} or "env" not in data:
            raise ValueError(f"not a perception config: {data!r}")
        config = cls(**data)
        env = config.env_config
        for name in ("n_slots", "channels", "image_size", "window", "refine_steps"):
            value = getattr(config, name)
            low = 0 if name in ("window", "refine_steps") else 1
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= 1024:
                raise ValueError(f"{name} must be an int in [{low}, 1024], got {value!r}")
        if config.n_slots != env.n_balls:
            raise ValueError(f"n_slots {config.n_slots} differs from the env's {env.n_balls} balls")
        return config


def _coverage(pos: torch.Tensor, radius: float, box_size: float, image_size: int):
    """The renderer's geometry: for positions (B, K, 2), each pixel centre's offset from each disc
    centre (dx (B, K, 1, W), dy (B, K, H, 1)), their distance and the coverage before clamping to
    [0, 1] (B, K, H, W): ``(radius - dist) / pixel + 0.5``."""
    px = box_size / image_size
    centres = (torch.arange(image_size, dtype=pos.dtype, device=pos.device) + 0.5) * px
    dx = centres[None, None, None, :] - pos[..., 0, None, None]
    dy = centres.flip(0)[None, None, :, None] - pos[..., 1, None, None]
    dist = torch.sqrt(dx**2 + dy**2 + 1e-8)
    return dx, dy, dist, (radius - dist) / px + 0.5


def render_discs(pos: torch.Tensor, colors: torch.Tensor, radius: float, box_size: float, image_size: int) -> torch.Tensor:
    """(B, K, 2) positions (box units), (K, 3) or (B, K, 3) colours in [0, 1] -> per-slot images
    (B, K, 3, H, W): the env's renderer (pixel-coverage anti-aliasing, row 0 the top), in torch."""
    cover = torch.clamp(_coverage(pos, radius, box_size, image_size)[3], 0.0, 1.0)  # (B, K, H, W)
    colors = colors if colors.dim() == 3 else colors[None].expand(pos.shape[0], -1, -1)
    return cover[:, :, None] * colors[..., None, None]


def _blur_kernel(sigma: float) -> torch.Tensor:
    half = math.ceil(3 * sigma)
    x = torch.arange(-half, half + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of (B, C, H, W) images (zero padding)."""
    k = _blur_kernel(sigma).to(images)
    c, pad = images.shape[1], len(k) // 2
    out = nn.functional.conv2d(images, k.view(1, 1, 1, -1).expand(c, 1, 1, -1), padding=(0, pad), groups=c)
    return nn.functional.conv2d(out, k.view(1, 1, -1, 1).expand(c, 1, -1, 1), padding=(pad, 0), groups=c)


class SlotEncoder(nn.Module):
    """Frames (B, H, W, 3) uint8 or (B, 3, H, W) floats in [0, 1] -> slot positions (B, K, 2)."""

    def __init__(self, config: PerceptionConfig) -> None:
        super().__init__()
        self.config = config
        env = config.env_config
        c, k, size = config.channels, config.n_slots, config.image_size
        self.radius, self.box_size = float(env.radius), float(env.size)
        # input: the residual, the frame and two coordinate channels
        self.cnn = nn.Sequential(
            nn.Conv2d(8, c, 5, padding=2), nn.ReLU(),
            nn.Conv2d(c, c, 5, padding=2), nn.ReLU(),
            nn.Conv2d(c, k, 1),
        )
        self.log_temperature = nn.Parameter(torch.tensor(math.log(4.0)))
        # slot 0: the ego's known red; the others learned (start grey)
        self.register_buffer("ego_color", torch.tensor(COLORS[0] / 255.0, dtype=torch.float32))
        self.color_logits = nn.Parameter(torch.zeros(k - 1, 3))
        px = self.box_size / size
        centres = (torch.arange(size, dtype=torch.float32) + 0.5) * px
        xs = centres[None, :].expand(size, size)
        ys = centres.flip(0)[:, None].expand(size, size)
        self.register_buffer("grid", torch.stack([xs, ys], -1).reshape(-1, 2))  # (H W, 2) box units
        rows, cols = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
        self.register_buffer("pixel_rc", torch.stack([rows, cols], -1).reshape(-1, 2), persistent=False)
        lin = torch.linspace(-1, 1, size)
        self.register_buffer("coords", torch.stack([lin[None, :].expand(size, size), lin[:, None].expand(size, size)]))

        #: the trainer turns the window off for its first steps (a peak far from every ball
        #: gets no gradient toward one through a window)
        self.windowed = True

    def colors(self) -> torch.Tensor:
        return torch.cat([self.ego_color[None], torch.sigmoid(self.color_logits)])

    @staticmethod
    def to_float(frames: torch.Tensor | np.ndarray) -> torch.Tensor:
        x = torch.as_tensor(np.asarray(frames) if not torch.is_tensor(frames) else frames)
        if x.dtype == torch.uint8:
            x = x.float().div(255.0)
        return x.permute(0, 3, 1, 2) if x.shape[-1] == 3 else x

    def forward(self, frames) -> tuple[torch.Tensor, torch.Tensor]:
        """-> positions (B, K, 2) in box units and the reconstruction (B, 3, H, W)."""
        image = self.to_float(frames).to(self.grid)
        b = image.shape[0]
        colors = self.colors()
        coords = self.coords[None].expand(b, -1, -1, -1)
        residual = image
        positions, drawn = [], []
        scale = torch.exp(self.log_temperature)
        for k in range(self.config.n_slots):
            maps = self.cnn(torch.cat([residual, image, coords], 1))[:, k].reshape(b, -1) * scale
            if self.config.window > 0 and self.windowed:
                # the window's centre: where a window holds the most softmax mass (robust to
                # a one-pixel spike; between two equal balls, the one with more mass)
                size, w = self.config.image_size, self.config.window
                mass = torch.softmax(maps.detach(), -1).reshape(b, 1, size, size)
                mass = nn.functional.avg_pool2d(mass, 2 * w + 1, stride=1, padding=w, count_include_pad=False)
                peak = self.pixel_rc[mass.reshape(b, -1).argmax(-1)]  # (B, 2)
                near = ((self.pixel_rc[None] - peak[:, None]).abs() <= self.config.window).all(-1)
                maps = maps.masked_fill(~near, float("-inf"))
            weights = torch.softmax(maps, dim=-1)
            pos = weights @ self.grid  # (B, 2)
            disc = render_discs(pos[:, None], colors[k : k + 1], self.radius, self.box_size, self.config.image_size)[:, 0]
            residual = residual - disc
            positions.append(pos)
            drawn.append(disc)
        recon = torch.clamp(torch.stack(drawn, 1).sum(1), 0.0, 1.0)
        return torch.stack(positions, 1), recon


def reconstruction_loss(recon: torch.Tensor, image: torch.Tensor, blur_sigmas=(1.5, 3.0), blur_weight: float = 1.0):
    """Pixel MSE plus MSE of blurred copies (a long-range gradient for discs far from their ball)."""
    loss = ((recon - image) ** 2).mean()
    for sigma in blur_sigmas:
        loss = loss + blur_weight * ((blur(recon, sigma) - blur(image, sigma)) ** 2).mean() * sigma
    return loss


# ------------------------------------------------------------------ assignment and tracking
def permutations(n: int) -> np.ndarray:
    """(n!, n) all permutations of range(n), the identity first."""
    if not 0 <= n <= MAX_ASSIGN:
        raise ValueError(f"exact assignment enumerates permutations of at most {MAX_ASSIGN} objects, got {n}")
    return np.array(list(itertools.permutations(range(n))), dtype=np.int64).reshape(-1, n)


def best_permutation(cost: np.ndarray) -> np.ndarray:
    """Exact minimum-cost assignment: cost (..., n, n) with cost[i, j] the cost of row i taking
    column j -> (..., n) perm with row i assigned column perm[i] (ties: the first permutation)."""
    cost = np.asarray(cost, dtype=np.float64)
    n = cost.shape[-1]
    perms = permutations(n)  # (P, n)
    rows = np.arange(n)
    totals = cost[..., rows[None, :], perms].sum(-1)  # (..., P)
    return perms[np.argmin(totals, axis=-1)]


def track(positions: np.ndarray) -> np.ndarray:
    """Keep identities over time: positions (N, T, K, 2) of per-frame slots (slot 0 the ego) ->
    the same with each frame's slots 1.. reordered to match the previous frames' constant-velocity
    prediction (the previous position at t = 1) by the exact minimum squared distance."""
    pos = np.array(positions, dtype=np.float64, copy=True)
    n_seq, t_len, k = pos.shape[:3]
    if k <= 2:
        return pos
    perms = permutations(k - 1) + 1  # over slots 1..K-1
    for t in range(1, t_len):
        pred = pos[:, t - 1] if t == 1 else 2 * pos[:, t - 1] - pos[:, t - 2]
        cur = pos[:, t]
        # cost[i, p] = sum_j |pred_j - cur_perm_p[j]|^2
        cand = cur[:, perms]  # (N, P, K-1, 2)
        cost = ((cand - pred[:, None, 1:]) ** 2).sum((-1, -2))
        best = perms[np.argmin(cost, axis=1)]  # (N, K-1)
        pos[:, t, 1:] = np.take_along_axis(cur, best[..., None], axis=1)
    return pos


def velocity_step(prev: np.ndarray, pos: np.ndarray, prev_vel: np.ndarray | None, action: np.ndarray | None,
                  config: BilliardsConfig, contact: np.ndarray | None = None, *,
                  ball_contacts: bool = BALL_CONTACTS) -> np.ndarray:
    """The velocities (B, K, 2) at the frame with positions ``pos`` (B, K, 2), the frame before at
    ``prev``: per ball and axis, whichever of the finite difference ``pos - prev`` and the two
    wall-bounce unfoldings (the velocity after bouncing off the low or the high wall within the
    step, ``pos + prev - 2 wall``, a candidate only where the expected velocity heads for that wall)
    is nearest the velocity the dynamics lead one to expect. That expectation is each ball's
    previous velocity ``prev_vel`` and, for the ego (slot 0), the env's action rule
    (:func:`~.gnn.ego_command`) applied to it, each flown one step from ``prev`` with wall bounces.
    Rows of ``prev_vel`` that are NaN (or all rows, if it is None) have no previous
    velocity: their expectation is the finite difference itself, which already holds the action
    (a discrete action, which sets the velocity, is still applied). ``action`` (B, A) led from
    ``prev`` to ``pos`` (one-hot for discrete actions; None: the ego is expected to keep its velocity).

    With the action known, the ego (a kinematic body, billiards_env.physics) follows the env's
    contact rule: it is taken as stopped by a contact (velocity 0) where it covered more than
    ``EGO_SHORTFALL`` less ground than its command asked, or ends within ``EGO_CONTACT_MARGIN`` of
    touching a ball; otherwise, where it ends within ``EGO_AGREE`` of where its command flies it,
    its velocity is the commanded one after the walls' bounces (exact, not a difference of two
    noisy positions). ``contact`` (B,) bool, where known (the rewards of a recording: -1 for a step
    with an ego contact), says which egos touched a ball in the step, in place of that reading.

    With ``ball_contacts``, a ball other than the ego whose expected flight touches another ball or
    the ego within the step, where that contact explains its observed position better than free
    flight, is given the velocity after the contact (the contact's physics weighed against the
    observed displacement, :func:`_ball_contacts`) in place of the velocity above, which then blends
    the velocities before and after it; rows without a previous velocity are left as they are."""
    diff = pos - prev
    fresh = np.ones(len(pos), bool) if prev_vel is None else np.isnan(prev_vel).any(axis=(1, 2))
    expect = np.array(diff if prev_vel is None else np.where(fresh[:, None, None], diff, prev_vel), dtype=np.float64)
    if action is not None:
        action = np.asarray(action, dtype=np.float64)
        if action.shape[-1] == 2:
            action = np.clip(action, -config.ego_action_bound, config.ego_action_bound)  # as the env does
        directions = torch.from_numpy(DISCRETE_DIRECTIONS * config.action_force)
        u = ego_command(torch.from_numpy(expect[:, 0]), torch.from_numpy(action), directions,
                        config.ego_accel_scale, config.ego_max_speed).numpy()
        keep = fresh & (action.shape[-1] == 2)  # a continuous action is already in a fresh row's difference
        expect[:, 0] = np.where(keep[:, None], expect[:, 0], u)
    flown_pos, flown = (x.numpy() for x in free_flight(torch.from_numpy(prev), torch.from_numpy(expect), 1.0,
                                                       config.radius, config.size))
    low = pos + prev - 2 * config.radius  # after a bounce off the low wall: moving up
    high = pos + prev - 2 * (config.size - config.radius)  # off the high wall: moving down
    # a bounce needs a ball that was heading for that wall: without this, a wrong estimate that
    # matches an unfolding is kept step after step (growing as the ball leaves the wall)
    cands = np.stack([diff, np.where((low > 0) & (expect < 0), low, np.inf),
                      np.where((high < 0) & (expect > 0), high, np.inf)])
    pick = np.argmin(np.abs(cands - flown[None]), axis=0)
    vel = np.take_along_axis(cands, pick[None], axis=0)[0]
    if action is not None:
        if contact is None:  # read the contact off the positions
            short = np.linalg.norm(expect[:, 0], axis=-1) - np.linalg.norm(vel[:, 0], axis=-1) > EGO_SHORTFALL
            gap = np.linalg.norm(pos[:, 1:] - pos[:, :1], axis=-1).min(-1, initial=np.inf) - 2 * config.radius
            stopped = (short | (gap < EGO_CONTACT_MARGIN)) & ~keep
        else:
            stopped = np.asarray(contact, bool)
        agree = (np.linalg.norm(pos[:, 0] - flown_pos[:, 0], axis=-1) < EGO_AGREE) & ~keep
        vel[:, 0] = np.where(stopped[:, None], 0.0, np.where(agree[:, None], flown[:, 0], vel[:, 0]))
    if ball_contacts and not fresh.all():
        vel = np.where(fresh[:, None, None], vel, _ball_contacts(prev, pos, vel, expect, config))
    return vel


def _ball_contacts(prev: np.ndarray, pos: np.ndarray, vel: np.ndarray, expect: np.ndarray,
                   config: BilliardsConfig) -> np.ndarray:
    """``vel`` (B, K, 2) with each ball but the ego that touched another ball or the ego within
    the step given its velocity after the contact. Every pair is flown in straight lines from
    ``prev`` with the expected velocities ``expect`` (the ego's: its command); a ball's first
    contact, if any, gives the velocity after it by the env's rules (billiards_env.physics: between
    two balls an elastic exchange of the normal components, equal masses; a ball off the ego its
    normal component negated, always under the "stove" contact rule, while it approaches the ego
    under "elastic"). That is taken only where flying to the contact and on from it with that
    velocity lands nearer the observed position than flying on without a contact, and then as
    the product of two Gaussians: the contact's prediction (spread ``CONTACT_VELOCITY_SD``) and
    the velocity the observed displacement implies after the contact time s, ``(pos - prev -
    v s) / (1 - s)`` (spread ``sqrt(2) POSITION_SD / (1 - s)``)."""
    k = pos.shape[1]
    first = np.full(pos.shape[:2], np.inf)  # each ball's earliest contact time within the step
    after = np.zeros_like(pos)  # its velocity after that contact
    touch2 = (2 * config.radius) ** 2
    for i, j in itertools.combinations(range(k), 2):
        dx, dv = prev[:, j] - prev[:, i], expect[:, j] - expect[:, i]
        a, b, c = (dv**2).sum(-1), (dx * dv).sum(-1), (dx**2).sum(-1) - touch2
        disc = b * b - a * c
        s = (-b - np.sqrt(np.clip(disc, 0.0, None))) / np.maximum(a, 1e-12)
        hit = (disc > 0) & (b < 0) & (s <= 1.0) & (s >= -0.05)  # a little overlap allowed: estimates are noisy
        s = np.clip(s, 0.0, 1.0)
        normal = dx + dv * s[:, None]
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
        if i == 0:  # ball j off the ego
            vn = (expect[:, j] * normal).sum(-1, keepdims=True)
            bounce = (vn < 0) | (config.contact_rule == "stove")
            changes = [(j, np.where(bounce, expect[:, j] - 2 * vn * normal, expect[:, j]))]
        else:
            rel = (dv * normal).sum(-1, keepdims=True)
            changes = [(i, expect[:, i] + rel * normal), (j, expect[:, j] - rel * normal)]
        for ball, new in changes:
            take = hit & (s < first[:, ball])
            first[:, ball] = np.where(take, s, first[:, ball])
            after[:, ball] = np.where(take[:, None], new, after[:, ball])
    out = vel.copy()
    for ball in range(1, k):
        has = np.isfinite(first[:, ball])
        s = np.where(has, first[:, ball], 0.0)[:, None]
        v0, moved = expect[:, ball], pos[:, ball] - prev[:, ball]
        miss_contact = np.linalg.norm(v0 * s + after[:, ball] * (1 - s) - moved, axis=-1)
        miss_free = np.linalg.norm(v0 - moved, axis=-1)
        rest = np.maximum(1 - s, 1e-3)
        observed = (moved - v0 * s) / rest
        var_observed = 2 * POSITION_SD**2 / rest**2
        w = var_observed / (var_observed + CONTACT_VELOCITY_SD**2)
        take = has & (miss_contact < miss_free)
        out[:, ball] = np.where(take[:, None], w * after[:, ball] + (1 - w) * observed, vel[:, ball])
    return out


def estimate_states(positions: np.ndarray, actions: np.ndarray, config: BilliardsConfig,
                    contacts: np.ndarray | None = None, *, ball_contacts: bool = BALL_CONTACTS) -> np.ndarray:
    """Tracked positions (N, T, K, 2) and the actions (N, T, A) (``actions[:, t]`` led to frame t)
    -> states (N, T, K, 4) with :func:`velocity_step`'s velocities, frame by frame (frame 0: frame 1's).
    ``contacts`` (N, T) bool, where known: the ego touched a ball in the step that led to frame t."""
    pos = np.asarray(positions, dtype=np.float64)
    vel = np.zeros_like(pos)
    for t in range(1, pos.shape[1]):
        vel[:, t] = velocity_step(pos[:, t - 1], pos[:, t], vel[:, t - 1] if t > 1 else None, actions[:, t], config,
                                  None if contacts is None else contacts[:, t], ball_contacts=ball_contacts)
    if pos.shape[1] > 1:
        vel[:, 0] = vel[:, 1]
    return np.concatenate([pos, vel], axis=-1)


def refine_positions(encoder: SlotEncoder, image: torch.Tensor, pos: torch.Tensor, steps: int,
                     lr: float = REFINE_LR) -> torch.Tensor:
    """Analysis by synthesis: move positions (B, K, 2) by ``steps`` Adam steps (torch's update
    rule, betas 0.9 / 0.999) down the pixel error ``sum (clamp(sum_k disc_k colour_k, 0, 1) -
    frame)^2`` between the frames (B, 3, H, W) in [0, 1] and the discs drawn in the slots'
    colours (:func:`render_discs`). The gradient is written out (a disc's coverage changes only
    on its anti-aliased rim, by the pixel's direction from the centre over the pixel size), which
    is 2-3x faster than autograd for one frame and equal to it to float precision (tested).
    Adam works per coordinate, so each frame's result does not depend on the others in the batch."""
    b1, b2, eps = 0.9, 0.999, 1e-8
    colors = encoder.colors().detach().to(pos)  # (K, 3)
    px = encoder.box_size / encoder.config.image_size
    p, m, v = pos.clone(), torch.zeros_like(pos), torch.zeros_like(pos)
    for t in range(1, steps + 1):
        dx, dy, dist, u = _coverage(p, encoder.radius, encoder.box_size, encoder.config.image_size)
        drawn = torch.einsum("bkhw,kc->bchw", u.clamp(0.0, 1.0), colors)
        g_drawn = 2 * (drawn.clamp(0.0, 1.0) - image) * ((drawn >= 0) & (drawn <= 1))
        g_u = torch.einsum("bchw,kc->bkhw", g_drawn, colors) * ((u >= 0) & (u <= 1)) / (px * dist)
        g = torch.stack([(g_u * dx).sum((-1, -2)), (g_u * dy).sum((-1, -2))], -1)
        m.mul_(b1).add_(g, alpha=1 - b1)
        v.mul_(b2).addcmul_(g, g, value=1 - b2)
        p = p - lr / (1 - b1**t) * m / (v.sqrt() / math.sqrt(1 - b2**t) + eps)
    return p


def encode_frames(encoder: SlotEncoder, frames: np.ndarray, batch: int = 512, refine: int | None = None) -> np.ndarray:
    """Per-frame slot positions of frames (..., H, W, 3) uint8 -> (..., K, 2) float64 (untracked):
    the CNN's, refined by ``refine`` steps (default: the model's ``refine_steps``)."""
    frames = np.asarray(frames)
    lead = frames.shape[:-3]
    flat = frames.reshape(-1, *frames.shape[-3:])
    steps = encoder.config.refine_steps if refine is None else refine
    encoder.eval()
    out = []
    for i in range(0, len(flat), batch):
        with torch.inference_mode():
            image = encoder.to_float(torch.as_tensor(flat[i : i + batch])).to(encoder.grid)
            pos = encoder(image)[0]
        if steps:
            pos = refine_positions(encoder, image, pos, steps)
        out.append(pos.cpu().double().numpy())  # to the CPU first: MPS has no float64
    pos = np.concatenate(out) if out else np.zeros((0, encoder.config.n_slots, 2))
    return pos.reshape(*lead, encoder.config.n_slots, 2)


def infer_states(encoder: SlotEncoder, frames: np.ndarray, actions: np.ndarray,
                 contacts: np.ndarray | None = None, *, ball_contacts: bool = BALL_CONTACTS) -> np.ndarray:
    """Sequences of frames (N, T, H, W, 3) and their actions (N, T, A) (and the ego's contacts
    (N, T), where known) -> tracked latent states (N, T, K, 4) in box units (:func:`estimate_states`)."""
    return estimate_states(track(encode_frames(encoder, frames)), actions, encoder.config.env_config, contacts,
                           ball_contacts=ball_contacts)
