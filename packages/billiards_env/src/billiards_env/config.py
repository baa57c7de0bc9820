"""World configuration and the named presets.

A :class:`BilliardsConfig` fully describes the physics of a world; it holds no
RL-API options (observation type, render mode, episode length live on the env
adapters). Every constructor and CLI accepts either a preset name or a config.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

Mode = Literal["avoidance", "billiards", "gravity", "multi_billiards"]
ActionMode = Literal["discrete", "continuous", "none"]

MODES: tuple[str, ...] = ("avoidance", "billiards", "gravity", "multi_billiards")
ACTION_MODES: tuple[str, ...] = ("discrete", "continuous", "none")


class InvalidConfigError(ValueError):
    """A configuration value is out of its valid range or of the wrong kind."""


@dataclass(frozen=True)
class BilliardsConfig:
    """Physics of one billiards world (units: box units and env steps).

    ========================  =======================================================
    field                     meaning
    ========================  =======================================================
    ``mode``                  STOVE mode name (informational, kept in dataset metadata)
    ``n_balls``               number of balls; ball 0 is the red ego ball
    ``radius``                ball radius
    ``size``                  side of the square box
    ``mass``                  mass of every dynamic ball (irrelevant under STOVE's
                              ego rule: equal masses exchange velocities)
    ``substeps``              pymunk steps per env step (one env step = 1 time unit)
    ``gravity``               mutual attraction constant G (0: none)
    ``action_mode``           ego control: ``"discrete"`` (9 velocity-setting
                              actions), ``"continuous"`` (2-D acceleration) or
                              ``"none"`` (the ego is an ordinary ball)
    ``action_force``          ego speed set by a discrete action (STOVE: 0.6)
    ``ego_action_bound``      continuous ego action box is [-bound, bound]^2
    ``ego_accel_scale``       continuous: velocity change per step = scale * action
    ``ego_max_speed``         continuous: cap on the ego's speed
    ``ball_max_accel``        non-controlled balls: velocity change per step for a
                              unit action component (actions live in [-1, 1]^2)
    ``ball_max_speed``        speed cap applied to a ball while its action is nonzero
    ``max_speed``             hard speed limit of every ball (the observation bound)
    ``init_speed_norm``       norm of all initial velocities together (STOVE: 0.5)
    ========================  =======================================================
    """

    mode: str = "avoidance"
    n_balls: int = 3
    radius: float = 1.0
    size: float = 10.0
    mass: float = 1.0
    substeps: int = 50
    gravity: float = 0.0
    action_mode: str = "discrete"
    action_force: float = 0.6
    ego_action_bound: float = 2.0
    ego_accel_scale: float = 0.5
    ego_max_speed: float = 2.0
    ball_max_accel: float = 0.2
    ball_max_speed: float = 0.6
    max_speed: float = 10.0
    init_speed_norm: float = 0.5

    def __post_init__(self) -> None:
        self.validate()

    @property
    def controlled(self) -> bool:
        """Whether the ego is kinematic and controlled (discrete or continuous)."""
        return self.action_mode != "none"

    def validate(self) -> None:
        """Raise :class:`InvalidConfigError` naming the first bad field."""
        if self.mode not in MODES:
            raise InvalidConfigError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.action_mode not in ACTION_MODES:
            raise InvalidConfigError(
                f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}"
            )
        if isinstance(self.n_balls, bool) or not isinstance(self.n_balls, int):
            raise InvalidConfigError(f"n_balls must be an int, got {self.n_balls!r}")
        if not 1 <= self.n_balls <= 16:
            raise InvalidConfigError(f"n_balls must be in [1, 16], got {self.n_balls}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int):
            raise InvalidConfigError(f"substeps must be an int, got {self.substeps!r}")
        if not 1 <= self.substeps <= 10_000:
            raise InvalidConfigError(f"substeps must be in [1, 10000], got {self.substeps}")
        for name in (
            "radius",
            "size",
            "mass",
            "action_force",
            "ego_action_bound",
            "ego_accel_scale",
            "ego_max_speed",
            "ball_max_accel",
            "ball_max_speed",
            "max_speed",
        ):
            value = getattr(self, name)
            if not _is_real(value) or not math.isfinite(value) or value <= 0:
                raise InvalidConfigError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("gravity", "init_speed_norm"):
            value = getattr(self, name)
            if not _is_real(value) or not math.isfinite(value) or value < 0:
                raise InvalidConfigError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.radius > self.size / 4:
            raise InvalidConfigError(
                f"radius {self.radius} too large for box size {self.size}: ball centres start in "
                "the middle half of the box, so radius must be <= size/4"
            )
        # Initial centres are drawn without overlap in the middle half of the box.
        # A hexagonal packing bounds how many non-overlapping balls fit there.
        span = self.size / 2
        per_row = int(span // (2 * self.radius)) + 1
        rows = int(span // (math.sqrt(3) * self.radius)) + 1
        if self.n_balls > per_row * rows:
            raise InvalidConfigError(
                f"{self.n_balls} balls of radius {self.radius} do not fit without overlap "
                f"in the middle half of a box of size {self.size}"
            )
        if self.max_speed < max(self.ego_max_speed, self.action_force, self.ball_max_speed):
            raise InvalidConfigError("max_speed must be >= ego_max_speed, action_force and ball_max_speed")

    def replace(self, **changes: Any) -> BilliardsConfig:
        """A copy with some fields changed (validated)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise InvalidConfigError(f"unknown config field(s): {sorted(unknown)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BilliardsConfig:
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise InvalidConfigError(f"unknown config field(s): {sorted(unknown)}")
        return cls(**data)


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


PRESETS: dict[str, BilliardsConfig] = {
    "avoid-continuous": BilliardsConfig(mode="avoidance", action_mode="continuous"),
    "avoid-discrete": BilliardsConfig(mode="avoidance", action_mode="discrete"),
    "billiards": BilliardsConfig(mode="billiards", radius=1.2, action_mode="none"),
    "gravity": BilliardsConfig(mode="gravity", radius=2.0, size=30.0, gravity=0.5, action_mode="none"),
    "multi-billiards": BilliardsConfig(mode="multi_billiards", n_balls=6, action_mode="none"),
    "avoid-crowded": BilliardsConfig(mode="avoidance", n_balls=6, action_mode="continuous"),
}


def get_config(preset: str | BilliardsConfig | None = None, **overrides: Any) -> BilliardsConfig:
    """Resolve a preset name (or config) plus field overrides into a validated config."""
    if preset is None:
        base = PRESETS["avoid-continuous"]
    elif isinstance(preset, BilliardsConfig):
        base = preset
    elif isinstance(preset, str):
        if preset not in PRESETS:
            raise InvalidConfigError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
        base = PRESETS[preset]
    else:
        raise InvalidConfigError(f"preset must be a name or a BilliardsConfig, got {type(preset).__name__}")
    return base.replace(**overrides) if overrides else base
