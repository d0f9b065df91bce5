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
from fmograph.smoother.filter import NO_PLANE, Surfaces, bounce_sigmas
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

    def __post_init__(self) -> None:
        constants = [*self.model.gravity.tolist(), float(self.model.drag)]
        object.__setattr__(self, "_constants", np.array(constants))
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
            self.surfaces.bounce_parts,
            *self.surfaces.coefficients,
            self.model.Q(step),
            bounce_sigmas(self.options),
            np.array(state, dtype=float, order="C"),
            np.array(covariance, dtype=float, order="C"),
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
            np.array(state, dtype=float, order="C"),
            np.array(covariance, dtype=float, order="C"),
            step,
            single_substep_count(step, self.model.max_step),
            steps,
        )
        return Forecast(t=t0 + step * np.arange(1, steps + 1), state=states, covariance=covariances,
                        bounce_plane=np.full(steps, NO_PLANE))  # fmt: skip
