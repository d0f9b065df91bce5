"""One row of the RK4 maths in plain Python floats: the per-frame fast path.

A filter step or a GTSAM factor handles one state at a time, where numpy's per-call overhead on
(6,)-sized arrays costs ~100× the arithmetic.  These kernels repeat, float for float, the
elementwise arithmetic of the batched code in :mod:`factors.motion` and :mod:`factors.bounce`
(same operations in the same order, IEEE double either way), so a single row gives the same
bits as the same row inside a batch of thousands.  Whoever edits the arithmetic of one side
must edit the other: ``tests/test_factors_single.py`` compares them bit for bit.

Layout: a state is a 6-list; the tangent is a list of *compact* columns (6-lists), the
derivatives that are not constant (d p/d p0 = I and d v/d p0 = 0 always, so the three position
columns are never stored), each tagged PLAIN, DRAG or TIME for the extra terms it gets.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import isfinite, nan, sqrt

PLAIN = 0
DRAG = 1  # d/dk: the rates tangent gets −|v|·v
TIME = 2  # d/d(time a step depends on): the stage points get c·w·k

NEWTON_MAX_ITERATIONS = 100
NEWTON_STEP_TOLERANCE = 1e-15  # s; Newton converges quadratically, so the root is at rounding level

Constants = tuple[float, float, float, float]  # gravity (3) and drag k
Vector3 = tuple[float, float, float]
Matrix3 = list[list[float]]


@dataclass(frozen=True)
class PlaneData:
    """A contact plane as floats, with the parts of R and dR that ``bounce._bounce`` builds."""

    normal: Vector3
    offset: float
    normal_part: Matrix3  # n̂n̂ᵀ of the re-normalised normal (``bounce.reflect_matrix``)
    tangent_part: Matrix3  # I − n̂n̂ᵀ
    d_restitution: Matrix3  # −nnᵀ
    d_friction: Matrix3  # −(I − nnᵀ)


def rk4(constants: Constants, s: list[float], h: float) -> list[float]:
    """One RK4 step of size h without tangent (``factors.motion._rk4_step``)."""
    return rk4_tangent(constants, s, h, 0.0, [], [])[0]


def rk4_tangent(
    constants: Constants, s: list[float], h: float, w: float, columns: list[list[float]], kinds: list[int]
) -> tuple[list[float], list[list[float]]]:
    """One RK4 step with the forward-mode tangent columns (``factors.motion._rk4_step``).

    The rates do not depend on position, so the position parts of the stage points and of the
    stage tangents feed nothing and are not formed (the batched code forms and discards them).
    """
    gx, gy, gz, k = constants
    hh = 0.5 * h
    # Stage velocities q, r, t, z with their speed and acceleration (k1 … k4 = [velocity, acceleration]).
    q0, q1, q2 = s[3], s[4], s[5]
    sp1 = sqrt(q0 * q0 + q1 * q1 + q2 * q2)
    ds = k * sp1
    a10, a11, a12 = gx - ds * q0, gy - ds * q1, gz - ds * q2
    r0, r1, r2 = q0 + hh * a10, q1 + hh * a11, q2 + hh * a12
    sp2 = sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    ds = k * sp2
    a20, a21, a22 = gx - ds * r0, gy - ds * r1, gz - ds * r2
    t0, t1, t2 = q0 + hh * a20, q1 + hh * a21, q2 + hh * a22
    sp3 = sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    ds = k * sp3
    a30, a31, a32 = gx - ds * t0, gy - ds * t1, gz - ds * t2
    z0, z1, z2 = q0 + h * a30, q1 + h * a31, q2 + h * a32
    sp4 = sqrt(z0 * z0 + z1 * z1 + z2 * z2)
    ds = k * sp4
    a40, a41, a42 = gx - ds * z0, gy - ds * z1, gz - ds * z2
    i0 = ((q0 + 2.0 * r0) + 2.0 * t0) + z0
    i1 = ((q1 + 2.0 * r1) + 2.0 * t1) + z1
    i2 = ((q2 + 2.0 * r2) + 2.0 * t2) + z2
    i3 = ((a10 + 2.0 * a20) + 2.0 * a30) + a40
    i4 = ((a11 + 2.0 * a21) + 2.0 * a31) + a41
    i5 = ((a12 + 2.0 * a22) + 2.0 * a32) + a42
    h6 = h / 6.0
    new_state = [
        s[0] + h6 * i0, s[1] + h6 * i1, s[2] + h6 * i2, s[3] + h6 * i3, s[4] + h6 * i4, s[5] + h6 * i5
    ]
    if not columns:
        return new_state, []

    with_drag = k != 0.0
    nk = -k
    d = sp1 if sp1 > 0 else 1.0
    u10, u11, u12, n1 = q0 / d, q1 / d, q2 / d, nk * sp1
    d = sp2 if sp2 > 0 else 1.0
    u20, u21, u22, n2 = r0 / d, r1 / d, r2 / d, nk * sp2
    d = sp3 if sp3 > 0 else 1.0
    u30, u31, u32, n3 = t0 / d, t1 / d, t2 / d, nk * sp3
    d = sp4 if sp4 > 0 else 1.0
    u40, u41, u42, n4 = z0 / d, z1 / d, z2 / d, nk * sp4
    hw = 0.5 * w
    out = []
    for column, kind in zip(columns, kinds, strict=True):
        c0, c1, c2, c3, c4, c5 = column
        # Stage 1: d k1 = [c_v, ∂a/∂v · c_v (+ ∂a/∂k)].
        if with_drag:
            al = (u10 * c3 + u11 * c4) + u12 * c5
            e3, e4, e5 = (u10 * al + c3) * n1, (u11 * al + c4) * n1, (u12 * al + c5) * n1
        else:
            e3 = e4 = e5 = 0.0
        if kind == DRAG:
            e3, e4, e5 = e3 - sp1 * q0, e4 - sp1 * q1, e5 - sp1 * q2
        # Stage-2 tangent (velocity rows): d k1·h/2 + T (+ w/2·k1 for the time).
        b3, b4, b5 = e3 * hh + c3, e4 * hh + c4, e5 * hh + c5
        if kind == TIME:
            b3, b4, b5 = b3 + hw * a10, b4 + hw * a11, b5 + hw * a12
        if with_drag:
            al = (u20 * b3 + u21 * b4) + u22 * b5
            f3, f4, f5 = (u20 * al + b3) * n2, (u21 * al + b4) * n2, (u22 * al + b5) * n2
        else:
            f3 = f4 = f5 = 0.0
        if kind == DRAG:
            f3, f4, f5 = f3 - sp2 * r0, f4 - sp2 * r1, f5 - sp2 * r2
        # Running sum d k1 + 2 d k2 (+ 2 d k3 + d k4 below); d ṗ/d θ of a stage is its velocity tangent.
        s0, s1, s2 = c3 + 2.0 * b3, c4 + 2.0 * b4, c5 + 2.0 * b5
        s3, s4, s5 = e3 + 2.0 * f3, e4 + 2.0 * f4, e5 + 2.0 * f5
        # Stage 3.
        b3, b4, b5 = f3 * hh + c3, f4 * hh + c4, f5 * hh + c5
        if kind == TIME:
            b3, b4, b5 = b3 + hw * a20, b4 + hw * a21, b5 + hw * a22
        if with_drag:
            al = (u30 * b3 + u31 * b4) + u32 * b5
            e3, e4, e5 = (u30 * al + b3) * n3, (u31 * al + b4) * n3, (u32 * al + b5) * n3
        else:
            e3 = e4 = e5 = 0.0
        if kind == DRAG:
            e3, e4, e5 = e3 - sp3 * t0, e4 - sp3 * t1, e5 - sp3 * t2
        s0, s1, s2 = s0 + 2.0 * b3, s1 + 2.0 * b4, s2 + 2.0 * b5
        s3, s4, s5 = s3 + 2.0 * e3, s4 + 2.0 * e4, s5 + 2.0 * e5
        # Stage 4.
        b3, b4, b5 = e3 * h + c3, e4 * h + c4, e5 * h + c5
        if kind == TIME:
            b3, b4, b5 = b3 + w * a30, b4 + w * a31, b5 + w * a32
        if with_drag:
            al = (u40 * b3 + u41 * b4) + u42 * b5
            f3, f4, f5 = (u40 * al + b3) * n4, (u41 * al + b4) * n4, (u42 * al + b5) * n4
        else:
            f3 = f4 = f5 = 0.0
        if kind == DRAG:
            f3, f4, f5 = f3 - sp4 * z0, f4 - sp4 * z1, f5 - sp4 * z2
        if kind == TIME:
            w6 = w / 6.0
            out.append([
                ((s0 + b3) * h6 + c0) + w6 * i0,
                ((s1 + b4) * h6 + c1) + w6 * i1,
                ((s2 + b5) * h6 + c2) + w6 * i2,
                ((s3 + f3) * h6 + c3) + w6 * i3,
                ((s4 + f4) * h6 + c4) + w6 * i4,
                ((s5 + f5) * h6 + c5) + w6 * i5,
            ])
        else:
            out.append([
                (s0 + b3) * h6 + c0, (s1 + b4) * h6 + c1, (s2 + b5) * h6 + c2,
                (s3 + f3) * h6 + c3, (s4 + f4) * h6 + c4, (s5 + f5) * h6 + c5,
            ])
    return new_state, out


def velocity_columns() -> list[list[float]]:
    """The compact tangent at the start: d v/d v0 = I (position rows 0)."""
    return [[0.0, 0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]


def zero_column() -> list[float]:
    return [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def state_jacobian(columns: list[list[float]]) -> list[float]:
    """d state/d x0, row-major 6×6 flat, from the three compact velocity columns."""
    c0, c1, c2 = columns[0], columns[1], columns[2]
    return [
        1.0, 0.0, 0.0, c0[0], c1[0], c2[0],
        0.0, 1.0, 0.0, c0[1], c1[1], c2[1],
        0.0, 0.0, 1.0, c0[2], c1[2], c2[2],
        0.0, 0.0, 0.0, c0[3], c1[3], c2[3],
        0.0, 0.0, 0.0, c0[4], c1[4], c2[4],
        0.0, 0.0, 0.0, c0[5], c1[5], c2[5],
    ]


def propagate(constants: Constants, x: list[float], dt: float, count: int) -> list[float]:
    """``count`` uniform RK4 steps over dt."""
    h = dt / count
    state = x
    for _ in range(count):
        state = rk4(constants, state, h)
    return state


def propagate_with_tangent(
    constants: Constants, x: list[float], dt: float, count: int, *, with_time: bool
) -> tuple[list[float], list[list[float]]]:
    """State and compact columns [v0 (3), drag, (time)] after ``count`` uniform steps over dt."""
    h = dt / count
    w = 1.0 / count
    columns = [*velocity_columns(), zero_column()]
    kinds = [PLAIN, PLAIN, PLAIN, DRAG]
    if with_time:
        columns.append(zero_column())
        kinds.append(TIME)
    state = x
    for _ in range(count):
        state, columns = rk4_tangent(constants, state, h, w, columns, kinds)
    return state, columns


def signed_distance(normal: Vector3, offset: float, s: list[float]) -> float:
    """``normal·p − offset`` in the order of ``factors.bounce._signed_distance``."""
    return ((s[0] * normal[0] + s[1] * normal[1]) + s[2] * normal[2]) - offset


def dot3(normal: Vector3, column: list[float], start: int) -> float:
    """``normal·column[start:start+3]`` in the order of ``factors.bounce._dot``."""
    return (column[start] * normal[0] + column[start + 1] * normal[1]) + column[start + 2] * normal[2]


def mat3_vec(matrix: Matrix3, column: list[float], start: int) -> list[float]:
    """``matrix @ column[start:start+3]`` in the order of ``factors.motion._apply_matrix``."""
    x, y, z = column[start], column[start + 1], column[start + 2]
    return [(row[0] * x + row[1] * y) + row[2] * z for row in matrix]


CONTACT_MEMO_SIZE = 4096
"""Located contacts remembered (the dict is emptied when full): a solver iteration locates the
contact of each bounce interval's start state for its schedule, its bounce factor and its
contact gap, and a rejected step comes back to the same states."""
_contacts: dict[tuple[float | int, ...], tuple[int, float, bool]] = {}


def locate_contact(
    constants: Constants, x: list[float], substep: float, count: int, normal: Vector3, offset: float
) -> tuple[int, float, bool]:
    """(substep index m, offset s in it, whether a real contact exists): ``bounce._locate_contact``.

    A pure function of its floats, so it is remembered (``CONTACT_MEMO_SIZE``).
    """
    key = (*constants, *x, substep, count, *normal, offset)
    known = _contacts.get(key)
    if known is None:
        known = _locate_contact(constants, x, substep, count, normal, offset)
        if len(_contacts) >= CONTACT_MEMO_SIZE:
            _contacts.clear()
        _contacts[key] = known
    return known


def _locate_contact(
    constants: Constants, x: list[float], substep: float, count: int, normal: Vector3, offset: float
) -> tuple[int, float, bool]:
    nodes = [x]
    for _ in range(count):
        nodes.append(rk4(constants, nodes[-1], substep))
    distance = [signed_distance(normal, offset, node) for node in nodes]
    for slot in range(count):
        if distance[slot] >= 0.0 and distance[slot + 1] < 0.0:
            return slot, solve_in_substep(constants, nodes[slot], substep, normal, offset,
                                          distance[slot], distance[slot + 1]), True
    approaching_at_end = dot3(normal, nodes[-1], 3) < 0.0
    if distance[0] >= 0.0 and approaching_at_end:
        return count - 1, substep, False
    return 0, 0.0, False


def solve_in_substep(
    constants: Constants,
    start: list[float],
    substep: float,
    normal: Vector3,
    offset: float,
    distance_start: float,
    distance_end: float,
) -> float:
    """Safeguarded Newton for s in [0, h]: ``bounce._solve_in_substep`` for one row."""
    low = 0.0
    high = substep
    step = substep * distance_start / (distance_start - distance_end)
    for _ in range(NEWTON_MAX_ITERATIONS):
        state, (time_column,) = rk4_tangent(constants, start, step, 1.0, [zero_column()], [TIME])
        distance = signed_distance(normal, offset, state)
        rate = dot3(normal, time_column, 0)
        if distance > 0.0:
            low = step
        if distance < 0.0:
            high = step
        newton = step - distance / rate if rate != 0.0 else nan
        if distance == 0.0:
            following = step
        elif isfinite(newton) and low <= newton <= high:
            following = newton
        else:
            following = 0.5 * (low + high)
        change = abs(following - step)
        step = following
        if change <= NEWTON_STEP_TOLERANCE:
            break
    return step


def bounce(
    constants: Constants,
    x: list[float],
    substep: float,
    count: int,
    plane: PlaneData,
    restitution: float,
    friction: float,
    *,
    with_jacobians: bool,
) -> tuple[list[float], ...]:
    """The bounce map for one row: ``bounce._bounce`` with the tangent of ``motion.integrate_steps``.

    Returns (state,) or (state, d state/d x0 row-major flat, d/d restitution, d/d friction, d/d drag).
    """
    normal, offset = plane.normal, plane.offset
    slot, before, found = locate_contact(constants, x, substep, count, normal, offset)
    keep = 1.0 - friction
    reflection = [
        [-restitution * normal_row[j] + keep * tangent_row[j] for j in range(3)]
        for normal_row, tangent_row in zip(plane.normal_part, plane.tangent_part, strict=True)
    ]
    state = x
    columns = [*velocity_columns(), zero_column(), zero_column()]
    kinds = [PLAIN, PLAIN, PLAIN, DRAG, TIME]
    contact_columns = columns
    for index in range(count + 1):
        if index == slot:
            step, weight = before, 1.0
        elif index == slot + 1:
            step, weight = substep - before, -1.0
        else:
            step, weight = substep, 0.0
        if with_jacobians:
            state, columns = rk4_tangent(constants, state, step, weight, columns, kinds)
        else:
            state = rk4(constants, state, step)
        if index != slot:
            continue
        velocity = state
        state = state[:3] + mat3_vec(reflection, velocity, 3)
        if with_jacobians:
            contact_columns = columns
            columns = [column[:3] + mat3_vec(reflection, column, 3) for column in columns]
            # Before the reflection nothing depends on restitution or friction (zero columns).
            columns.append([0.0, 0.0, 0.0, *mat3_vec(plane.d_restitution, velocity, 3)])
            columns.append([0.0, 0.0, 0.0, *mat3_vec(plane.d_friction, velocity, 3)])
            kinds = [*kinds, PLAIN, PLAIN]
    if not with_jacobians:
        return (state,)
    # Implicit function theorem on c(x, τ) = n·p(x, τ) − offset = 0 at the contact.
    approach_rate = dot3(normal, contact_columns[4], 0)
    inverse_rate = -1.0 / approach_rate if found and approach_rate != 0.0 else 0.0
    contact = [normal[0], normal[1], normal[2], *(dot3(normal, contact_columns[j], 0) for j in range(3))]
    d_tau_d_state = [inverse_rate * value for value in contact]
    d_tau_d_drag = inverse_rate * dot3(normal, contact_columns[3], 0)
    d_next_d_tau = columns[4]
    jacobian = state_jacobian(columns)
    d_state = [jacobian[6 * i + j] + d_next_d_tau[i] * d_tau_d_state[j] for i in range(6) for j in range(6)]
    d_drag = [columns[3][i] + d_next_d_tau[i] * d_tau_d_drag for i in range(6)]
    return state, d_state, columns[5], columns[6], d_drag
