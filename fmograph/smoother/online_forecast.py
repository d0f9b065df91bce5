"""The online smoother's per-frame forecast: :func:`forecast.forecast_states`' numbers, cheaply.

``forecast_states`` runs the filter's ``predict`` once per step (its plane test, motion step and
covariance product each a call of its own), every frame.  Here the whole forecast is one
compiled call (:mod:`fmograph.smoother.compiled.forecast`): the mean with the same RK4 and
bounce arithmetic (the same bits), a step whose RK4 nodes go through a plane decided by the
same contact search, and the covariances to rounding.  A ball resting on the floor rolls
(``forecast.rolling_transition`` every step) the same way.  A 0.2 s forecast at 60 fps: 114 µs
without a bounce and ~190 µs with one in Python floats and small numpy calls (session 23's
code), ~11–14 µs compiled (scratch, a 60 s rally stream's forecasts).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factors._batch import single_substep_count
from factors.bounce import ContactPlane
from factors.motion import BallisticModel
from fmograph.smoother.compiled import forecast as compiled_forecast
from fmograph.smoother.compiled.motion import rolling_constants
from fmograph.smoother.filter import NO_PLANE, Surfaces
from fmograph.smoother.forecast import Forecast, resting_on, rolling_noise
from fmograph.smoother.graph import rolling_plane
from fmograph.smoother.options import SmootherOptions


@dataclass(frozen=True)
class FastForecaster:
    """Forecasts from one model and set of surfaces (what a stream's frames share)."""

    model: BallisticModel
    surfaces: Surfaces
    options: SmootherOptions
    _constants: np.ndarray = field(init=False, repr=False)  # gravity (3) and drag k
    _floor: ContactPlane | None = field(init=False, repr=False)  # the plane a ball may roll on
    # For compiled_forecast.forecast_path: per plane its bounce parts, restitution and friction, and
    # the options' bounce σs.
    _parts: np.ndarray = field(init=False, repr=False)
    _restitution: np.ndarray = field(init=False, repr=False)
    _friction: np.ndarray = field(init=False, repr=False)
    _bounce_sigmas: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        constants = [*self.model.gravity.tolist(), float(self.model.drag)]
        object.__setattr__(self, "_constants", np.array(constants))
        geometry = self.surfaces.bounce_geometry
        object.__setattr__(self, "_parts", np.array([parts for _, _, parts in geometry]).reshape(-1, 4, 3, 3))
        object.__setattr__(self, "_restitution", np.asarray(self.surfaces.restitution, dtype=float))
        object.__setattr__(self, "_friction", np.asarray(self.surfaces.friction, dtype=float))
        options = self.options
        sigmas = [options.bounce_velocity_sigma, options.bounce_velocity_sigma_relative,
                  options.restitution_sigma**2, options.friction_sigma**2]  # fmt: skip
        object.__setattr__(self, "_bounce_sigmas", np.array(sigmas, dtype=float))
        floor = rolling_plane(self.surfaces, self.model.gravity)
        object.__setattr__(self, "_floor", None if floor == NO_PLANE else self.surfaces.planes[floor])

    def __call__(
        self, state: np.ndarray, covariance: np.ndarray, t0: float, horizon: float, step: float
    ) -> Forecast:
        """As ``forecast_states(model, surfaces, state, covariance, t0, horizon, step, options)``."""
        steps = int(np.floor(horizon / step + 1e-9))
        if self._floor is not None and resting_on(self._floor, state) and steps > 0:
            return self._rolling(state, covariance, t0, steps, step)
        planes, extents, has_extent = self.surfaces.contact_arrays
        states, covariances, entered = compiled_forecast.forecast_path(
            self._constants,
            self.model.max_step,
            planes,
            extents,
            has_extent,
            self._parts,
            self._restitution,
            self._friction,
            self.model.Q(step),
            self._bounce_sigmas,
            np.array(state, dtype=float),
            np.asarray(covariance, dtype=float),
            step,
            single_substep_count(step, self.model.max_step),
            steps,
        )
        return Forecast(t=t0 + step * np.arange(1, steps + 1), state=states, covariance=covariances,
                        bounce_plane=entered)  # fmt: skip

    def _rolling(
        self, state: np.ndarray, covariance: np.ndarray, t0: float, steps: int, step: float
    ) -> Forecast:
        """``forecast_states``' rolling branch (``forecast.rolling_transition`` every step), compiled."""
        floor = self._floor
        assert floor is not None
        states, covariances = compiled_forecast.rolling_path(
            rolling_constants(self.model, floor),
            floor.normal,
            floor.offset,
            rolling_noise(self.model, floor, step),
            np.array(state, dtype=float),
            np.asarray(covariance, dtype=float),
            step,
            single_substep_count(step, self.model.max_step),
            steps,
        )
        return Forecast(t=t0 + step * np.arange(1, steps + 1), state=states, covariance=covariances,
                        bounce_plane=np.full(steps, NO_PLANE))  # fmt: skip
