"""Optional dependencies (the package's extras), checked up front with a one-line install hint."""

from __future__ import annotations

import importlib

#: extra -> (module it provides, what needs it)
EXTRAS = {
    "ppo": ("stable_baselines3", "the PPO baseline (`gnn-agent ppo`, `compare`, `evaluate --policy ppo`)"),
    "driving": ("highway_env", "the driving scenes (`gnn_agent.driving`, `python -m gnn_agent.driving`)"),
}


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message says how to install it."""


def require(extra: str) -> None:
    """Raise :class:`MissingExtraError` unless the modules of ``extra`` import."""
    module, needed_by = EXTRAS[extra]
    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtraError(
            f"{needed_by} needs {module}, which is not installed: pip install \"gnn-agent[{extra}]\""
        ) from exc
