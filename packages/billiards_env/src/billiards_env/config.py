"""World configuration and the named presets.

A :class:`BilliardsConfig` fully describes the physics of a world; it holds no
RL-API options (observation type, render mode, episode length live on the env
adapters). Every constructor and CLI accepts either a preset name or a config.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

Mode = Literal["avoidance", "billiards", "gravity", "multi_billiards"]
ActionMode = Literal["discrete", "continuous", "none"]
ContactRule = Literal["stove", "elastic"]

#: the same choices as tuples, for validation and argument parsers
MODES: tuple[str, ...] = get_args(Mode)
ACTION_MODES: tuple[str, ...] = get_args(ActionMode)
CONTACT_RULES: tuple[str, ...] = get_args(ContactRule)

#: Largest magnitude accepted for any length, speed, mass or scale (far beyond any
#: useful world; keeps every product in the physics finite).
MAX_MAGNITUDE = 1e6
#: Smallest share of start configurations that must be free of overlap. Starts are
#: drawn STOVE's way (redraw every ball until no pair overlaps), so a reset draws
#: 1 / share configurations on average; at this share that is ~20,000 (milliseconds).
MIN_PLACEMENT_SHARE = 5e-5
_PLACEMENT_TRIALS = 1 << 18


class InvalidConfigError(ValueError):
    """A configuration value is out of its valid range or of the wrong kind."""


class UnknownConfigFieldError(InvalidConfigError, TypeError):
    """An argument names no config field. Also a ``TypeError``, as Python raises for
    an unexpected keyword argument (TorchRL's ``GymEnv`` relies on that)."""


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
    ``contact_rule``          controlled ego only: ``"stove"`` (STOVE's rule, the
                              paper's environment: a touching ball's normal velocity
                              is negated whatever its direction) or ``"elastic"``
                              (it is reflected only while it approaches the ego, so
                              no ball stays inside the ego); docs/design.md section 2
    ========================  =======================================================

    Every field and every combination is checked when the config is made (see
    :meth:`validate`); a world built from a valid config never produces NaN,
    overflow or a ball outside the box, and a reset takes milliseconds.
    """

    mode: Mode = "avoidance"
    n_balls: int = 3
    radius: float = 1.0
    size: float = 10.0
    mass: float = 1.0
    substeps: int = 50
    gravity: float = 0.0
    action_mode: ActionMode = "discrete"
    action_force: float = 0.6
    ego_action_bound: float = 2.0
    ego_accel_scale: float = 0.5
    ego_max_speed: float = 2.0
    ball_max_accel: float = 0.2
    ball_max_speed: float = 0.6
    max_speed: float = 10.0
    init_speed_norm: float = 0.5
    contact_rule: ContactRule = "stove"

    def __post_init__(self) -> None:
        self.validate()

    @property
    def controlled(self) -> bool:
        """Whether the ego is kinematic and controlled (discrete or continuous)."""
        return self.action_mode != "none"

    def validate(self) -> None:
        """Raise :class:`InvalidConfigError` naming the first bad field or combination."""
        for name, choices in (("mode", MODES), ("action_mode", ACTION_MODES), ("contact_rule", CONTACT_RULES)):
            if getattr(self, name) not in choices:
                raise InvalidConfigError(f"{name} must be one of {choices}, got {getattr(self, name)!r}")
        for name, high in (("n_balls", 16), ("substeps", 10_000)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise InvalidConfigError(f"{name} must be an int, got {value!r}")
            if not 1 <= value <= high:
                raise InvalidConfigError(f"{name} must be in [1, {high}], got {value}")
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
            if not _is_real(value) or not math.isfinite(value) or not 1 / MAX_MAGNITUDE <= value <= MAX_MAGNITUDE:
                raise InvalidConfigError(
                    f"{name} must be a finite number in [{1 / MAX_MAGNITUDE:g}, {MAX_MAGNITUDE:g}], got {value!r}"
                )
        for name in ("gravity", "init_speed_norm"):
            value = getattr(self, name)
            if not _is_real(value) or not math.isfinite(value) or not 0 <= value <= MAX_MAGNITUDE:
                raise InvalidConfigError(f"{name} must be a finite number in [0, {MAX_MAGNITUDE:g}], got {value!r}")
        self._validate_combinations()

    def _validate_combinations(self) -> None:
        if self.max_speed < max(self.ego_max_speed, self.action_force, self.ball_max_speed):
            raise InvalidConfigError("max_speed must be >= ego_max_speed, action_force and ball_max_speed")
        if self.init_speed_norm > self.max_speed:
            raise InvalidConfigError(
                f"init_speed_norm {self.init_speed_norm} exceeds max_speed {self.max_speed}: the start state "
                "would break the speed bound"
            )
        # Nothing may pass through a wall or another ball between two substeps.
        travel = self.max_speed / self.substeps
        if travel > self.radius:
            raise InvalidConfigError(
                f"max_speed / substeps = {travel:g} exceeds radius {self.radius}: a ball this fast would pass "
                f"through other balls; use max_speed <= {self.radius * self.substeps:g} or more substeps"
            )
        if self.gravity > 0:
            # The strongest pull of the softened law is G m^2 * 2 / (3 sqrt(3) r^2) per ball pair;
            # over one env step it must not change a speed by more than max_speed.
            pull = self.gravity * self.mass * (self.n_balls - 1) * 2 / (3 * math.sqrt(3) * self.radius**2)
            if pull > self.max_speed:
                raise InvalidConfigError(
                    f"gravity {self.gravity} is too strong for mass {self.mass} and radius {self.radius}: one "
                    f"step's pull could change a speed by {pull:g} > max_speed {self.max_speed}"
                )
        if self.radius > self.size / 4:
            raise InvalidConfigError(
                f"radius {self.radius} too large for box size {self.size}: ball centres start in "
                "the middle half of the box, so radius must be <= size/4"
            )
        share = placement_share(self.n_balls, self.radius / self.size)
        if share < MIN_PLACEMENT_SHARE:
            raise InvalidConfigError(
                f"{self.n_balls} balls of radius {self.radius} do not fit without overlap in the middle half of a "
                f"box of size {self.size} often enough to start from: a share of {share:.2g} of random "
                f"configurations is free of overlap, at least {MIN_PLACEMENT_SHARE:g} is needed; use fewer or "
                "smaller balls, or a larger box"
            )

    def replace(self, **changes: Any) -> BilliardsConfig:
        """A copy with some fields changed (validated)."""
        _check_fields(changes)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BilliardsConfig:
        _check_fields(data)
        return cls(**data)


def _check_fields(names: Any) -> None:
    unknown = set(names) - {f.name for f in dataclasses.fields(BilliardsConfig)}
    if unknown:
        raise UnknownConfigFieldError(
            f"unknown config field(s) {sorted(unknown)}; fields are {[f.name for f in dataclasses.fields(BilliardsConfig)]}"
        )


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def draw_placements(rng: np.random.Generator, n: int, radius: float, size: float, count: int) -> np.ndarray:
    """``count`` independent start configurations (count, n, 2) of ball centres,
    uniform in the middle half of the box; those where some pair overlaps are NaN.

    STOVE's start rule (its ``init_x``) draws the whole configuration again whenever
    any pair overlaps, so its start state is the first configuration here that is not
    NaN."""
    lo, hi = size / 4, 3 * size / 4
    pos = rng.uniform(lo, hi, size=(count, n, 2))
    ok = np.ones(count, dtype=bool)
    min_d2 = (2 * radius) ** 2
    for k in range(1, n):  # ball k against the balls before it, on the configurations still valid
        idx = np.flatnonzero(ok)
        d2 = ((pos[idx, :k] - pos[idx, k : k + 1]) ** 2).sum(axis=-1)
        ok[idx[(d2 < min_d2).any(axis=1)]] = False
    pos[~ok] = np.nan
    return pos


@functools.lru_cache(maxsize=256)
def placement_share(n: int, relative_radius: float) -> float:
    """Share of random start configurations with no overlapping pair: a fixed-seed
    estimate from up to 2**18 draws (it stops at 1,000 free ones), 0 where a packing
    bound rules placement out."""
    # a hexagonal packing bounds how many discs fit in the middle half (side 1/2)
    per_row = int(0.5 // (2 * relative_radius)) + 1
    rows = int(0.5 // (math.sqrt(3) * relative_radius)) + 1
    if n > per_row * rows:
        return 0.0
    if n == 1:
        return 1.0
    rng = np.random.default_rng(0)
    hits = draws = 0
    while draws < _PLACEMENT_TRIALS and hits < 1000:
        hits += int(np.isfinite(draw_placements(rng, n, relative_radius, 1.0, 8192)[:, 0, 0]).sum())
        draws += 8192
    return hits / draws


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
