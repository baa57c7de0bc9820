"""The pymunk billiards world. The only module that talks to pymunk; it knows
nothing of Gymnasium or PettingZoo.

Semantics (see docs/design.md section 2):

* Balls are elastic (elasticity 1), frictionless, undamped discs in a square
  box ``[0, size]^2`` with thick static walls (no tunnelling).
* One env step is one time unit, integrated with ``substeps`` pymunk steps.
* A controlled ego (ball 0) is a kinematic body following STOVE's contact
  rule: the ego touches ball j in a substep when their positions one substep
  ahead overlap (STOVE's look-ahead test); the ball's velocity component along
  the line of centres is then negated, as off a static wall, and the ego stops
  for the rest of the env step. The ego transfers no momentum and never pushes
  a ball. pymunk's own ego-ball response is switched off; ball-ball and
  ball-wall contacts are pymunk's elastic ones. The ego bounces off the walls
  (reflection is applied within one substep of the wall). This rule reproduces
  STOVE's reward statistics; pymunk's physical response alone (a ball moving
  away from the ego is left alone) gives the Monte-Carlo policy about -13.3
  per 100 steps instead of STOVE's -16.6 .. -20.4.
* Discrete ego action ``k`` in ``0..8`` SETS the ego velocity to
  ``action_force * DISCRETE_DIRECTIONS[k]``. Continuous ego action ``a`` in
  ``[-b, b]^2`` changes its velocity by ``ego_accel_scale * a`` at the start of
  the step; the speed is then capped at ``ego_max_speed``.
* Every other ball (and the ego when ``action_mode="none"``) takes an action
  in ``[-1, 1]^2``: its velocity changes by ``ball_max_accel * a`` at the start
  of the step, and while the action is nonzero its speed is capped at
  ``ball_max_speed``. A zero action is free billiard motion.
* Every ball's speed is limited to ``max_speed`` at the end of each step (a
  bound that ordinary dynamics never reach; it makes the observation bounds
  true).

Out-of-range finite actions are clipped to their box; wrong shapes, wrong
dtypes, NaN and inf raise :class:`InvalidActionError` before anything changes.

The dynamics are a pure function of the state ``(n, 4)`` rows ``[x, y, vx, vy]``
and the actions: :meth:`World.step` starts from a canonical pymunk state each
step (see :meth:`World.set_state`), so a world set to a recorded state and
stepped with the recorded actions reproduces the recording bit for bit.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
import pymunk

from .config import BilliardsConfig, draw_placements

_A = 1.0 / math.sqrt(2.0)
#: Unit directions of STOVE's nine discrete actions (index = action).
DISCRETE_DIRECTIONS = np.array(
    [
        [0.0, 0.0],  # 0 stay
        [1.0, 0.0],  # 1 +x
        [0.0, 1.0],  # 2 +y
        [_A, _A],  # 3 (+a, +a)
        [-1.0, 0.0],  # 4 -x
        [0.0, -1.0],  # 5 -y
        [-_A, -_A],  # 6 (-a, -a)
        [-_A, _A],  # 7 (-a, +a)
        [_A, -_A],  # 8 (+a, -a)
    ]
)
N_DISCRETE_ACTIONS = len(DISCRETE_DIRECTIONS)


class InvalidActionError(ValueError):
    """An action has the wrong shape or dtype, or holds NaN or inf."""


class InvalidStateError(ValueError):
    """A state array has the wrong shape, is not finite, or lies outside the box."""


def check_discrete_action(action: object, who: str = "ego") -> int:
    """Validate a discrete action (int, numpy integer, or integer array of one element)."""
    arr = np.asarray(action)
    if arr.dtype.kind not in "iu":
        raise InvalidActionError(
            f"{who}: discrete action must be an integer in [0, {N_DISCRETE_ACTIONS}), "
            f"got {action!r} of dtype {arr.dtype}"
        )
    if arr.size != 1:
        raise InvalidActionError(f"{who}: discrete action must be a single integer, got shape {arr.shape}")
    value = int(arr.reshape(()))
    if not 0 <= value < N_DISCRETE_ACTIONS:
        raise InvalidActionError(f"{who}: discrete action {value} out of range [0, {N_DISCRETE_ACTIONS})")
    return value


def check_vector_action(action: object, bound: float, who: str) -> np.ndarray:
    """Validate a 2-D real action; return it as float64, clipped to [-bound, bound]."""
    if type(action) is np.ndarray and action.shape == (2,) and action.dtype.kind == "f":
        # fast path for the common case (what agents and action_space.sample() return)
        x, y = action.tolist()
        if math.isfinite(x) and math.isfinite(y):
            return np.array([min(max(x, -bound), bound), min(max(y, -bound), bound)])
    try:
        arr = np.asarray(action)
    except (TypeError, ValueError) as exc:  # ragged lists and the like
        raise InvalidActionError(f"{who}: action is not an array of 2 numbers: {exc}") from None
    if arr.dtype.kind not in "iuf":
        raise InvalidActionError(f"{who}: action must be real numbers, got dtype {arr.dtype}")
    if arr.shape != (2,):
        raise InvalidActionError(f"{who}: action must have shape (2,), got {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise InvalidActionError(f"{who}: action must be finite, got {arr.tolist()} (NaN or inf)")
    return np.clip(arr, -bound, bound)


class World:
    """A pymunk world of ``config.n_balls`` balls; cheap to set to any state."""

    #: Ball i's pymunk collision type is BALL_COLLISION_TYPE + i (the ego is ball 0).
    BALL_COLLISION_TYPE = 1

    def __init__(self, config: BilliardsConfig) -> None:
        self.config = config
        self.n = config.n_balls
        self.radius = float(config.radius)
        self.size = float(config.size)
        self.dt = 1.0 / config.substeps
        self._lo = self.radius
        self._hi = self.size - self.radius
        self._touched: set[int] = set()

        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 1.0
        self.space = space
        self._walls = self._make_walls()
        space.add(*self._walls)

        self.bodies: list[pymunk.Body] = []
        self.shapes: list[pymunk.Circle] = []
        for i in range(self.n):
            if i == 0 and config.controlled:
                # The ego's shape only triggers the contact callback, which checks the
                # exact look-ahead contact itself; step() widens it by the most the ego
                # and a ball can close in on each other in one substep.
                body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            else:
                body = pymunk.Body(config.mass, math.inf)
            shape = pymunk.Circle(body, self.radius)
            shape.elasticity = 1.0
            shape.friction = 0.0
            shape.collision_type = self.BALL_COLLISION_TYPE + i
            self.bodies.append(body)
            self.shapes.append(shape)
        self._ego = self.bodies[0]
        self._contact2 = (2 * self.radius) ** 2
        self._stove_rule = config.contact_rule == "stove"
        # bound methods (not closures) so that a World pickles
        handler = self._ego_contact if config.controlled else self._count_contact
        for j in range(1, self.n):
            space.on_collision(self.BALL_COLLISION_TYPE, self.BALL_COLLISION_TYPE + j, pre_solve=functools.partial(handler, j))
        self._state = np.zeros((self.n, 4))
        # A valid placeholder until the first reset.
        self.set_state(self.sample_initial_state(np.random.default_rng(0)))

    # ------------------------------------------------------------------ build
    def _make_walls(self) -> list[pymunk.Segment]:
        s, w = self.size, self.size  # wall thickness: one box side, nothing tunnels through
        body = self.space.static_body
        walls = [
            pymunk.Segment(body, (-s, -w), (2 * s, -w), w),
            pymunk.Segment(body, (-s, s + w), (2 * s, s + w), w),
            pymunk.Segment(body, (-w, -s), (-w, 2 * s), w),
            pymunk.Segment(body, (s + w, -s), (s + w, 2 * s), w),
        ]
        for wall in walls:
            wall.elasticity = 1.0
            wall.friction = 0.0
        return walls

    def _count_contact(self, j: int, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        self._touched.add(j)

    def _ego_contact(self, j: int, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        arbiter.process_collision = False  # pymunk's own ego-ball response is switched off
        self._contact(j)

    def _contact(self, j: int) -> None:
        # The ego's contact rule: the ego touches ball j when their positions one
        # substep ahead overlap; the ego then stops for the rest of the step, and the
        # ball's velocity component along the line of centres is negated, as off a
        # static wall: always under "stove" (STOVE's rule), only while the ball
        # approaches the ego under "elastic".
        ego, ball, dt = self._ego, self.bodies[j], self.dt
        (ex, ey), (evx, evy) = ego.position, ego.velocity
        (bx, by), (bvx, bvy) = ball.position, ball.velocity
        wx, wy = bx - ex, by - ey
        px, py = wx + (bvx - evx) * dt, wy + (bvy - evy) * dt
        if px * px + py * py >= self._contact2:
            return
        self._touched.add(j)
        norm = math.hypot(wx, wy)
        if norm > 0.0:
            wx, wy = wx / norm, wy / norm
            vn = bvx * wx + bvy * wy
            if self._stove_rule or vn < 0.0:
                ball.velocity = (bvx - 2.0 * vn * wx, bvy - 2.0 * vn * wy)
        ego.velocity = (0.0, 0.0)

    def _look_ahead(self) -> None:
        """Apply the contact rule before a substep whose velocities pymunk has not
        checked (the first of a step, and the one after the ego's wall bounce): pymunk
        tests contacts only after moving the bodies, so without this the ego would
        move one substep into a ball. Only under "elastic"; "stove" keeps STOVE's
        behaviour, where that first substep can end inside a ball."""
        if not self._stove_rule:
            for j in range(1, self.n):
                self._contact(j)

    # ------------------------------------------------------------------ state
    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """STOVE's start distribution: every centre uniform in the middle half of the
        box, the whole configuration drawn again until no pair overlaps (STOVE's
        ``init_x``); velocities normal, rescaled so that the norm of all velocities
        together is ``init_speed_norm``. Configurations are drawn in batches and the
        first free one is kept, which is the same distribution as one at a time."""
        batch = 64 if self.n <= 3 else 4096
        for _ in range(1024):
            pos = draw_placements(rng, self.n, self.radius, self.size, batch)
            free = np.flatnonzero(np.isfinite(pos[:, 0, 0]))
            if free.size:
                pos = pos[free[0]]
                break
        else:  # pragma: no cover - config validation guarantees a free share of >= 5e-5
            raise RuntimeError("could not place balls without overlap")
        vel = rng.normal(size=(self.n, 2))
        norm = np.linalg.norm(vel)
        vel = vel * (self.config.init_speed_norm / norm) if norm > 0 else vel * 0.0
        return np.concatenate([pos, vel], axis=1)

    def get_state(self) -> np.ndarray:
        """Copy of the state, float64 (n, 4), rows [x, y, vx, vy], ego first."""
        return self._state.copy()

    def check_state(self, state: object) -> np.ndarray:
        """A state the world can be set to: shape (n, 4), finite, centres in the box,
        speeds <= ``max_speed``. States the world reaches by stepping always pass;
        returns it as float64."""
        arr = np.asarray(state)
        if arr.dtype.kind not in "iuf":
            raise InvalidStateError(f"state must be real numbers, got dtype {arr.dtype}")
        if arr.shape != (self.n, 4):
            raise InvalidStateError(f"state must have shape ({self.n}, 4), got {arr.shape}")
        arr = arr.astype(np.float64)
        if not np.isfinite(arr).all():
            raise InvalidStateError("state must be finite (it holds NaN or inf)")
        if (arr[:, :2] < 0).any() or (arr[:, :2] > self.size).any():
            raise InvalidStateError(f"ball centres must lie inside the box [0, {self.size}]^2")
        speed = np.hypot(arr[:, 2], arr[:, 3])
        limit = self.config.max_speed
        if (speed > limit * (1 + 1e-6)).any():  # float32 observations of a capped speed may round up
            i = int(speed.argmax())
            raise InvalidStateError(f"ball {i} has speed {speed[i]:g}; speeds must be <= max_speed = {limit:g}")
        return arr

    def check_start_state(self, state: object) -> np.ndarray:
        """A state an episode may start from: as :meth:`check_state`, and every ball
        wholly inside the box (centres in [radius, size - radius]) with no two balls
        overlapping (centres at least 2 radius apart)."""
        arr = self.check_state(state)
        r, s = self.radius, self.size
        outside = (arr[:, :2] < r) | (arr[:, :2] > s - r)
        if outside.any():
            i = int(np.flatnonzero(outside.any(axis=1))[0])
            raise InvalidStateError(
                f"ball {i} at {arr[i, :2].tolist()} reaches into the wall: centres must lie in "
                f"[{r:g}, {s - r:g}] (radius {r:g}, box size {s:g})"
            )
        if self.n > 1:
            d = np.linalg.norm(arr[:, None, :2] - arr[None, :, :2], axis=-1)
            d[np.diag_indices(self.n)] = np.inf
            if d.min() < 2 * r * (1 - 1e-9):
                i, j = np.unravel_index(int(d.argmin()), d.shape)
                raise InvalidStateError(
                    f"balls {i} and {j} overlap (centres {d[i, j]:.6g} apart): centres must be at least "
                    f"2 * radius = {2 * r:g} apart"
                )
        return arr

    def set_state(self, state: object) -> None:
        """Set every ball's position and velocity (microseconds, no Space copy).

        Contact caches are dropped, so the world behaves exactly as one that
        reached this state by stepping. Raises :class:`InvalidStateError`
        before changing anything.
        """
        self._load(self.check_state(state))

    def _load(self, arr: np.ndarray) -> None:
        space = self.space
        # Re-adding the ball shapes drops pymunk's cached arbiters (warm-start
        # impulses) and rebuilds the broad-phase tree in a fixed order, so the
        # next step depends on the state alone, not on the world's history.
        if self.shapes[0].space is not None:
            space.remove(*self.shapes)
        else:
            space.add(*self.bodies)
        for body, (x, y, vx, vy) in zip(self.bodies, arr.tolist()):
            body.position = (x, y)
            body.velocity = (vx, vy)
        space.add(*self.shapes)
        self._state = arr

    # ------------------------------------------------------------------ step
    def check_actions(self, ego_action: object, ball_actions: object | None) -> tuple[object, np.ndarray | None]:
        """Validate both actions; return (ego action, (n-1, 2) ball actions or None)."""
        cfg = self.config
        if cfg.action_mode == "discrete":
            ego = check_discrete_action(ego_action)
        elif cfg.action_mode == "continuous":
            ego = check_vector_action(ego_action, cfg.ego_action_bound, "ego")
        else:
            ego = check_vector_action(ego_action, 1.0, "ego")
        if ball_actions is None or self.n == 1:
            return ego, None
        if isinstance(ball_actions, np.ndarray) and ball_actions.shape == (self.n - 1, 2):
            arr = ball_actions
            if arr.dtype.kind not in "iuf":
                raise InvalidActionError(f"ball actions must be real numbers, got dtype {arr.dtype}")
            arr = arr.astype(np.float64)
            if not np.isfinite(arr).all():
                raise InvalidActionError("ball actions must be finite (NaN or inf found)")
            return ego, np.clip(arr, -1.0, 1.0)
        if not isinstance(ball_actions, Sequence | np.ndarray) or len(ball_actions) != self.n - 1:
            raise InvalidActionError(f"ball actions must be {self.n - 1} actions of shape (2,)")
        rows = [check_vector_action(a, 1.0, f"ball_{i + 1}") for i, a in enumerate(ball_actions)]
        return ego, np.stack(rows)

    def step(self, ego_action: object, ball_actions: object | None = None) -> int:
        """Advance one env step; return how many balls the ego touched.

        ``ball_actions``: None (all free), or ``n - 1`` actions in ``[-1, 1]^2``.
        Raises :class:`InvalidActionError` before changing anything.
        """
        ego_action, accels = self.check_actions(ego_action, ball_actions)
        cfg = self.config
        state = self._state.copy()
        vel = state[:, 2:]
        if cfg.action_mode == "discrete":
            vel[0] = cfg.action_force * DISCRETE_DIRECTIONS[ego_action]
        elif cfg.action_mode == "continuous":
            vel[0] += cfg.ego_accel_scale * ego_action
            _cap(vel, 0, cfg.ego_max_speed)
        else:
            _actuate(vel, 0, ego_action, cfg)
        if accels is not None:
            for i in range(1, self.n):
                _actuate(vel, i, accels[i - 1], cfg)
        if cfg.controlled:
            # Bound on the closing speed: the ego's speed plus the norm of all other
            # velocities (collisions among balls and walls conserve that norm).
            closing = math.hypot(vel[0, 0], vel[0, 1]) + math.sqrt(float((vel[1:] ** 2).sum()))
            self.shapes[0].unsafe_set_radius(self.radius + 1.01 * closing * self.dt + 1e-9)
        self._load(state)
        self._touched.clear()
        if cfg.controlled:
            self._look_ahead()
        self._integrate()
        self._state = self._read_state()
        return len(self._touched)

    @property
    def touched(self) -> frozenset[int]:
        """Indices of the balls the ego touched during the last step."""
        return frozenset(self._touched)

    def _integrate(self) -> None:
        step = self.space.step
        dt = self.dt
        n_sub = self.config.substeps
        if self.config.gravity > 0:
            for _ in range(n_sub):
                self._apply_gravity()
                step(dt)
            return
        if not self.config.controlled:
            for _ in range(n_sub):
                step(dt)
            return
        done = 0
        while done < n_sub:
            k = min(self._safe_substeps(), n_sub - done)
            for _ in range(k):
                step(dt)
            done += k
            if done < n_sub:
                self._reflect_ego()
                self._look_ahead()
                step(dt)
                done += 1

    def _safe_substeps(self) -> int:
        """Substeps the kinematic ego can take at its velocity before leaving its range."""
        (x, y), (vx, vy) = self._ego.position, self._ego.velocity
        k = math.inf
        for p, v in ((x, vx), (y, vy)):
            if v > 0:
                k = min(k, (self._hi - p) / (v * self.dt))
            elif v < 0:
                k = min(k, (p - self._lo) / (-v * self.dt))
        if k == math.inf:
            return self.config.substeps
        return max(int(k), 0)

    def _reflect_ego(self) -> None:
        (x, y), (vx, vy) = self._ego.position, self._ego.velocity
        dt = self.dt
        if (vx > 0 and x + vx * dt > self._hi) or (vx < 0 and x + vx * dt < self._lo):
            vx = -vx
        if (vy > 0 and y + vy * dt > self._hi) or (vy < 0 and y + vy * dt < self._lo):
            vy = -vy
        self._ego.velocity = (vx, vy)

    def _apply_gravity(self) -> None:
        g = self.config.gravity
        soft2 = self.radius**2
        pos = [b.position for b in self.bodies]
        forces = [[0.0, 0.0] for _ in range(self.n)]
        for i in range(self.n):
            for j in range(i + 1, self.n):
                dx = pos[j][0] - pos[i][0]
                dy = pos[j][1] - pos[i][1]
                mi, mj = self.bodies[i].mass, self.bodies[j].mass
                f = g * mi * mj / (dx * dx + dy * dy + soft2) ** 1.5
                forces[i][0] += f * dx
                forces[i][1] += f * dy
                forces[j][0] -= f * dx
                forces[j][1] -= f * dy
        for body, (fx, fy) in zip(self.bodies, forces):
            if body.body_type == pymunk.Body.DYNAMIC:
                body.force = (fx, fy)

    def _read_state(self) -> np.ndarray:
        flat: list[float] = []
        limit2 = self.config.max_speed**2
        too_fast = False
        for b in self.bodies:
            (x, y), (vx, vy) = b.position, b.velocity
            flat += (x, y, vx, vy)
            too_fast = too_fast or vx * vx + vy * vy > limit2
        state = np.array(flat).reshape(self.n, 4)
        if too_fast:
            for i in range(self.n):
                _cap(state[:, 2:], i, self.config.max_speed)
                self.bodies[i].velocity = tuple(state[i, 2:].tolist())
        return state

    def kinetic_energy(self) -> float:
        """Kinetic energy of the dynamic balls (the kinematic ego has no mass)."""
        first = 1 if self.config.controlled else 0
        v = self._state[first:, 2:]
        return float(0.5 * self.config.mass * (v**2).sum())


def _cap(vel: np.ndarray, i: int, limit: float) -> None:
    speed = math.hypot(vel[i, 0], vel[i, 1])
    if speed > limit:
        vel[i] *= limit / speed


def _actuate(vel: np.ndarray, i: int, action: np.ndarray, cfg: BilliardsConfig) -> None:
    if action[0] != 0.0 or action[1] != 0.0:
        vel[i] += cfg.ball_max_accel * action
        _cap(vel, i, cfg.ball_max_speed)
