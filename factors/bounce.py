"""A restitution bounce on a plane within one interval.

The ball follows the RK4 path of :mod:`factors.motion` to the contact time τ, its velocity is
reflected, ``v ← R·v`` with ``R = −e·nnᵀ + (1−μ)(I − nnᵀ)`` (restitution e scales the normal
speed, friction μ removes a fraction of the tangential speed), and it follows the RK4 path for
the rest of the interval.

The RK4 path of an interval [0, dt] is the fixed grid of n = ceil(dt / max_step) substeps of
size h = dt/n; a point at τ = m·h + s (0 ≤ s ≤ h) is reached by m full substeps and one RK4
step of size s.  It passes exactly through the grid nodes, so sign changes of the signed
distance at the nodes bracket the contact exactly, and within the bracketing substep τ is a
smooth function of the state: Newton on s, safeguarded by bisection, finds it to ~1e-15 s.
After the reflection the path finishes that substep (a step of h − s) and the remaining full
substeps, so the bounce map takes n + 1 RK4 steps.

A contact the node samples cannot see is one where the path dips below the plane and comes
back within one substep; only gravity can turn the normal velocity round (drag acts along v),
so such a dip is shallower than |g|·h²/8 (0.34 mm at h = 1/60 s).  A straight crossing is
never missed, whatever the speed (no tunnelling).

Jacobians are exact for the map: d x_next / d x holding τ fixed comes from the tangent of the
RK4 steps, and dτ/dx follows from the implicit function theorem on
``c(x, τ) = n·p(x, τ) − offset = 0``: ``dτ/dx = −(∂c/∂x)/(∂c/∂τ)``, where ∂c/∂τ is the exact
derivative of the RK4 partial step with respect to its size (not the ODE derivative f(p(τ)),
which differs from it by O(h⁴)).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import isfinite, sqrt

import numpy as np

from factors import _single
from factors._batch import as_batch, groups_by_substeps, per_row, scalar_time, single_substep_count
from factors.motion import (
    COLUMN_DRAG,
    COLUMN_FRICTION,
    COLUMN_RESTITUTION,
    COLUMN_TIME,
    FEW_ROWS,
    STATE_DIM,
    BallisticModel,
    Reflection,
    integrate_steps,
)

_NEWTON_MAX_ITERATIONS = _single.NEWTON_MAX_ITERATIONS
_NEWTON_STEP_TOLERANCE = _single.NEWTON_STEP_TOLERANCE
# A plane is out of reach within dt when even the worst-case approach (initial speed plus the
# largest acceleration gravity and drag allow) leaves this much room; then no RK4 node can cross
# it, whose error is < 1 µm here.  Only applied where the RK4 step is well inside its stability
# region (k·|v|·h below the bound), so the bound holds for the numerical path too.
_REACH_MARGIN = 1e-3  # m
_REACH_STABILITY = 0.1


@dataclass(frozen=True)
class ContactPlane:
    """Where the ball centre touches a surface: ``normal·p == offset`` (offset includes the radius).

    ``extent``: None for a surface without edges, else a (2, 3) box ``[lower, upper]`` the centre
    lies in at a contact (a table): :func:`contact_time` finds no contact outside it.
    """

    normal: np.ndarray  # (3,) unit, into the playing volume
    offset: float
    extent: np.ndarray | None = None

    def __post_init__(self) -> None:
        normal = np.array(self.normal, dtype=np.float64)
        norm = float(np.linalg.norm(normal)) if normal.shape == (3,) else 0.0
        if norm == 0.0 or not np.isfinite(norm):
            raise ValueError(f"contact plane normal must be a non-zero 3-vector, got {self.normal!r}")
        normal = normal / norm
        normal.setflags(write=False)
        object.__setattr__(self, "normal", normal)
        object.__setattr__(self, "offset", float(self.offset))
        if self.extent is not None:
            extent = np.array(self.extent, dtype=np.float64)
            if extent.shape != (2, 3) or not np.all(extent[0] <= extent[1]):
                raise ValueError("contact plane extent must be a (2, 3) box [lower, upper]")
            extent.setflags(write=False)
            object.__setattr__(self, "extent", extent)
        # The plane as plain floats for the one-row path (derived, so not a field).
        unit = normal / np.linalg.norm(normal)  # as reflect_matrix normalises
        normal_part = np.outer(unit, unit)
        own_part = np.outer(normal, normal)  # as _bounce builds dR/de, dR/dμ
        data = _single.PlaneData(
            normal=tuple(normal.tolist()),
            offset=self.offset,
            normal_part=normal_part.tolist(),
            tangent_part=(np.eye(3) - normal_part).tolist(),
            d_restitution=(-own_part).tolist(),
            d_friction=(-(np.eye(3) - own_part)).tolist(),
        )
        object.__setattr__(self, "_data", data)

    def signed_distance(self, positions: np.ndarray) -> np.ndarray:
        """``normal·p − offset`` for positions (…, 3): positive inside the volume."""
        return _dot(np.asarray(positions, dtype=np.float64), self.normal) - self.offset

    def covers(self, positions: np.ndarray) -> np.ndarray:
        """Whether centres (…, 3) lie where the surface is: inside the extent (everywhere without one)."""
        positions = np.asarray(positions, dtype=np.float64)
        if self.extent is None:
            return np.ones(positions.shape[:-1], dtype=bool)
        return np.all((positions >= self.extent[0]) & (positions <= self.extent[1]), axis=-1)

    def over(self, positions: np.ndarray) -> np.ndarray:
        """Whether centres (…, 3) lie over (or under) the surface: their foot on the contact plane
        is inside the extent.  Beside a surface with edges the ball may pass its level."""
        positions = np.asarray(positions, dtype=np.float64)
        if self.extent is None:
            return np.ones(positions.shape[:-1], dtype=bool)
        foot = positions - self.signed_distance(positions)[..., None] * self.normal
        return self.covers(foot)

    def _covers_row(self, row: list[float], tau: float, gravity: tuple[float, float, float]) -> bool:
        """``covers`` of one state's ballistic position τ later (drag's share over τ ≤ a frame is
        far below any extent's precision)."""
        if self.extent is None:
            return True
        lower, upper = self.extent.tolist()
        half = 0.5 * tau * tau
        reached = [row[axis] + tau * row[3 + axis] + half * gravity[axis] for axis in range(3)]
        return all(low <= value <= high for low, value, high in zip(lower, reached, upper, strict=True))


def _dot(vectors: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """``vectors @ normal`` over the last axis, written out so the sum order is that of ``_single``."""
    return (vectors[..., 0] * normal[0] + vectors[..., 1] * normal[1]) + vectors[..., 2] * normal[2]


def reflect_matrix(
    normal: np.ndarray, restitution: float | np.ndarray, friction: float | np.ndarray
) -> np.ndarray:
    """``R = −e·nnᵀ + (1−μ)(I − nnᵀ)``: (3,3) for scalar e and μ, (N,3,3) if either is an array."""
    unit = np.asarray(normal, dtype=np.float64)
    unit = unit / np.linalg.norm(unit)
    normal_part = np.outer(unit, unit)
    tangent_part = np.eye(3) - normal_part
    e = np.asarray(restitution, dtype=np.float64)
    mu = np.asarray(friction, dtype=np.float64)
    if e.ndim == 0 and mu.ndim == 0:
        return -float(e) * normal_part + (1.0 - float(mu)) * tangent_part
    e, mu = np.broadcast_arrays(np.atleast_1d(e), np.atleast_1d(mu))
    return -e[:, None, None] * normal_part + (1.0 - mu)[:, None, None] * tangent_part


def contact_time(
    model: BallisticModel, x: np.ndarray, dt: float | np.ndarray, plane: ContactPlane
) -> np.ndarray:
    """First τ in [0, dt] where the RK4 path reaches the plane moving towards it; NaN where none
    (and where the contact lies outside the plane's extent).

    (N,) for states (N, 6); a float for one (6,) state.  dt must be positive.
    """
    states, single = as_batch(x, STATE_DIM, "x")
    few = _few_rows(model, states, dt)
    if few is not None:
        out = [_row_contact_time(model, row, step, count, plane) for row, step, count in few]
        return out[0] if single else np.array(out)
    times = _positive_intervals(dt, states.shape[0])
    out = np.full(states.shape[0], np.nan)
    # Rows that cannot reach the plane have no contact: integrate only the others.
    candidates = np.flatnonzero(~_out_of_reach(model, states, times, plane))
    if candidates.size == 0:
        return float(out[0]) if single else out
    reachable, reachable_times = states[candidates], times[candidates]
    for count, rows in groups_by_substeps(reachable_times, model.max_step):
        substep = reachable_times[rows] / count
        slot, offset_in_step, found = _locate_contact(model, reachable[rows], substep, count, plane)
        out[candidates[rows]] = np.where(found, slot * substep + offset_in_step, np.nan)
    if plane.extent is not None:
        tau = np.nan_to_num(out)[:, None]
        reached = states[:, :3] + tau * states[:, 3:] + 0.5 * tau**2 * model.gravity
        out[~plane.covers(reached)] = np.nan
    return float(out[0]) if single else out


def _out_of_reach(
    model: BallisticModel, states: np.ndarray, times: np.ndarray, plane: ContactPlane
) -> np.ndarray:
    """Rows whose path over dt cannot cross the plane (so ``contact_time`` is NaN without integrating).

    The exact path has |v(t)| ≤ |v0| + |g|·t (drag only slows) and |a| ≤ |g| + k·|v|², so its
    distance is concave-bounded below by d0 + (n·v0)·t − ½·A·t²; above the margin at both ends
    it stays inside the volume for the whole interval.
    """
    if model.drag < 0:  # a negative drag accelerates: the speed bound does not hold
        return np.zeros(states.shape[0], dtype=bool)
    distance = plane.signed_distance(states[:, :3])
    approach = _dot(states[:, 3:], plane.normal)
    speed = np.sqrt(np.einsum("ni,ni->n", states[:, 3:], states[:, 3:]))
    gravity = float(np.linalg.norm(model.gravity))
    top_speed = speed + gravity * times
    top_acceleration = gravity + model.drag * top_speed**2
    lowest = distance + np.minimum(approach * times, 0.0) - 0.5 * top_acceleration * times**2
    stable = model.drag * top_speed * model.max_step <= _REACH_STABILITY
    return (distance > _REACH_MARGIN) & (lowest > _REACH_MARGIN) & stable


def _row_out_of_reach(model: BallisticModel, row: list[float], dt: float, plane: ContactPlane) -> bool:
    """``_out_of_reach`` for one row, in plain floats."""
    if model.drag < 0:
        return False
    gx, gy, gz, drag = model._constants
    normal = plane._data.normal
    distance = _single.signed_distance(normal, plane.offset, row)
    approach = _single.dot3(normal, row, 3)
    gravity = sqrt(gx * gx + gy * gy + gz * gz)
    top_speed = sqrt(row[3] * row[3] + row[4] * row[4] + row[5] * row[5]) + gravity * dt
    top_acceleration = gravity + drag * top_speed * top_speed
    lowest = distance + min(approach * dt, 0.0) - 0.5 * top_acceleration * dt * dt
    stable = drag * top_speed * model.max_step <= _REACH_STABILITY
    return distance > _REACH_MARGIN and lowest > _REACH_MARGIN and stable


def _row_contact_time(
    model: BallisticModel, row: list[float], dt: float, count: int, plane: ContactPlane
) -> float:
    if _row_out_of_reach(model, row, dt, plane):
        return np.nan
    substep = dt / count
    slot, offset_in_step, found = _single.locate_contact(
        model._constants, row, substep, count, plane._data.normal, plane.offset
    )
    if not found:
        return np.nan
    tau = slot * substep + offset_in_step
    return tau if plane._covers_row(row, tau, model._constants[:3]) else np.nan


def _few_rows(
    model: BallisticModel, states: np.ndarray, dt: float | np.ndarray
) -> list[tuple[list[float], float, int]] | None:
    """(row, dt, substeps) per row for a call of at most FEW_ROWS rows with finite dt, else None.

    Such calls go row by row through the plain-float path (``factors._single``), which gives the
    batched code's numbers without numpy's fixed cost per operation.
    """
    rows = states.shape[0]
    if not 0 < rows <= FEW_ROWS:
        return None
    step = scalar_time(dt) if rows == 1 else None
    steps = [step] if step is not None else per_row(dt, rows, "dt").tolist()
    if not all(isfinite(value) for value in steps):
        return None
    if not all(value > 0 for value in steps):
        raise ValueError("a bounce interval dt must be positive")
    return [
        (row, value, single_substep_count(value, model.max_step))
        for row, value in zip(states.tolist(), steps, strict=True)
    ]


def propagate_bounce(
    model: BallisticModel,
    x: np.ndarray,
    dt: float | np.ndarray,
    plane: ContactPlane,
    restitution: float | np.ndarray,
    friction: float | np.ndarray,
) -> np.ndarray:
    """States after dt with one bounce on ``plane`` (N, 6); (6,) in gives (6,) out.

    Where the interval holds no contact the bounce is still applied, at τ = 0 when the ball starts
    beyond the plane or is moving away from it at the end of the interval (the contact of the
    continued path lies in the past), else at τ = dt (it is still approaching: the contact lies
    ahead).  This is the contact time of the continued path clipped into [0, dt]; it keeps the
    map defined and continuous where a contact enters or leaves the interval through either end,
    so an optimiser can move a bounce factor's states onto a real contact.  (Only a tangent
    graze, where the physics itself is ambiguous, is a discontinuity.)
    """
    return _bounce(model, x, dt, plane, restitution, friction, with_jacobians=False)[0]


def propagate_bounce_with_jacobians(
    model: BallisticModel,
    x: np.ndarray,
    dt: float | np.ndarray,
    plane: ContactPlane,
    restitution: float | np.ndarray,
    friction: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x_next (N,6), d/dx (N,6,6), d/d restitution (N,6), d/d friction (N,6), d/d drag (N,6)).

    Includes the motion of the contact time with the state and the drag (implicit function
    theorem); where no contact lies in the interval τ is clipped to an end and does not move.
    The batch axis is dropped for a (6,) state.
    """
    return _bounce(model, x, dt, plane, restitution, friction, with_jacobians=True)


def contact_gap(
    model: BallisticModel, x: np.ndarray, dt: float | np.ndarray, plane: ContactPlane
) -> tuple[np.ndarray, np.ndarray]:
    """(gap (N,), d gap/d x (N, 6)): the ball's signed distance from the plane at the contact
    time :func:`propagate_bounce` uses — zero where the interval holds a real contact; where it
    holds none, the distance at the end τ is clipped to (the start state, or the end of the
    unbounced path while the contact still lies ahead).

    A bounce factor alone reflects the velocity even where its interval holds no contact (so an
    optimiser can move a bounce onto one); a residual on this gap makes a converged bounce touch
    its plane.  It is continuous where a contact enters or leaves the interval (the gap is zero
    there) and has a gradient only where there is no contact.  (6,) in gives scalars out.
    """
    states, single = as_batch(x, STATE_DIM, "x")
    times = _positive_intervals(dt, states.shape[0])
    found, contact_ahead = _contact_found(model, states, times, plane)
    gap = np.zeros(states.shape[0])
    jacobian = np.zeros((states.shape[0], STATE_DIM))
    ahead = np.flatnonzero(contact_ahead)
    behind = np.flatnonzero(~found & ~contact_ahead)
    gap[behind] = plane.signed_distance(states[behind, :3])
    jacobian[behind, :3] = plane.normal
    if ahead.size:
        end, d_end, _ = model.propagate_with_jacobians(states[ahead], times[ahead])
        gap[ahead] = plane.signed_distance(end[:, :3])
        jacobian[ahead] = np.einsum("i,nij->nj", plane.normal, d_end[:, :3, :])
    if single:
        return gap[0], jacobian[0]
    return gap, jacobian


def _contact_found(
    model: BallisticModel, states: np.ndarray, times: np.ndarray, plane: ContactPlane
) -> tuple[np.ndarray, np.ndarray]:
    """(whether the RK4 path over each row's interval crosses the plane, whether none does while
    the contact still lies ahead at the end): ``_bracket_contact``'s verdicts, row by row through
    the remembered ``_single.locate_contact`` for a few rows (the bounce factor on the same
    interval has located its contact already)."""
    few = _few_rows(model, states, times)
    if few is not None:
        normal, offset = plane._data.normal, plane.offset
        located = [
            _single.locate_contact(model._constants, row, step / count, count, normal, offset)
            for row, step, count in few
        ]
        found = np.array([real for _, _, real in located], dtype=bool)
        # Without a real contact, locate_contact puts an approaching one at the end (offset > 0).
        ahead = np.array([not real and before > 0.0 for _, before, real in located], dtype=bool)
        return found, ahead
    found = np.zeros(states.shape[0], dtype=bool)
    ahead = np.zeros(states.shape[0], dtype=bool)
    for count, group in groups_by_substeps(times, model.max_step):
        rows = np.arange(states.shape[0])[group]
        substep = times[rows] / count
        *_, found[rows], ahead[rows] = _bracket_contact(model, states[rows], substep, count, plane)
    return found, ahead


def _few_bounces(
    model: BallisticModel,
    few: list[tuple[list[float], float, int]],
    plane: ContactPlane,
    restitution: float | np.ndarray,
    friction: float | np.ndarray,
    *,
    with_jacobians: bool,
) -> tuple[np.ndarray, ...]:
    """``_bounce`` row by row in plain floats for the rows of ``_few_rows``; outputs keep the batch axis."""
    rows = len(few)
    restitutions = _parameters(restitution, rows, "restitution")
    frictions = _parameters(friction, rows, "friction")
    flat: list[float] = []
    for (row, step, count), e, mu in zip(few, restitutions, frictions, strict=True):
        for part in _single.bounce(
            model._constants, row, step / count, count, plane._data, e, mu, with_jacobians=with_jacobians
        ):
            flat += part
    if not with_jacobians:
        return (np.array(flat, dtype=np.float64).reshape(rows, STATE_DIM),)
    # One allocation; the outputs are disjoint views of it.
    block = np.array(flat, dtype=np.float64).reshape(rows, 10, STATE_DIM)
    return block[:, 0], block[:, 1:7], block[:, 7], block[:, 8], block[:, 9]


def _parameters(value: float | np.ndarray, rows: int, name: str) -> list[float]:
    """A scalar or per-row restitution or friction as floats (checked as ``per_row`` does)."""
    if isinstance(value, float | int) and not isinstance(value, bool):
        return [float(value)] * rows
    return per_row(value, rows, name).tolist()


def _positive_intervals(dt: float | np.ndarray, rows: int) -> np.ndarray:
    times = per_row(dt, rows, "dt")
    if not np.all(times > 0):
        raise ValueError("a bounce interval dt must be positive")
    return times


def _bounce(
    model: BallisticModel,
    x: np.ndarray,
    dt: float | np.ndarray,
    plane: ContactPlane,
    restitution: float | np.ndarray,
    friction: float | np.ndarray,
    *,
    with_jacobians: bool,
) -> tuple[np.ndarray, ...]:
    states, single = as_batch(x, STATE_DIM, "x")
    few = _few_rows(model, states, dt)
    if few is not None:
        outputs = _few_bounces(model, few, plane, restitution, friction, with_jacobians=with_jacobians)
        return tuple(o[0] for o in outputs) if single else outputs
    rows_total = states.shape[0]
    times = _positive_intervals(dt, rows_total)
    matrices = reflect_matrix(plane.normal, per_row(restitution, rows_total, "restitution"),
                              per_row(friction, rows_total, "friction"))
    normal_part = np.outer(plane.normal, plane.normal)
    d_restitution = -normal_part
    d_friction = -(np.eye(3) - normal_part)

    state_out = np.empty_like(states)
    if with_jacobians:
        d_state = np.empty((rows_total, STATE_DIM, STATE_DIM))
        d_e = np.empty((rows_total, STATE_DIM))
        d_mu = np.empty((rows_total, STATE_DIM))
        d_drag = np.empty((rows_total, STATE_DIM))
    for count, rows in groups_by_substeps(times, model.max_step):
        group = states[rows]
        substep = times[rows] / count
        slot, offset_in_step, found = _locate_contact(model, group, substep, count, plane)
        steps, weights = _split_grid(substep, count, slot, offset_in_step)
        reflection = Reflection(slot, matrices[rows], d_restitution, d_friction)
        result = integrate_steps(
            model, group, steps, weights, with_tangent=with_jacobians, reflection=reflection
        )
        state_out[rows] = result.state
        if not with_jacobians:
            continue
        # Implicit function theorem on c(x, τ) = n·p(x, τ) − offset = 0 at the contact.
        contact = _dot(np.swapaxes(result.contact_tangent[:, :3, :], 1, 2), plane.normal)
        approach_rate = contact[:, COLUMN_TIME]
        moving = found & (approach_rate != 0.0)
        inverse_rate = np.where(moving, -1.0 / np.where(moving, approach_rate, 1.0), 0.0)
        d_tau_d_state = inverse_rate[:, None] * contact[:, :STATE_DIM]
        d_tau_d_drag = inverse_rate * contact[:, COLUMN_DRAG]
        tangent = result.tangent
        d_next_d_tau = tangent[:, :, COLUMN_TIME]
        d_state[rows] = tangent[:, :, :STATE_DIM] + d_next_d_tau[:, :, None] * d_tau_d_state[:, None, :]
        d_drag[rows] = tangent[:, :, COLUMN_DRAG] + d_next_d_tau * d_tau_d_drag[:, None]
        d_e[rows] = tangent[:, :, COLUMN_RESTITUTION]
        d_mu[rows] = tangent[:, :, COLUMN_FRICTION]
    outputs = (state_out, d_state, d_e, d_mu, d_drag) if with_jacobians else (state_out,)
    if single:
        return tuple(o[0] for o in outputs)
    return outputs


def _split_grid(
    substep: np.ndarray, count: int, slot: np.ndarray, offset_in_step: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Step sizes (count+1, N) of the grid with substep ``slot`` split at the contact, and d size/dτ."""
    index = np.arange(count + 1)[:, None]
    before = offset_in_step[None, :]
    steps = np.where(
        index == slot, before, np.where(index == slot + 1, substep[None, :] - before, substep[None, :])
    )
    weights = np.where(index == slot, 1.0, np.where(index == slot + 1, -1.0, 0.0))
    return steps, weights


def _bracket_contact(
    model: BallisticModel, states: np.ndarray, substep: np.ndarray, count: int, plane: ContactPlane
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(RK4 nodes (count+1, N, 6), their signed distances, which substeps cross the plane, whether
    any does, whether none does while the contact still lies ahead at the end)."""
    rows = states.shape[0]
    ones = np.ones((1, rows))
    nodes = [states]
    for _ in range(count):
        nodes.append(integrate_steps(model, nodes[-1], substep[None, :], ones, with_tangent=False).state)
    grid = np.stack(nodes)  # (count+1, N, 6)
    distance = plane.signed_distance(grid[:, :, :3])  # (count+1, N), in the order of _single
    crossing = (distance[:-1] >= 0.0) & (distance[1:] < 0.0)
    found = crossing.any(axis=0)
    approaching_at_end = _dot(grid[-1, :, 3:], plane.normal) < 0.0
    contact_ahead = ~found & (distance[0] >= 0.0) & approaching_at_end
    return grid, distance, crossing, found, contact_ahead


def _locate_contact(
    model: BallisticModel, states: np.ndarray, substep: np.ndarray, count: int, plane: ContactPlane
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(substep index m, offset s in it, whether a real contact exists) with τ = m·h + s."""
    grid, distance, crossing, found, contact_ahead = _bracket_contact(model, states, substep, count, plane)
    first = np.argmax(crossing, axis=0)
    slot = np.where(found, first, np.where(contact_ahead, count - 1, 0)).astype(np.int64)
    offset_in_step = np.where(contact_ahead, substep, 0.0)
    hit = np.flatnonzero(found)
    if hit.size:
        start = grid[slot[hit], hit]
        offset_in_step[hit] = _solve_in_substep(
            model, start, substep[hit], plane, distance[slot[hit], hit], distance[slot[hit] + 1, hit]
        )
    return slot, offset_in_step, found


def _solve_in_substep(
    model: BallisticModel,
    start: np.ndarray,
    substep: np.ndarray,
    plane: ContactPlane,
    distance_start: np.ndarray,
    distance_end: np.ndarray,
) -> np.ndarray:
    """s in [0, h] with n·p(Ψ(start, s)) = offset; the distance is ≥ 0 at s = 0 and < 0 at s = h."""
    low = np.zeros_like(substep)
    high = substep.copy()
    # Regula falsi start: exact for a straight path, within O(h²) otherwise.
    offset = substep * distance_start / (distance_start - distance_end)
    # Each row iterates until its own step is at rounding level and then stays put, so its root
    # does not depend on how long its batch neighbours take (and equals the one-row path's).
    active = np.arange(start.shape[0])
    for _ in range(_NEWTON_MAX_ITERATIONS):
        current = offset[active]
        ones = np.ones((1, active.size))
        result = integrate_steps(model, start[active], current[None, :], ones, with_tangent=True)
        distance = plane.signed_distance(result.state[:, :3])
        rate = _dot(result.tangent[:, :3, COLUMN_TIME], plane.normal)
        row_low = np.where(distance > 0.0, current, low[active])
        row_high = np.where(distance < 0.0, current, high[active])
        low[active], high[active] = row_low, row_high
        with np.errstate(divide="ignore", invalid="ignore"):
            newton = current - distance / rate
        inside = np.isfinite(newton) & (newton >= row_low) & (newton <= row_high)
        following = np.where(distance == 0.0, current, np.where(inside, newton, 0.5 * (row_low + row_high)))
        change = np.abs(following - current)
        offset[active] = following
        active = active[~(change <= _NEWTON_STEP_TOLERANCE)]
        if active.size == 0:
            break
    return offset
