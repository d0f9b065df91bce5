"""The online smoother's per-frame forecast: :func:`forecast.forecast_states`' numbers, cheaply.

``forecast_states`` runs the filter's ``predict`` once per step, and each of those carries the
RK4 map's forward-mode tangent through the stages in Python floats (~30 µs a step, ~0.4 ms for
a 0.2 s forecast at 60 fps), every frame.  Here the mean goes step by step without a tangent
(the same plain-float RK4, so the same bits), and the Jacobians of all bounce-free steps are
formed afterwards in one vectorised pass from their stage velocities: the same derivative of
the same discrete map, only summed in another order (it agrees to rounding).  A step whose RK4
nodes cross a plane goes through ``first_contact`` and, for a bounce, ``predict``'s bounce branch.
A ball resting on the floor rolls (``forecast.rolling_transition`` every step) the same way: the
mean in plain floats, the Jacobians in one pass (a 0.2 s rolling forecast 1.47 → 0.43 ms median
over a 30 s rally stream's rolling frames, scratch).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factors import _single
from factors._batch import single_substep_count
from factors.bounce import ContactPlane
from factors.motion import BallisticModel
from factors.rolling import rolling_model
from fmograph.smoother.filter import NO_PLANE, Surfaces, bounce_transition, first_contact
from fmograph.smoother.forecast import Forecast, along_plane, resting_on, rolling_noise
from fmograph.smoother.graph import rolling_plane
from fmograph.smoother.options import SmootherOptions

_IDENTITY3 = np.eye(3)


@dataclass(frozen=True)
class FastForecaster:
    """Forecasts from one model and set of surfaces (what a stream's frames share)."""

    model: BallisticModel
    surfaces: Surfaces
    options: SmootherOptions
    _constants: tuple[float, float, float, float] = field(init=False, repr=False)
    # Each plane as (normal (3), offset) in plain floats: the crossing test runs on every RK4 node.
    _planes: tuple[tuple[float, float, float, float], ...] = field(init=False, repr=False)
    _floor: ContactPlane | None = field(init=False, repr=False)  # the plane a ball may roll on

    def __post_init__(self) -> None:
        gravity = self.model.gravity.tolist()
        object.__setattr__(self, "_constants", (*gravity, float(self.model.drag)))
        planes = tuple((*map(float, p.normal), float(p.offset)) for p in self.surfaces.planes)
        object.__setattr__(self, "_planes", planes)
        floor = rolling_plane(self.surfaces, self.model.gravity)
        object.__setattr__(self, "_floor", None if floor == NO_PLANE else self.surfaces.planes[floor])

    def __call__(
        self, state: np.ndarray, covariance: np.ndarray, t0: float, horizon: float, step: float
    ) -> Forecast:
        """As ``forecast_states(model, surfaces, state, covariance, t0, horizon, step, options)``."""
        steps = int(np.floor(horizon / step + 1e-9))
        if self._floor is not None and resting_on(self._floor, state) and steps > 0:
            return self._rolling(state, covariance, t0, steps, step)
        states = np.empty((steps, 6))
        transitions = np.empty((steps, 6, 6))
        noises = np.empty((steps, 6, 6))
        planes = np.full(steps, NO_PLANE)
        substeps = single_substep_count(step, self.model.max_step)
        h = step / substeps
        x = np.asarray(state, dtype=float).tolist()
        plain: list[int] = []  # bounce-free steps, their Jacobians formed together afterwards
        starts: list[list[float]] = []  # their RK4 substeps' start states
        first = 0
        while first < steps:
            # The path without a bounce, step by step, up to the first step with a real contact
            # (there the path changes, and the rest is computed from the bounce on).
            nodes = [x]
            bounce_step, plane = steps, NO_PLANE
            distances = self._distances(x)
            for offset in range(steps - first):
                crossed: set[int] = set()
                for _ in range(substeps):
                    nodes.append(_single.rk4(self._constants, nodes[-1], h))
                    following = self._distances(nodes[-1])
                    crossed.update(self._crossed(distances, following))
                    distances = following
                if not crossed:
                    continue
                # One plane crossed: contact_time finds its contact at that sign change, so it is
                # first_contact's answer (unless the plane has edges the contact may lie beyond);
                # at a corner first_contact decides which comes first.
                start = nodes[offset * substeps]
                single = next(iter(crossed)) if len(crossed) == 1 else NO_PLANE
                plane = (
                    single
                    if single != NO_PLANE and self.surfaces.planes[single].extent is None
                    else first_contact(self.model, self.surfaces, np.array(start), step)[0]
                )
                if plane != NO_PLANE:
                    bounce_step = first + offset
                    break
            plain_steps = bounce_step - first
            starts += nodes[: plain_steps * substeps]
            plain += range(first, bounce_step)
            if plain_steps:
                states[first:bounce_step] = nodes[substeps : (plain_steps + 1) * substeps : substeps]
            if bounce_step == steps:
                break
            start = np.array(nodes[plain_steps * substeps])
            states[bounce_step], transitions[bounce_step], noises[bounce_step] = self._bounce_step(
                start, step, plane
            )
            planes[bounce_step] = plane
            x = states[bounce_step].tolist()
            first = bounce_step + 1
        if plain:
            jacobians = rk4_transitions(np.array(starts)[:, 3:], h, self._constants)
            transitions[plain] = _chain(jacobians.reshape(len(plain), substeps, 6, 6))
            noises[plain] = self.model.Q(step)
        covariances = np.empty((steps, 6, 6))
        P = np.asarray(covariance, dtype=float)
        for i in range(steps):
            F = transitions[i]
            P = F @ P @ F.T + noises[i]
            covariances[i] = P
        # predict symmetrises every step; once at the end agrees with it to rounding.
        covariances = 0.5 * (covariances + covariances.transpose(0, 2, 1))
        return Forecast(t=t0 + step * np.arange(1, steps + 1), state=states, covariance=covariances,
                        bounce_plane=planes)  # fmt: skip

    def _rolling(
        self, state: np.ndarray, covariance: np.ndarray, t0: float, steps: int, step: float
    ) -> Forecast:
        """``forecast_states``' rolling branch (``forecast.rolling_transition`` every step): the
        mean step by step in plain floats, the Jacobians in one vectorised pass afterwards."""
        floor = self._floor
        assert floor is not None
        normal, offset = floor.normal, float(floor.offset)
        rolling = rolling_model(self.model, floor)
        constants = (*rolling.gravity.tolist(), float(rolling.drag))
        substeps = single_substep_count(step, self.model.max_step)
        h = step / substeps
        states = np.empty((steps, 6))
        starts: list[list[float]] = []
        x = np.asarray(state, dtype=float).tolist()
        for i in range(steps):
            for _ in range(substeps):
                starts.append(x)
                x = _single.rk4(constants, x, h)
            moved = np.array(x)
            moved[:3] -= (float(moved[:3] @ normal) - offset) * normal
            moved[3:] -= float(moved[3:] @ normal) * normal
            states[i] = moved
            x = moved.tolist()
        jacobians = rk4_transitions(np.array(starts)[:, 3:], h, constants)
        transitions = along_plane(floor) @ _chain(jacobians.reshape(steps, substeps, 6, 6))
        noise = rolling_noise(self.model, floor, step)
        covariances = np.empty((steps, 6, 6))
        P = np.asarray(covariance, dtype=float)
        for i in range(steps):
            P = transitions[i] @ P @ transitions[i].T + noise
            P = 0.5 * (P + P.T)
            covariances[i] = P
        return Forecast(t=t0 + step * np.arange(1, steps + 1), state=states, covariance=covariances,
                        bounce_plane=np.full(steps, NO_PLANE))  # fmt: skip

    def _bounce_step(self, x: np.ndarray, dt: float, plane: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """predict's bounce branch: (state after dt, its Jacobian, the step's process noise)."""
        return bounce_transition(self.model, self.surfaces, x, dt, plane, self.options)

    def _distances(self, node: list[float]) -> list[float]:
        """The node's signed distance from each plane (in ``factors._single.signed_distance``'s order)."""
        px, py, pz = node[0], node[1], node[2]
        return [((px * nx + py * ny) + pz * nz) - offset for nx, ny, nz, offset in self._planes]

    @staticmethod
    def _crossed(before: list[float], after: list[float]) -> list[int]:
        """The planes a substep goes through from in front to behind.

        ``contact_time`` finds a contact only at such a sign change (its bracket), so a step
        without one has no bounce.
        """
        return [plane for plane, (a, b) in enumerate(zip(before, after, strict=True)) if a >= 0.0 and b < 0.0]


def rk4_transitions(
    velocities: np.ndarray, h: float, constants: tuple[float, float, float, float]
) -> np.ndarray:
    """(N, 6, 6) Jacobians d x_next/d x of one RK4 step of size h from states with these (N, 3)
    velocities, under a = g − k|v|v (``constants`` = g (3), k).  The rates depend on the velocity
    alone, so d v_next/d p = 0 and d p_next/d p = I; with D = ∂a/∂v = −k(|v|I + v vᵀ/|v|) at
    each stage point, the stage tangents are those of :func:`factors._single.rk4_tangent`."""
    count = velocities.shape[0]
    gravity, drag = np.array(constants[:3]), constants[3]
    half = 0.5 * h
    stages = np.empty((4, count, 3))  # the four stage velocities
    stages[0] = velocities
    speeds = np.empty((4, count, 1))
    for index, scale in ((1, half), (2, half), (3, h)):
        previous = stages[index - 1]
        speeds[index - 1] = np.sqrt(np.einsum("ij,ij->i", previous, previous))[:, None]
        stages[index] = velocities + scale * (gravity - drag * speeds[index - 1] * previous)
    speeds[3] = np.sqrt(np.einsum("ij,ij->i", stages[3], stages[3]))[:, None]
    unit = stages / np.where(speeds > 0, speeds, 1.0)
    d1, d2, d3, d4 = (-drag * speeds[:, :, :, None]) * (_IDENTITY3 + unit[..., :, None] * unit[..., None, :])
    d_r = _IDENTITY3 + half * d1  # d(stage-2 velocity)/d v0
    d_a2 = d2 @ d_r
    d_t = _IDENTITY3 + half * d_a2
    d_a3 = d3 @ d_t
    d_z = _IDENTITY3 + h * d_a3
    d_a4 = d4 @ d_z
    out = np.zeros((count, 6, 6))
    out[:, :3, :3] = _IDENTITY3
    out[:, :3, 3:] = (h / 6.0) * (_IDENTITY3 + 2.0 * d_r + 2.0 * d_t + d_z)
    out[:, 3:, 3:] = _IDENTITY3 + (h / 6.0) * (d1 + 2.0 * d_a2 + 2.0 * d_a3 + d_a4)
    return out


def _chain(substep_transitions: np.ndarray) -> np.ndarray:
    """(N, S, 6, 6) substep Jacobians → (N, 6, 6) step Jacobians (later substeps on the left)."""
    if substep_transitions.shape[1] == 1:
        return substep_transitions[:, 0]
    out = substep_transitions[:, 0]
    for index in range(1, substep_transitions.shape[1]):
        out = substep_transitions[:, index] @ out
    return out
