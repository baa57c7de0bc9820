"""Checkpoints: safetensors weights + a JSON config, no pickle, written atomically.

A checkpoint ``NAME`` in a run directory is three files:

* ``NAME.safetensors``: the network weights;
* ``NAME.optim.safetensors``: optimizer moments and the torch RNG state (for ``--resume``);
* ``NAME.json``: the model config, training state and the SHA-256 of both
  tensor files. It is written last, so a checkpoint whose JSON matches its
  tensor files is complete; anything else is reported as corrupt.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..models.gnn import GNNConfig, InteractionNetwork

FORMAT = "gnn-agent-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint is missing, truncated, corrupt or inconsistent."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _replace_atomically(write, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_checkpoint(
    directory: str | os.PathLike,
    name: str,
    net: InteractionNetwork,
    optimizer: torch.optim.Optimizer | None = None,
    state: dict[str, Any] | None = None,
) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights = directory / f"{name}.safetensors"
    tensors = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    _replace_atomically(lambda p: save_file(tensors, str(p)), weights)
    files = {"weights": weights.name, "weights_sha256": _sha256(weights)}
    optim_meta = None
    if optimizer is not None:
        optim = directory / f"{name}.optim.safetensors"
        flat, optim_meta = _flatten_optimizer(optimizer)
        flat["torch_rng"] = torch.get_rng_state()
        _replace_atomically(lambda p: save_file(flat, str(p)), optim)
        files.update(optim=optim.name, optim_sha256=_sha256(optim))
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": net.config.to_dict(),
        "files": files,
        "optimizer": optim_meta,
        "state": state or {},
    }
    path = directory / f"{name}.json"
    _replace_atomically(lambda p: p.write_text(json.dumps(meta, indent=1)), path)
    return path


def _flatten_optimizer(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = optimizer.state_dict()
    flat: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, pstate in sd["state"].items():
        for key, value in pstate.items():
            if torch.is_tensor(value):
                flat[f"state.{pid}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[key] = value
    return flat, {"param_groups": sd["param_groups"], "scalars": scalars}


def read_meta(path: str | os.PathLike) -> tuple[Path, dict[str, Any]]:
    """Path of the JSON of a checkpoint (a .json file, or a run directory's last)."""
    path = Path(path)
    if path.is_dir():
        path = path / "last.json"
    if path.suffix != ".json":
        path = path.with_suffix(".json") if path.suffix == ".safetensors" else path
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: checkpoint config is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a gnn-agent checkpoint")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {meta.get('format_version')!r}, expected 1")
    return path, meta


def _load_tensors(directory: Path, name: str, sha: str) -> dict[str, torch.Tensor]:
    path = directory / name
    if not path.is_file():
        raise CheckpointError(f"{path}: missing file of the checkpoint")
    if _sha256(path) != sha:
        raise CheckpointError(f"{path}: does not match its checkpoint config (corrupt or from another save)")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable weights ({exc})") from None


def load_network(path: str | os.PathLike) -> tuple[InteractionNetwork, dict[str, Any]]:
    """Rebuild the network of a checkpoint; returns it (eval mode) and the JSON metadata."""
    json_path, meta = read_meta(path)
    try:
        config = GNNConfig.from_dict(meta["model"])
        net = InteractionNetwork(config)
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{json_path}: invalid model config ({exc})") from None
    files = meta.get("files", {})
    tensors = _load_tensors(json_path.parent, files.get("weights", ""), files.get("weights_sha256", ""))
    try:
        net.load_state_dict(tensors)
    except RuntimeError as exc:
        raise CheckpointError(f"{json_path}: weights do not fit the model config ({exc})") from None
    return net.eval(), meta


def load_optimizer(path: str | os.PathLike, optimizer: torch.optim.Optimizer) -> None:
    """Restore optimizer moments and the torch RNG state saved with a checkpoint."""
    json_path, meta = read_meta(path)
    files, om = meta.get("files", {}), meta.get("optimizer")
    if om is None or "optim" not in files:
        raise CheckpointError(f"{json_path}: saved without optimizer state; cannot resume from it")
    flat = _load_tensors(json_path.parent, files["optim"], files["optim_sha256"])
    state: dict[int, dict[str, Any]] = {}
    for key, value in flat.items():
        if key == "torch_rng":
            continue
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = value
    for pid, scalars in om["scalars"].items():
        state.setdefault(int(pid), {}).update(scalars)
    optimizer.load_state_dict({"state": state, "param_groups": om["param_groups"]})
    torch.set_rng_state(flat["torch_rng"])
