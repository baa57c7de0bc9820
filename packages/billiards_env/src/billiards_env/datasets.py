"""Offline datasets for world models, in STOVE's layout (docs/design.md section 4).

One split is one compressed ``.npz`` file, loaded with ``allow_pickle=False``:

=================  ===========================  =========================================
key                shape, dtype                 meaning
=================  ===========================  =========================================
``states``         (N, T, n, 4) float64         [x, y, vx, vy] of every ball, ego first
``images``         (N, T, H, W, 3) uint8        frames of ``states`` (absent: ``--no-images``)
``actions``        (N, T, A) float32            ego actions; one-hot (A = 9) if discrete
``rewards``        (N, T, 1) float32            -1 for a step with an ego contact, else 0
``dones``          (N, T, 1) bool               episode end (never: sequences are cut at T)
``initial_states`` (N, n, 4) float64            the reset state before ``actions[:, 0]``
``metadata``       0-d str (JSON)               config, policy, seed, versions, convention
=================  ===========================  =========================================

Index convention (as STOVE's files mean it, without their wrap-around):
``actions[:, t]`` is the action that produced ``states[:, t]`` (from
``states[:, t-1]``, or from ``initial_states`` for t = 0), and ``rewards[:, t]``
is the reward of that step. So a world model learns
``states[:, t-1], actions[:, t] -> states[:, t], rewards[:, t]``.

STOVE's own pickles store the action that produced frame t at index t-1 (the
first action wraps around to index T-1); :func:`export_stove` and
:func:`import_stove` convert exactly.

Generation is deterministic from the seed: sequence i of a split uses its own
generator ``default_rng([seed, split_id, i])``, so it is the same whatever the
number of workers.
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import time
import warnings
import zipfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_all_start_methods, get_context
from pathlib import Path
from typing import Any

import numpy as np

from .config import BilliardsConfig, get_config
from .physics import N_DISCRETE_ACTIONS, World
from .policies import BALL_POLICIES, EGO_POLICIES, get_ball_policy, make_ego_policy
from .render import check_ball_colors, draw

FORMAT = "billiards-env-dataset"
FORMAT_VERSION = 1
SPLITS = {"train": 0, "test": 1}
INDEX_CONVENTION = (
    "actions[:, t] produced states[:, t] from states[:, t-1] (from initial_states for t = 0); "
    "rewards[:, t] and dones[:, t] belong to that step; images[:, t] renders states[:, t]"
)
REQUIRED = ("states", "actions", "rewards", "dones", "metadata")


class DatasetError(ValueError):
    """A dataset file is missing, truncated, corrupt, foreign or inconsistent."""


@dataclass
class Dataset:
    """One split: arrays in STOVE's layout plus metadata."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    metadata: dict[str, Any]
    images: np.ndarray | None = None
    initial_states: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_sequences(self) -> int:
        return self.states.shape[0]

    @property
    def length(self) -> int:
        return self.states.shape[1]

    @property
    def config(self) -> BilliardsConfig:
        return BilliardsConfig.from_dict(self.metadata["config"])

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: getattr(self, k) for k in ("states", "actions", "rewards", "dones")}
        for k in ("images", "initial_states"):
            if getattr(self, k) is not None:
                out[k] = getattr(self, k)
        return out

    def discrete_actions(self) -> np.ndarray:
        """Action indices (N, T) of a discrete dataset."""
        if self.metadata["config"]["action_mode"] != "discrete":
            raise ValueError("not a discrete-action dataset")
        return self.actions.argmax(axis=-1)

    def table1_row(self) -> dict[str, Any]:
        """The paper's Table 1 figures: action space and dtype, mean reward per sequence."""
        per_seq = self.rewards.sum(axis=(1, 2))
        mode = self.metadata["config"]["action_mode"]
        bound = self.metadata["config"]["ego_action_bound"]
        space = {"discrete": f"Discrete({N_DISCRETE_ACTIONS}), one-hot", "continuous": f"Box(-{bound}, {bound}, (2,))"}
        return {
            "action_space": space.get(mode, "Box(-1, 1, (2,))"),
            "action_dtype": "int (stored one-hot float32)" if mode == "discrete" else "float32",
            "mean_reward": float(per_seq.mean()),
            "se_reward": float(per_seq.std(ddof=1) / np.sqrt(len(per_seq))) if len(per_seq) > 1 else float("nan"),
        }


# ----------------------------------------------------------------------------- generation
def _sequence(world: World, ego, ball_policy, rng: np.random.Generator, length: int):
    cfg = world.config
    passive = ball_policy is BALL_POLICIES["passive"]
    world.set_state(world.sample_initial_state(rng))
    initial = world.get_state()
    ego.reset(rng)
    states = np.empty((length, cfg.n_balls, 4))
    actions = np.zeros((length, N_DISCRETE_ACTIONS if cfg.action_mode == "discrete" else 2), dtype=np.float32)
    rewards = np.zeros((length, 1), dtype=np.float32)
    state = initial
    for t in range(length):
        action = ego(state, rng)
        if cfg.action_mode != "discrete":
            action = np.asarray(action, dtype=np.float32)  # apply exactly what is stored
        others = None if passive else ball_policy(state, rng)
        rewards[t, 0] = -1.0 if world.step(action, others) else 0.0
        if cfg.action_mode == "discrete":
            actions[t, int(action)] = 1.0
        else:
            actions[t] = action
        state = world.get_state()
        states[t] = state
    return initial, states, actions, rewards


def _generate_chunk(args: tuple) -> dict[str, Any]:
    config_dict, policy, ball_policy, seed, split_id, indices, length, image_size, colors = args
    cfg = BilliardsConfig.from_dict(config_dict)
    world = World(cfg)
    ego = make_ego_policy(policy, cfg)
    balls = get_ball_policy(ball_policy)
    k = len(indices)
    out = {
        "initial_states": np.empty((k, cfg.n_balls, 4)),
        "states": np.empty((k, length, cfg.n_balls, 4)),
        "actions": np.empty((k, length, N_DISCRETE_ACTIONS if cfg.action_mode == "discrete" else 2), np.float32),
        "rewards": np.empty((k, length, 1), np.float32),
    }
    t0 = time.perf_counter()
    for j, i in enumerate(indices):
        rng = np.random.default_rng([seed, split_id, i])
        out["initial_states"][j], out["states"][j], out["actions"][j], out["rewards"][j] = _sequence(
            world, ego, balls, rng, length
        )
    t1 = time.perf_counter()
    if image_size:
        out["images"] = draw(out["states"][..., :2], cfg.radius, cfg.size, image_size, colors)
    out["timings"] = {"physics": t1 - t0, "render": time.perf_counter() - t1}
    return out


def generate(
    preset: str | BilliardsConfig = "avoid-discrete",
    policy: str = "monte-carlo",
    n_sequences: int = 1000,
    length: int = 100,
    *,
    seed: int = 0,
    split: str = "train",
    images: bool = True,
    image_size: int = 32,
    ball_policy: str = "passive",
    workers: int = 1,
    progress: bool = False,
    ball_colors: str = "distinct",
    **overrides: Any,
) -> Dataset:
    """Generate ``n_sequences`` sequences of ``length`` steps with a scripted ego policy.

    ``policy``: ``random`` (uniform), ``monte-carlo`` (STOVE's: keep the action,
    switch with probability p ~ U(0.2, 0.3) per step) or ``passive``.
    ``ball_colors``: the images' colour scheme, ``"distinct"`` or ``"same"`` (hard mode:
    every non-ego ball the same green); recorded in the metadata when not the default.
    """
    from . import __version__

    cfg = get_config(preset, **overrides)
    if policy not in EGO_POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose one of {sorted(EGO_POLICIES)}")
    get_ball_policy(ball_policy)
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
    for name, value, low in (("n_sequences", n_sequences, 1), ("length", length, 1), ("workers", workers, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    if images and (not isinstance(image_size, int) or not 8 <= image_size <= 256):
        raise ValueError(f"image_size must be an int in [8, 256], got {image_size!r}")

    chunk = max(1, min(50, -(-n_sequences // (4 * workers))))
    jobs = [
        (cfg.to_dict(), policy, ball_policy, seed, SPLITS[split], list(range(s, min(s + chunk, n_sequences))),
         length, image_size if images else 0, check_ball_colors(ball_colors))
        for s in range(0, n_sequences, chunk)
    ]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_sequences, desc=f"{split} sequences", unit="seq")
    t0 = time.perf_counter()
    parts: list[dict[str, Any]] = []
    if workers == 1:
        for job in jobs:
            parts.append(_generate_chunk(job))
            if bar is not None:
                bar.update(len(job[5]))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context()) as pool:
            for job, part in zip(jobs, pool.map(_generate_chunk, jobs)):
                parts.append(part)
                if bar is not None:
                    bar.update(len(job[5]))
    if bar is not None:
        bar.close()
    keys = ["initial_states", "states", "actions", "rewards"] + (["images"] if images else [])
    merged = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    timings = {
        "physics_cpu": sum(p["timings"]["physics"] for p in parts),
        "render_cpu": sum(p["timings"]["render"] for p in parts),
        "wall": time.perf_counter() - t0,
    }
    metadata = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "split": split,
        "preset": preset if isinstance(preset, str) else None,
        "config": cfg.to_dict(),
        "policy": policy,
        "ball_policy": ball_policy,
        "seed": seed,
        "n_sequences": n_sequences,
        "length": length,
        "image_size": image_size if images else None,
        **({"ball_colors": ball_colors} if ball_colors != "distinct" else {}),
        "index_convention": INDEX_CONVENTION,
        "versions": _versions(__version__),
    }
    return Dataset(
        states=merged["states"],
        actions=merged["actions"],
        rewards=merged["rewards"],
        dones=np.zeros(merged["rewards"].shape, dtype=bool),
        metadata=metadata,
        images=merged.get("images"),
        initial_states=merged["initial_states"],
        timings=timings,
    )


def _mp_context():
    """fork where it is safe (plain scripts need no ``if __name__ == "__main__"``
    guard then); spawn once torch is loaded, since forking after torch has
    started its thread pools can deadlock."""
    if "fork" in get_all_start_methods() and "torch" not in sys.modules:
        return get_context("fork")
    return get_context("spawn")


def _versions(own: str) -> dict[str, str]:
    import gymnasium
    import pettingzoo
    import pymunk

    return {
        "billiards-env": own,
        "pymunk": pymunk.version,
        "numpy": np.__version__,
        "gymnasium": gymnasium.__version__,
        "pettingzoo": pettingzoo.__version__,
    }


# ----------------------------------------------------------------------------- files
def save(dataset: Dataset, path: str | os.PathLike) -> Path:
    """Write one split as a compressed .npz, atomically (temp file + rename)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"dataset files end in .npz, got {path.name!r}")
    _validate(dataset.arrays(), dataset.metadata, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, metadata=np.array(json.dumps(dataset.metadata)), **dataset.arrays())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load(path: str | os.PathLike, *, images: bool = True) -> Dataset:
    """Load and validate a split written by :func:`save` (never unpickles).

    ``images=False`` skips decompressing the frames.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such dataset file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = set(npz.files)
            missing = [k for k in REQUIRED if k not in names]
            if missing:
                raise DatasetError(
                    f"{path}: not a billiards-env dataset (missing {', '.join(missing)}; has {sorted(names)})"
                )
            metadata = _parse_metadata(npz["metadata"], path)
            wanted = [k for k in ("states", "actions", "rewards", "dones", "initial_states", "images") if k in names]
            if not images and "images" in wanted:
                wanted.remove("images")
            arrays = {k: npz[k] for k in wanted}
    except DatasetError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise DatasetError(f"{path}: unreadable or truncated dataset file ({type(exc).__name__}: {exc})") from None
    except Exception as exc:  # zlib.error and other decoder failures
        raise DatasetError(f"{path}: corrupt dataset file ({type(exc).__name__}: {exc})") from None
    _validate(arrays, metadata, str(path))
    return Dataset(metadata=metadata, **arrays)


def _parse_metadata(raw: np.ndarray, path: Path) -> dict[str, Any]:
    if raw.dtype.kind != "U" or raw.shape != ():
        raise DatasetError(f"{path}: metadata must be a JSON string")
    try:
        metadata = json.loads(str(raw))
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: metadata is not valid JSON ({exc})") from None
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT:
        raise DatasetError(f"{path}: not a billiards-env dataset (metadata format is not {FORMAT!r})")
    if metadata.get("format_version") != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: dataset format version {metadata.get('format_version')!r}, this billiards-env reads "
            f"{FORMAT_VERSION}"
        )
    return metadata


def _validate(arrays: dict[str, np.ndarray], metadata: dict[str, Any], where: str) -> None:
    def fail(msg: str):
        raise DatasetError(f"{where}: {msg}")

    try:
        cfg = BilliardsConfig.from_dict(metadata["config"])
    except (KeyError, TypeError, ValueError) as exc:
        fail(f"metadata has no valid config ({exc})")
    states = arrays["states"]
    if states.ndim != 4 or states.shape[2:] != (cfg.n_balls, 4):
        fail(f"states must have shape (N, T, {cfg.n_balls}, 4), got {states.shape}")
    n, t = states.shape[:2]
    a = N_DISCRETE_ACTIONS if cfg.action_mode == "discrete" else 2
    expected = {
        "states": ((n, t, cfg.n_balls, 4), "f"),
        "actions": ((n, t, a), "f"),
        "rewards": ((n, t, 1), "f"),
        "dones": ((n, t, 1), "b"),
        "initial_states": ((n, cfg.n_balls, 4), "f"),
    }
    if "images" in arrays:
        size = metadata.get("image_size") or arrays["images"].shape[2]
        expected["images"] = ((n, t, size, size, 3), "u")
    for key, (shape, kind) in expected.items():
        if key not in arrays:
            continue
        arr = arrays[key]
        if arr.shape != shape:
            fail(f"{key} must have shape {shape}, got {arr.shape}")
        if arr.dtype.kind != kind or (key == "images" and arr.dtype != np.uint8):
            fail(f"{key} has dtype {arr.dtype}, expected {'uint8' if key == 'images' else kind + ' kind'}")
    for key in ("states", "initial_states", "actions", "rewards"):
        if key in arrays and not np.isfinite(arrays[key]).all():
            fail(f"{key} contain NaN or inf")
    for key in ("states", "initial_states"):
        if key in arrays:
            _check_states(arrays[key], cfg, key, fail)
    _check_actions(arrays["actions"], cfg, fail)
    rewards = arrays["rewards"]
    if not np.isin(rewards, (-1.0, 0.0)).all():
        fail("rewards must be -1 (a step with an ego contact) or 0")


def _check_states(states: np.ndarray, cfg: BilliardsConfig, key: str, fail) -> None:
    """Every centre in the box and every speed within max_speed, as the world keeps them."""
    pos, vel = states[..., :2], states[..., 2:]
    if (pos < 0).any() or (pos > cfg.size).any():
        fail(f"{key}: ball centres must lie in the box [0, {cfg.size}]^2 (found {pos.min():g} .. {pos.max():g})")
    speed = np.sqrt((vel**2).sum(axis=-1))
    if (speed > cfg.max_speed * (1 + 1e-6)).any():
        fail(f"{key}: speeds must be <= max_speed = {cfg.max_speed} (found {speed.max():g})")


def _check_actions(actions: np.ndarray, cfg: BilliardsConfig, fail) -> None:
    """Inside the ego's action space: one-hot rows if discrete, else inside the action box."""
    if cfg.action_mode == "discrete":
        if not (np.isin(actions, (0.0, 1.0)).all() and (actions.sum(axis=-1) == 1).all()):
            fail(f"discrete actions must be one-hot rows of {N_DISCRETE_ACTIONS}")
        return
    bound = cfg.ego_action_bound if cfg.action_mode == "continuous" else 1.0
    if (np.abs(actions) > bound).any():
        fail(f"actions must lie in [-{bound}, {bound}] (found {np.abs(actions).max():g})")


# ----------------------------------------------------------------------------- STOVE layout
_STOVE_SCALARS = ("type", "action_force", "action_space", "res", "hw", "n", "t", "m", "granularity", "r",
                  "friction_coefficient", "coord_lim")


def to_stove(dataset: Dataset) -> dict[str, Any]:
    """STOVE's dict layout (``X``, ``y``, ``action``, ``reward``, ``done`` and its scalars)."""
    cfg = dataset.config
    if cfg.action_mode != "discrete":
        warnings.warn("STOVE's layout was made for discrete actions; continuous actions are stored as they are",
                      stacklevel=2)
    if dataset.images is None:
        raise ValueError("STOVE's layout needs images (X); generate without --no-images")
    return {
        "X": dataset.images.astype(np.float32) / 255.0,
        "y": dataset.states,
        # STOVE stores the action that produced frame t at index t-1 (frame 0's at T-1)
        "action": np.roll(dataset.actions, -1, axis=1),
        "reward": dataset.rewards,
        "done": dataset.dones.astype(np.float32),
        "type": "AvoidanceTask",
        "action_force": cfg.action_force,
        "action_space": N_DISCRETE_ACTIONS if cfg.action_mode == "discrete" else 2,
        "res": dataset.images.shape[2],
        "hw": cfg.size,
        "n": cfg.n_balls,
        "t": 1.0,
        "m": cfg.mass,
        "granularity": cfg.substeps,
        "r": cfg.radius,
        "friction_coefficient": 0,
        "coord_lim": cfg.size,
    }


def export_stove(dataset: Dataset, path: str | os.PathLike) -> Path:
    """Write STOVE's pickle layout (protocol 4), atomically. Opt-in interoperability."""
    path = Path(path)
    data = to_stove(dataset)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            pickle.dump(data, f, protocol=4)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def from_stove(data: dict[str, Any], split: str = "train") -> Dataset:
    """Convert STOVE's dict layout into a :class:`Dataset` (metadata from its scalars)."""
    missing = [k for k in ("X", "y", "action", "reward") if k not in data]
    if missing:
        raise DatasetError(f"not STOVE's layout: missing {missing}")
    try:
        return _from_stove(data, split)
    except DatasetError:
        raise
    except (ValueError, TypeError, IndexError, KeyError, AttributeError) as exc:
        raise DatasetError(f"not STOVE's layout: {type(exc).__name__}: {exc}") from None


def _from_stove(data: dict[str, Any], split: str) -> Dataset:
    states = np.asarray(data["y"], dtype=np.float64)
    if states.ndim != 4:
        raise DatasetError(f"not STOVE's layout: y must have shape (N, T, n, 4), got {states.shape}")
    actions = np.roll(np.asarray(data["action"], dtype=np.float32), 1, axis=1)
    discrete = actions.shape[-1] == N_DISCRETE_ACTIONS
    cfg = BilliardsConfig(
        mode="avoidance",
        n_balls=int(data.get("n", states.shape[2])),
        radius=float(np.asarray(data.get("r", 1.0)).ravel()[0]),
        size=float(data.get("hw", 10.0)),
        mass=float(np.asarray(data.get("m", 1.0)).ravel()[0]),
        substeps=int(data.get("granularity", 50)),
        action_mode="discrete" if discrete else "continuous",
        action_force=float(data.get("action_force", 0.6)),
    )
    images = np.asarray(data["X"])
    if images.dtype.kind == "f":
        images = np.rint(np.clip(images, 0.0, 1.0) * 255.0).astype(np.uint8)
    rewards = np.asarray(data["reward"], dtype=np.float32)
    done = np.asarray(data.get("done", np.zeros_like(rewards))) != 0
    metadata = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "split": split,
        "preset": None,
        "config": cfg.to_dict(),
        "policy": "unknown (imported from STOVE's layout)",
        "ball_policy": "passive",
        "seed": None,
        "n_sequences": states.shape[0],
        "length": states.shape[1],
        "image_size": images.shape[2],
        "index_convention": INDEX_CONVENTION,
        "versions": {"imported": "STOVE pickle"},
        "stove_scalars": {k: _jsonable(data[k]) for k in _STOVE_SCALARS if k in data},
    }
    dataset = Dataset(states=states, actions=actions, rewards=rewards, dones=done, metadata=metadata, images=images)
    _validate(dataset.arrays(), metadata, "STOVE data")
    return dataset


def import_stove(path: str | os.PathLike, split: str = "train") -> Dataset:
    """Read a STOVE pickle. Unpickling runs code from the file: only for files you trust."""
    warnings.warn(
        f"importing {path}: pickle files can run arbitrary code when loaded; only import files you trust",
        UserWarning,
        stacklevel=2,
    )
    with open(path, "rb") as f:
        data = pickle.load(f)  # noqa: S301 - explicit, opt-in, warned
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: not STOVE's layout (a {type(data).__name__}, not a dict)")
    return from_stove(data, split)


def _jsonable(value: Any) -> Any:
    arr = np.asarray(value)
    return arr.item() if arr.size == 1 else arr.tolist()


# ----------------------------------------------------------------------------- Minari
def export_minari(dataset: Dataset, dataset_id: str, **kwargs: Any):
    """Write ``dataset`` as a local Minari dataset (optional extra ``billiards-env[minari]``);
    see :func:`billiards_env.minari_export.export_minari` for the layout and arguments."""
    from .minari_export import export_minari as _export  # lazy: billiards_env works without minari

    return _export(dataset, dataset_id, **kwargs)
