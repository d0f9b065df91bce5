"""Ballistic motion of a ball: gravity plus quadratic air drag, integrated by fixed-step RK4.

The state is ``[x, y, z, vx, vy, vz]`` (world frame) and the dynamics are
``ṗ = v``, ``v̇ = g − k·|v|·v``.  Every function works on a leading batch axis N.

Jacobians are the exact derivatives of the discrete RK4 map (not of the ODE), obtained by
forward-mode differentiation through the four stages: a tangent matrix ``T = d state / d θ``
with θ = (initial state (6), drag k, time, restitution, friction) is carried along with the
state.  Because they differentiate the same map that is evaluated, the Jacobians match
central differences of :meth:`BallisticModel.propagate` to rounding error.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from math import isfinite

import numpy as np

from factors import _single
from factors._batch import as_batch, groups_by_substeps, per_row, scalar_time, single_substep_count

STATE_DIM = 6

# Columns of the tangent matrix T (N, 6, columns): d state / d parameter.
COLUMN_DRAG = 6
COLUMN_TIME = 7  # d state / d (the time a step size depends on; see ``integrate_steps``)
COLUMN_RESTITUTION = 8
COLUMN_FRICTION = 9
MOTION_COLUMNS = 8
BOUNCE_COLUMNS = 10


@dataclass(frozen=True)
class BallisticModel:
    """Gravity plus quadratic drag ``a = g − k·|v|·v`` and a white-acceleration process noise."""

    gravity: np.ndarray  # (3,) m/s², world frame
    drag: float = 0.0  # k (1/m); fmograph's Ball.drag_per_metre
    accel_psd: float = 1.0  # q (m²/s³): spectral density of the unmodelled acceleration
    # RK4 substep bound (s).  One substep per 60 fps frame: against a 256× finer reference the
    # error over 1/60 s is ≤ 4.7e-8 m (80 m/s) and 8.3e-8 m (90 m/s) with k = 0.0194 1/m, far
    # below the 1e-6 m the smoother can notice (bench/bench_rk4_accuracy.py); 1/120 cost twice
    # as much for 3e-9 m.
    max_step: float = 1 / 60

    def __post_init__(self) -> None:
        gravity = np.array(self.gravity, dtype=np.float64)
        if gravity.shape != (3,) or not np.all(np.isfinite(gravity)):
            raise ValueError(f"gravity must be a finite 3-vector, got {self.gravity!r}")
        gravity.setflags(write=False)
        object.__setattr__(self, "gravity", gravity)
        object.__setattr__(self, "drag", float(self.drag))
        if not np.isfinite(self.drag):
            raise ValueError("drag must be finite")
        if not self.accel_psd > 0:
            raise ValueError("accel_psd must be positive")
        if not self.max_step > 0:
            raise ValueError("max_step must be positive")
        # Plain floats for the one-row fast path (not a field: derived, and rebuilt by replace()).
        object.__setattr__(self, "_constants", (*gravity.tolist(), self.drag))

    def derivative(self, x: np.ndarray) -> np.ndarray:
        """The ODE right-hand side ``[v, g − k|v|v]`` for states (N, 6) (or one (6,) state)."""
        states, single = as_batch(x, STATE_DIM, "x")
        derivative = _rates(self, states)
        return derivative[0] if single else derivative

    def propagate(self, x: np.ndarray, dt: float | np.ndarray) -> np.ndarray:
        """States after ``dt`` seconds (dt scalar or (N,), may be negative or 0); (6,) in gives (6,) out."""
        states, single = as_batch(x, STATE_DIM, "x")
        few = self._few_rows(states, dt)
        if few is not None:
            out = np.array([_single.propagate(self._constants, *row) for row in few])
            return out[0] if single else out
        times = per_row(dt, states.shape[0], "dt")
        out = np.empty_like(states)
        for count, rows in groups_by_substeps(times, self.max_step):
            steps, weights = _uniform_steps(times[rows], count)
            out[rows] = integrate_steps(self, states[rows], steps, weights, with_tangent=False).state
        return out[0] if single else out

    def propagate_with_jacobians(
        self, x: np.ndarray, dt: float | np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x_next (N,6), d x_next/d x (N,6,6), d x_next/d drag (N,6)); batch axis dropped for a (6,) x."""
        states, single = as_batch(x, STATE_DIM, "x")
        few = self._few_rows(states, dt)
        if few is None:
            state, d_state, d_drag, _ = self.propagate_with_sensitivities(states, dt)
        else:
            # d/d dt is not asked for, so its tangent column is not integrated (columns are independent).
            state, d_state, d_drag, _ = self._propagate_few_rows(few, with_time=False)
        if single:
            return state[0], d_state[0], d_drag[0]
        return state, d_state, d_drag

    def propagate_with_sensitivities(
        self, x: np.ndarray, dt: float | np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`propagate_with_jacobians` plus d x_next/d dt (N,6) (exact for the RK4 map).

        The substep count is held fixed at its value for ``dt``; it only changes where |dt|
        crosses a multiple of ``max_step``, where the map jumps by the RK4 error (≪ 1 µm).
        """
        states, single = as_batch(x, STATE_DIM, "x")
        few = self._few_rows(states, dt)
        if few is not None:
            outputs = self._propagate_few_rows(few, with_time=True)
            return tuple(o[0] for o in outputs) if single else outputs  # type: ignore[return-value]
        times = per_row(dt, states.shape[0], "dt")
        rows_total = states.shape[0]
        state = np.empty_like(states)
        tangent = np.empty((rows_total, STATE_DIM, MOTION_COLUMNS))
        for count, rows in groups_by_substeps(times, self.max_step):
            steps, weights = _uniform_steps(times[rows], count)
            result = integrate_steps(self, states[rows], steps, weights, with_tangent=True)
            state[rows] = result.state
            tangent[rows] = result.tangent
        outputs = (
            state,
            tangent[:, :, :STATE_DIM],
            tangent[:, :, COLUMN_DRAG],
            tangent[:, :, COLUMN_TIME],
        )
        if single:
            return tuple(o[0] for o in outputs)  # type: ignore[return-value]
        return outputs

    def Q(self, dt: float | np.ndarray) -> np.ndarray:  # noqa: N802 (the textbook name)
        """Process-noise covariance of the white-noise-acceleration model over dt.

        ``q·[[|dt|³/3·I, dt·|dt|/2·I], [dt·|dt|/2·I, |dt|·I]]``: the standard discretisation for
        dt > 0.  For dt < 0 (propagating backwards) it is the covariance of the earlier state
        given the later one, which flips the sign of the position–velocity coupling and stays
        positive semi-definite.  (6,6) for a scalar dt, (N,6,6) for an array.
        """
        if isinstance(dt, float | int) and not isinstance(dt, bool):
            return _process_noise(float(self.accel_psd), float(dt)).copy()
        times = np.asarray(dt, dtype=np.float64)
        if times.ndim == 0:
            return _process_noise(float(self.accel_psd), float(times)).copy()
        return _process_noise_array(float(self.accel_psd), times)

    def _few_rows(
        self, states: np.ndarray, dt: float | np.ndarray
    ) -> list[tuple[list[float], float, int]] | None:
        """(row, dt, substeps) per row when the call has at most FEW_ROWS rows, all with finite dt.

        Then the rows go one by one through the plain-float path (the same numbers as the
        batched code, without numpy's fixed cost per operation); else None.
        """
        rows = states.shape[0]
        if not 0 < rows <= FEW_ROWS:
            return None
        step = scalar_time(dt) if rows == 1 else None
        steps = [step] if step is not None else per_row(dt, rows, "dt").tolist()
        if not all(isfinite(value) for value in steps):
            return None
        return [
            (row, value, single_substep_count(value, self.max_step))
            for row, value in zip(states.tolist(), steps, strict=True)
        ]

    def _propagate_few_rows(
        self, few: list[tuple[list[float], float, int]], *, with_time: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """propagate_with_sensitivities for the rows of ``_few_rows`` (d/d dt NaN unless ``with_time``)."""
        flat: list[float] = []
        for row, step, count in few:
            state, columns = _single.propagate_with_tangent(
                self._constants, row, step, count, with_time=with_time
            )
            flat += state
            flat += _single.state_jacobian(columns)
            flat += columns[3]
            flat += columns[4] if with_time else _NO_TIME_DERIVATIVE
        # One allocation; the outputs are disjoint views of it.
        block = np.array(flat, dtype=np.float64).reshape(len(few), 9, STATE_DIM)
        return block[:, 0], block[:, 1:7], block[:, 7], block[:, 8]


# Below this many rows a call goes row by row through the plain-float path (factors._single):
# numpy's fixed cost per operation, not the arithmetic, sets the time of small batches.
FEW_ROWS = 8
_NO_TIME_DERIVATIVE = [float("nan")] * STATE_DIM


@lru_cache(maxsize=256)
def _process_noise(accel_psd: float, dt: float) -> np.ndarray:
    """Q for one dt, cached: a sequence at a fixed frame rate asks for the same few dt each frame."""
    noise = _process_noise_array(accel_psd, np.asarray(dt, dtype=np.float64))
    noise.setflags(write=False)
    return noise


def process_noise_blocks(accel_psd: float, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three numbers of Q(dt) = [[position, coupling], [coupling, velocity]] ⊗ I₃ for an array
    of dt: q·|dt|³/3, q·dt·|dt|/2 and q·|dt| (for a whitening that needs no 6×6 matrices)."""
    magnitude = np.abs(times)
    return accel_psd * (magnitude**3 / 3.0), accel_psd * (times * magnitude / 2.0), accel_psd * magnitude


def _process_noise_array(accel_psd: float, times: np.ndarray) -> np.ndarray:
    """Q for an array of dt (any shape): (…, 6, 6), q·[[|dt|³/3, dt·|dt|/2], [dt·|dt|/2, |dt|]] ⊗ I₃."""
    out = np.zeros((*times.shape, STATE_DIM, STATE_DIM))
    position, coupling, velocity = process_noise_blocks(accel_psd, times)
    for axis in range(3):
        out[..., axis, axis] = position
        out[..., axis, axis + 3] = coupling
        out[..., axis + 3, axis] = coupling
        out[..., axis + 3, axis + 3] = velocity
    return out


@dataclass(frozen=True)
class Reflection:
    """A velocity reflection ``v ← R·v`` applied to each row after step slot ``slot[row]``."""

    slot: np.ndarray  # (N,) int, the step slot after which row's velocity is reflected
    matrix: np.ndarray  # (N, 3, 3) R
    d_restitution: np.ndarray  # (3, 3) dR/de
    d_friction: np.ndarray  # (3, 3) dR/dμ


@dataclass(frozen=True)
class IntegrationResult:
    state: np.ndarray  # (N, 6)
    tangent: np.ndarray | None  # (N, 6, columns) d state / d (x0, drag, time[, restitution, friction])
    contact_state: np.ndarray | None  # (N, 6) state just before the reflection
    contact_tangent: np.ndarray | None  # (N, 6, columns) its tangent


# Internally the batch axis is last (state (6, N), tangent (6, columns, N)) so that every operation
# runs over contiguous rows, and the tangent keeps only the columns that are not constant: the
# acceleration does not depend on position, so d p/d p0 = I and d v/d p0 = 0 for all time.
_COMPACT_DRAG = 3
_COMPACT_TIME = 4
_COMPACT_RESTITUTION = 5
_COMPACT_FRICTION = 6


def integrate_steps(
    model: BallisticModel,
    x: np.ndarray,
    steps: np.ndarray,
    time_weights: np.ndarray,
    *,
    with_tangent: bool,
    reflection: Reflection | None = None,
) -> IntegrationResult:
    """RK4 through step slots with per-row sizes ``steps`` (S, N) — the engine behind every map.

    ``time_weights`` (S, N) is d step / d time for a scalar "time" per row (1/n for a uniform
    split of dt into n steps; ±1 for the two steps either side of a contact time τ), so the
    tangent's COLUMN_TIME is d state / d that time.  A step of size 0 is the identity.
    """
    rows = x.shape[0]
    full_columns = BOUNCE_COLUMNS if reflection is not None else MOTION_COLUMNS
    compact_columns = full_columns - 3
    state = np.ascontiguousarray(np.asarray(x, dtype=np.float64).T)
    tangent = None
    if with_tangent:
        tangent = np.zeros((STATE_DIM, compact_columns, rows))
        tangent[3 + np.arange(3), np.arange(3), :] = 1.0
    contact_state = np.full((STATE_DIM, rows), np.nan) if reflection is not None else None
    contact_tangent = None
    if reflection is not None and with_tangent:
        contact_tangent = np.full((STATE_DIM, compact_columns, rows), np.nan)
    for slot in range(steps.shape[0]):
        state, tangent = _rk4_step(model, state, steps[slot], time_weights[slot], tangent)
        if reflection is None:
            continue
        hit = np.flatnonzero(reflection.slot == slot)
        if hit.size == 0:
            continue
        velocity = state[3:, hit]
        matrices = reflection.matrix[hit]
        contact_state[:, hit] = state[:, hit]
        state[3:, hit] = _apply_matrix(matrices, velocity)
        if tangent is not None:
            contact_tangent[:, :, hit] = tangent[:, :, hit]
            tangent[3:, :, hit] = _apply_matrix(matrices, tangent[3:, :, hit])
            # Before the reflection nothing depends on restitution or friction, so these columns are 0.
            tangent[3:, _COMPACT_RESTITUTION, hit] = _apply_matrix(reflection.d_restitution, velocity)
            tangent[3:, _COMPACT_FRICTION, hit] = _apply_matrix(reflection.d_friction, velocity)
    return IntegrationResult(
        state.T.copy(),
        None if tangent is None else _full_tangent(tangent),
        None if contact_state is None else contact_state.T.copy(),
        None if contact_tangent is None else _full_tangent(contact_tangent),
    )


def _apply_matrix(matrix: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """``matrix @ v`` for vectors (3, …, N) and a (3, 3) matrix or one (N, 3, 3) matrix per row.

    Written out (not einsum or BLAS) so that the sum order is fixed and the one-row path in
    ``factors._single`` gives the same bits.
    """
    return np.stack(
        [matrix[..., i, 0] * vectors[0] + matrix[..., i, 1] * vectors[1] + matrix[..., i, 2] * vectors[2]
         for i in range(3)]
    )


def _full_tangent(compact: np.ndarray) -> np.ndarray:
    """(6, compact columns, N) → (N, 6, full columns) with the constant position columns restored."""
    rows = compact.shape[2]
    full = np.zeros((rows, STATE_DIM, compact.shape[1] + 3))
    full[:, np.arange(3), np.arange(3)] = 1.0
    full[:, :, 3:] = compact.transpose(2, 0, 1)
    return full


def _uniform_steps(dt: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    steps = np.broadcast_to(dt / count, (count, dt.shape[0]))
    weights = np.full((count, dt.shape[0]), 1.0 / count)
    return steps, weights


def _rates(model: BallisticModel, states: np.ndarray) -> np.ndarray:
    """f(x) = [v, g − k|v|v] for (N, 6) states."""
    return _rates_columns(model, np.ascontiguousarray(states.T)).T


def _rates_columns(model: BallisticModel, state: np.ndarray) -> np.ndarray:
    """f(x) for a (6, N) state."""
    velocity = state[3:]
    speed = np.sqrt(velocity[0] ** 2 + velocity[1] ** 2 + velocity[2] ** 2)
    rates = np.empty_like(state)
    rates[:3] = velocity
    rates[3:] = model.gravity[:, None] - (model.drag * speed) * velocity
    return rates


def _acceleration_tangent(
    model: BallisticModel, state: np.ndarray, velocity_tangent: np.ndarray
) -> np.ndarray:
    """d a/d θ = ∂a/∂v · T_v + ∂a/∂k for a (6, N) state and its tangent's velocity rows (3, columns, N).

    ∂(|v| v)/∂v = |v|·(I + u uᵀ) with u = v/|v|, applied as a rank-one update (it tends to 0 as
    v → 0, the limit used at v = 0).  The position rows of d f/d θ are T_v itself (ṗ = v), so
    they are not formed here.
    """
    velocity = state[3:]
    speed = np.sqrt(velocity[0] ** 2 + velocity[1] ** 2 + velocity[2] ** 2)
    if model.drag != 0.0:
        unit = velocity / np.where(speed > 0, speed, 1.0)
        along = unit[0] * velocity_tangent[0] + unit[1] * velocity_tangent[1] + unit[2] * velocity_tangent[2]
        out = unit[:, None, :] * along[None]
        out += velocity_tangent
        out *= -model.drag * speed
    else:
        out = np.zeros_like(velocity_tangent)
    out[:, _COMPACT_DRAG] -= speed * velocity
    return out


def _rk4_step(
    model: BallisticModel,
    state: np.ndarray,
    step: np.ndarray,
    time_weight: np.ndarray,
    tangent: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """One RK4 step of per-row size ``step`` (N,) on a (6, N) state and its (6, C, N) tangent."""
    h = np.asarray(step)
    k1 = _rates_columns(model, state)
    x2 = state + 0.5 * h * k1
    k2 = _rates_columns(model, x2)
    x3 = state + 0.5 * h * k2
    k3 = _rates_columns(model, x3)
    x4 = state + h * k3
    k4 = _rates_columns(model, x4)
    increment = k1 + 2.0 * k2 + 2.0 * k3 + k4
    new_state = state + (h / 6.0) * increment
    if tangent is None:
        return new_state, None

    # Forward-mode derivative of exactly the arithmetic above; a stage point x + c·h·k depends on
    # the time through h as well (c·w·k in the time column).  The rates do not depend on
    # position, so only the velocity rows of each stage tangent are needed: the stage's
    # d ṗ/d θ is its velocity tangent, its d v̇/d θ comes from _acceleration_tangent.
    w = np.asarray(time_weight)
    half_h = 0.5 * h
    velocity_tangent = tangent[3:]
    acceleration = _acceleration_tangent(model, state, velocity_tangent)
    position_total = velocity_tangent.copy()
    velocity_total = acceleration.copy()
    stage = acceleration
    stage *= half_h
    stage += velocity_tangent
    stage[:, _COMPACT_TIME] += (0.5 * w) * k1[3:]
    acceleration = _acceleration_tangent(model, x2, stage)
    position_total += 2.0 * stage
    velocity_total += 2.0 * acceleration
    stage = acceleration
    stage *= half_h
    stage += velocity_tangent
    stage[:, _COMPACT_TIME] += (0.5 * w) * k2[3:]
    acceleration = _acceleration_tangent(model, x3, stage)
    position_total += 2.0 * stage
    velocity_total += 2.0 * acceleration
    stage = acceleration
    stage *= h
    stage += velocity_tangent
    stage[:, _COMPACT_TIME] += w * k3[3:]
    acceleration = _acceleration_tangent(model, x4, stage)
    position_total += stage
    velocity_total += acceleration
    total = np.concatenate([position_total, velocity_total])
    total *= h / 6.0
    total += tangent
    total[:, _COMPACT_TIME] += (w / 6.0) * increment
    return new_state, total
