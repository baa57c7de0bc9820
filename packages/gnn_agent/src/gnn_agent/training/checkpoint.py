"""Checkpoints: safetensors weights + a JSON config, no pickle, one atomic unit.

A checkpoint ``NAME`` in a directory is ``NAME.json`` and the tensor files it
names, which are named by their content's hash and never overwritten:

* ``NAME-HASH.safetensors``: the network weights;
* ``NAME-HASH.optim.safetensors``: optimizer moments and the torch RNG state
  (for ``--resume``; absent in exported models);
* ``NAME.json``: format and version, the model config, the file names and their
  SHA-256, the optimizer's scalars, and the training state.

The tensor files are written first and the JSON replaces the old one in one
rename, so an interruption at any point leaves the old checkpoint or the new
one, both complete (docs/design.md section 7). Every field of the JSON is
checked on loading; a problem is a :class:`CheckpointError` naming it.
Format 2 is the single architecture of :mod:`gnn_agent.models.gnn`; older
formats are refused.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_bytes
from safetensors.torch import save as save_bytes

from ..models.gnn import GNNConfig, InteractionNetwork
from ..storage import check_name, remove_stale_blobs, sha256_bytes, write_blob, write_json

FORMAT = "gnn-agent-checkpoint"
FORMAT_VERSION = 2
_SHA = re.compile(r"[0-9a-f]{64}")


class CheckpointError(ValueError):
    """A checkpoint is missing, truncated, corrupt, inconsistent or of another format."""


def save_checkpoint(
    directory: str | os.PathLike,
    name: str,
    net: InteractionNetwork,
    optimizer: torch.optim.Optimizer | None = None,
    state: dict[str, Any] | None = None,
) -> Path:
    """Write checkpoint ``name`` into ``directory`` (see the module docstring); -> its JSON path."""
    check_name(name, "checkpoint name")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    weights, weights_sha = write_blob(directory, name, ".safetensors", save_bytes(tensors))
    files = {"weights": weights, "weights_sha256": weights_sha}
    optim_meta = None
    if optimizer is not None:
        flat, optim_meta = _flatten_optimizer(optimizer)
        flat["torch_rng"] = torch.get_rng_state()
        optim, optim_sha = write_blob(directory, name, ".optim.safetensors", save_bytes(flat))
        files.update(optim=optim, optim_sha256=optim_sha)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": net.config.to_dict(),
        "files": files,
        "optimizer": optim_meta,
        "state": state or {},
    }
    path = write_json(directory / f"{name}.json", meta)
    remove_stale_blobs(directory, name, {files["weights"], files.get("optim", "")})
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
    """The JSON of a checkpoint (a .json file, its .safetensors, or a run directory's last), checked."""
    path = Path(path)
    if path.is_dir():
        path = path / "last.json"
    if path.suffix == ".safetensors":
        path = path.with_suffix(".json")
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: checkpoint config is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a gnn-agent checkpoint")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format {version!r}; this gnn-agent reads format {FORMAT_VERSION} only (format 1 "
            "came before the network had a single architecture): retrain the model with this version")
    _check_fields(path, meta)
    return path, meta


def _check_fields(path: Path, meta: dict[str, Any]) -> None:
    files = meta.get("files")
    if not isinstance(files, dict):
        raise CheckpointError(f"{path}: 'files' must be an object, got {files!r}")
    for key in ("weights", "optim"):
        if key not in files and key == "optim":
            continue
        name, sha = files.get(key), files.get(f"{key}_sha256")
        if not isinstance(name, str) or Path(name).name != name or name.startswith(".") or \
                not name.endswith(".safetensors"):
            raise CheckpointError(f"{path}: files.{key} must be a .safetensors file name beside the JSON, got {name!r}")
        if not isinstance(sha, str) or not _SHA.fullmatch(sha):
            raise CheckpointError(f"{path}: files.{key}_sha256 must be 64 hex digits, got {sha!r}")
    optim = meta.get("optimizer")
    if ("optim" in files) != (optim is not None):
        raise CheckpointError(f"{path}: 'optimizer' and files.optim go together")
    if optim is not None and not (isinstance(optim, dict) and isinstance(optim.get("param_groups"), list)
                                  and isinstance(optim.get("scalars"), dict)):
        raise CheckpointError(f"{path}: 'optimizer' must hold param_groups (a list) and scalars (an object)")
    if not isinstance(meta.get("state"), dict):
        raise CheckpointError(f"{path}: 'state' must be an object, got {meta.get('state')!r}")


def _load_tensors(directory: Path, name: str, sha: str) -> dict[str, torch.Tensor]:
    path = directory / name
    if not path.is_file():
        raise CheckpointError(f"{path}: missing file of the checkpoint")
    data = path.read_bytes()
    if sha256_bytes(data) != sha:
        raise CheckpointError(f"{path}: does not match its checkpoint config (corrupt or from another save)")
    try:
        return load_bytes(data)
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable weights ({exc})") from None


def load_network(path: str | os.PathLike) -> tuple[InteractionNetwork, dict[str, Any]]:
    """Rebuild the network of a checkpoint; returns it (eval mode) and the JSON metadata."""
    json_path, meta = read_meta(path)
    try:
        net = InteractionNetwork(GNNConfig.from_dict(meta.get("model")))
    except (TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{json_path}: invalid model config ({exc})") from None
    files = meta["files"]
    tensors = _load_tensors(json_path.parent, files["weights"], files["weights_sha256"])
    try:
        net.load_state_dict(tensors)
    except RuntimeError as exc:
        raise CheckpointError(f"{json_path}: weights do not fit the model config ({exc})") from None
    return net.eval(), meta


def load_first(paths: Sequence[str | os.PathLike]) -> tuple[InteractionNetwork, dict[str, Any], Path]:
    """The first of ``paths`` that loads, with a warning for each one passed over (the fallback
    to the last good checkpoint); -> network, metadata, its path. Raises the first path's error
    if none loads."""
    errors: list[CheckpointError] = []
    for path in paths:
        try:
            net, meta = load_network(path)
        except CheckpointError as exc:
            errors.append(exc)
            continue
        for exc in errors:
            warnings.warn(f"{exc}; using {path} instead", stacklevel=2)
        return net, meta, Path(path)
    raise errors[0] if errors else CheckpointError("no checkpoint to load")


def load_run(path: str | os.PathLike) -> tuple[InteractionNetwork, dict[str, Any], Path]:
    """A checkpoint ``.json``, or a run directory's best checkpoint (its last one if the best is
    missing or unusable); -> network, metadata, the path it came from."""
    path = Path(path)
    if not path.is_dir():
        return load_first([path])
    return load_first([p for p in (path / "best.json", path / "last.json") if p.is_file()] or [path / "last.json"])


def load_optimizer(path: str | os.PathLike, optimizer: torch.optim.Optimizer) -> None:
    """Restore optimizer moments and the torch RNG state saved with a checkpoint."""
    json_path, meta = read_meta(path)
    files, om = meta["files"], meta["optimizer"]
    if om is None:
        raise CheckpointError(f"{json_path}: saved without optimizer state; cannot resume from it")
    flat = _load_tensors(json_path.parent, files["optim"], files["optim_sha256"])
    state: dict[int, dict[str, Any]] = {}
    try:
        for key, value in flat.items():
            if key == "torch_rng":
                continue
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = value
        for pid, scalars in om["scalars"].items():
            state.setdefault(int(pid), {}).update(scalars)
        optimizer.load_state_dict({"state": state, "param_groups": om["param_groups"]})
        torch.set_rng_state(flat["torch_rng"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{json_path}: optimizer state does not fit ({exc})") from None


__all__ = ["FORMAT_VERSION", "CheckpointError", "load_first", "load_network", "load_optimizer", "read_meta",
           "save_checkpoint"]
