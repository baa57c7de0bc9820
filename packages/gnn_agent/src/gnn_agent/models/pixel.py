"""The pixel world model: the image model, the GNN on the states it infers, and its renderer.

:class:`PixelWorldModel` is a :class:`~gnn_agent.models.WorldModel`: its states
are the latent states the image model infers from frames (positions in box
units, velocities from the tracked positions and the actions, ego first), so planners use it as they use
the state GNN. Beside ``rollout`` it has :meth:`infer` (frame histories ->
states) and :meth:`render` (states -> frames: the decoder).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from ..storage import write_json
from .gnn import GNNWorldModel
from .perception import (
    BALL_CONTACTS,
    SlotEncoder,
    best_permutation,
    encode_frames,
    infer_states,
    render_discs,
    velocity_step,
)


class PixelWorldModel:
    """Image model + state dynamics (any ``WorldModel`` over inferred states, normally a GNN)."""

    def __init__(self, encoder: SlotEncoder, dynamics: GNNWorldModel) -> None:
        if dynamics.config != encoder.config.env_config:
            raise ValueError("the image model and the dynamics come from different env configs")
        self.encoder = encoder.eval()
        self.dynamics = dynamics
        self.config = dynamics.config
        self.any_n = False
        #: the colour scheme of the frames it was trained on (``load_pixel_model`` sets it)
        self.ball_colors = "distinct"
        #: whether its velocities resolve the other balls' contacts inside a step (as its GNN was trained;
        #: ``load_pixel_model`` sets it from the index)
        self.ball_contacts = BALL_CONTACTS

    @property
    def action_dim(self) -> int:
        return self.dynamics.action_dim

    def rollout(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.dynamics.rollout(states, actions)

    def predict(self, state: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, float]:
        return self.dynamics.predict(state, action)

    def infer(self, frames: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Frame histories (B, T, H, W, 3) uint8 and their actions (B, T, A) (``actions[:, t]`` led
        to frame t) -> latent states (B, T, n, 4), tracked (:func:`~.perception.estimate_states`)."""
        return infer_states(self.encoder, frames, actions, ball_contacts=self.ball_contacts)

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """Single frames (..., H, W, 3) -> untracked slot positions (..., n, 2)."""
        return encode_frames(self.encoder, frames)

    @torch.inference_mode()
    def render(self, states: np.ndarray) -> np.ndarray:
        """States (..., n, >=2) -> frames (..., H, W, 3) uint8 drawn with the learned slot colours."""
        states = np.asarray(states)
        lead, n = states.shape[:-2], states.shape[-2]
        pos = torch.as_tensor(states[..., :2].reshape(-1, n, 2), dtype=torch.float32)
        enc = self.encoder
        discs = render_discs(pos, enc.colors(), enc.radius, enc.box_size, enc.config.image_size)
        img = torch.clamp(discs.sum(1), 0, 1).permute(0, 2, 3, 1)
        return (img.numpy() * 255 + 0.5).astype(np.uint8).reshape(*lead, *img.shape[1:])


class FrameTracker:
    """Per-environment frame history for acting from pixels: the last two tracked slot
    positions and the last velocities of each of K environments. Each new frame's slots are put
    in order (matched to the constant-velocity prediction) and given velocities by
    :func:`~.perception.velocity_step` from the previous frame and the actions that led to the
    new one, as :meth:`PixelWorldModel.infer` does for a whole sequence. An environment's first
    frame (after :meth:`reset`, or where ``starts`` says so) has velocity 0."""

    def __init__(self, model: PixelWorldModel) -> None:
        self.model = model
        self.history: list[np.ndarray] = []  # at most two (K, n, 2) arrays, oldest first
        self.velocity: np.ndarray | None = None  # (K, n, 2) at the last frame; NaN rows: no velocity yet

    def reset(self) -> None:
        self.history, self.velocity = [], None

    def update(self, frames: np.ndarray, actions: np.ndarray | None = None, starts: np.ndarray | None = None) -> np.ndarray:
        """frames (K, H, W, 3), the actions (K, A) in the model's format that led to them (None:
        unknown), ``starts`` (K,) bool: the environments whose episode begins with this frame
        (SB3's ``episode_start``) -> states (K, n, 4), and remember them."""
        pos = self.model.encode(frames)  # (K, n, 2)
        if self.history and self.history[-1].shape != pos.shape:
            self.reset()  # a new batch of environments
        starts = np.zeros(len(pos), bool) if starts is None else np.broadcast_to(np.asarray(starts, bool), len(pos))
        starts = starts | (not self.history)
        vel = np.zeros_like(pos)
        if not starts.all():
            prev = self.history[-1]
            pred = prev if len(self.history) == 1 else 2 * prev - self.history[-2]
            n = pos.shape[1]
            if n > 2:  # reorder slots 1.. (the ego is slot 0 by its colour); not at an episode's first frame
                cost = ((pred[:, 1:, None] - pos[:, None, 1:]) ** 2).sum(-1)  # (K, n-1, n-1)
                perm = best_permutation(cost) + 1
                ordered = np.concatenate([pos[:, :1], np.take_along_axis(pos, perm[..., None], axis=1)], axis=1)
                pos = np.where(starts[:, None, None], pos, ordered)
            vel = velocity_step(prev, pos, self.velocity, actions, self.model.config,
                                ball_contacts=self.model.ball_contacts)
            vel[starts] = 0.0
        older = self.history[-1].copy() if self.history else pos.copy()
        older[starts] = pos[starts]  # a first frame predicts itself next (as track does at t = 1)
        self.history = [older, pos]
        self.velocity = vel.copy()
        self.velocity[starts] = np.nan  # the next frame's expectation is its own finite difference
        return np.concatenate([pos, vel], axis=-1)


PIXEL_FORMAT = "gnn-agent-pixel-model"
#: the index format: 4 says whether the velocities resolve the other balls' contacts (``ball_contacts``); 3, read
#: as without them, is refined positions and velocities with the ego's contact rule (2: without that rule; 1: the
#: CNN's positions and finite differences; neither is what the current inference gives)
PIXEL_VERSION = 4
READABLE_PIXEL_VERSIONS = (3, 4)
#: the pixel models shipped in the wheel (``gnn_agent/pretrained/pixel/NAME/pixel.json``): one per avoidance
#: preset, and ``PRESET-same`` for hard mode (``ball_colors="same"``)
PRETRAINED_PIXEL = ("avoid-continuous", "avoid-discrete", "avoid-discrete-same")


def shipped_pixel_name(preset: str, ball_colors: str = "distinct") -> str:
    """The shipped pixel model for a preset and colour scheme (ValueError if there is none)."""
    name = preset if ball_colors == "distinct" else f"{preset}-{ball_colors}"
    if name not in PRETRAINED_PIXEL:
        raise ValueError(f"no shipped pixel model for {preset} with {ball_colors!r} ball colours (shipped: "
                         f"{list(PRETRAINED_PIXEL)}): pass --pixel-model (a run directory of `train --model pixel`)")
    return name


def pretrained_pixel_path(name: str) -> Path:
    if name not in PRETRAINED_PIXEL:
        raise ValueError(f"no pretrained pixel model {name!r}; available: {list(PRETRAINED_PIXEL)}")
    return Path(__file__).parent.parent / "pretrained" / "pixel" / name / "pixel.json"


def _index(path: Path) -> tuple[Path, dict]:
    from ..training.checkpoint import CheckpointError

    index = path / "pixel.json" if path.is_dir() else path
    try:
        meta = json.loads(index.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{index}: no pixel model here ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != PIXEL_FORMAT:
        raise CheckpointError(f"{index}: not a pixel model index")
    if meta.get("format_version") not in READABLE_PIXEL_VERSIONS:
        raise CheckpointError(
            f"{index}: pixel model format {meta.get('format_version')!r}, this version reads "
            f"{list(READABLE_PIXEL_VERSIONS)}: its GNN "
            "was trained on states the current inference (refined positions, velocities estimated with the ego's "
            "contact rule) no longer gives. "
            "Train the GNN stage again: remove the run's dynamics/ and rerun `gnn-agent train --model pixel` with "
            "--resume (the image model is reused)")
    if meta["format_version"] >= 4 and not isinstance(meta.get("ball_contacts"), bool):
        raise CheckpointError(f"{index}: ball_contacts must be true or false in a format-4 index")
    return index, meta


def index_ball_contacts(meta: dict) -> bool:
    """Whether a pixel model's index says its velocities resolve the other balls' contacts (absent, as in
    format 3: no)."""
    return bool(meta.get("ball_contacts", False))


def export_pixel_model(run: str | os.PathLike, into: str | os.PathLike, name: str) -> Path:
    """Copy a pixel model (a run directory of ``train --model pixel``, or an exported one) into
    ``into/name/`` without optimizer state: the image model, the dynamics' best checkpoint (else
    its last) and the index; -> the new ``pixel.json``."""
    from ..storage import check_name
    from ..training.checkpoint import load_run, save_checkpoint
    from ..training.pixel_trainer import load_perception, save_perception

    check_name(name, "model name")
    index, meta = _index(Path(run))
    root, out = index.parent, Path(into) / name
    encoder, pmeta = load_perception(root / meta["perception"])
    net, dmeta, used = load_run(root / meta["dynamics"])
    save_perception(out, "perception", encoder, {"source": str(root / meta["perception"]), **pmeta["state"]})
    save_checkpoint(out, "dynamics", net, None, {"source": str(used), **{
        k: dmeta["state"].get(k) for k in ("train_config", "global_step", "train_seconds")}})
    return write_json(out / "pixel.json", {**meta, "perception": "perception.json", "dynamics": "dynamics.json"})


def load_pixel_model(path: str | os.PathLike, device: str = "cpu") -> PixelWorldModel:
    """A pixel model from a run directory of ``gnn-agent train --model pixel`` (its ``pixel.json``),
    an exported one, or a shipped one by name (:data:`PRETRAINED_PIXEL`, unless a path of that name
    exists)."""
    from .. import load_model
    from ..training.pixel_trainer import load_perception

    path = Path(path)
    if str(path) in PRETRAINED_PIXEL and not path.exists():
        path = pretrained_pixel_path(str(path))
    index, meta = _index(path)
    root = index.parent
    encoder, _ = load_perception(root / meta["perception"])
    model = PixelWorldModel(encoder, load_model(root / meta["dynamics"], device))
    model.ball_colors = meta.get("ball_colors", "distinct")
    model.ball_contacts = index_ball_contacts(meta)
    return model
