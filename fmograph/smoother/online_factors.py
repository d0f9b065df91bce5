"""The online window's motion, bounce and camera factors, with their linearisation memoised.

They are the factors of :mod:`factors.gtsam_adapters` (the same numpy residuals and Jacobians,
the same noise models), as ``gtsam.CustomFactor`` objects whose error function keeps its last
result and returns it again while its variables have not moved.  ISAM2 re-linearises every
factor of the window when it re-eliminates most of it (a batch step after a bounce factor or a
marginalisation re-orders the Bayes tree), nearly all of them at the very points they were
last linearised at; each such call is a Python callback that re-runs the RK4 propagation with
its Jacobians (~40 µs), and a window holds some sixty of them.  A repeat costs a few µs.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import gtsam
import numpy as np

from factors.bounce import ContactPlane, propagate_bounce_with_jacobians
from factors.gtsam_adapters import measurement_noise
from factors.measurement import PinholeRig, pixel_depth_residual, pixel_residual
from factors.motion import STATE_DIM, BallisticModel

# d r/d x_j of r = x_j − f(x_i); GTSAM copies the Jacobians it is given, so one is shared.
_IDENTITY = np.eye(STATE_DIM)
_IDENTITY.setflags(write=False)

Linearisation = tuple[np.ndarray, list[np.ndarray]]  # (unwhitened residual, one Jacobian per key)


class _Memoised:
    """A CustomFactor error function that re-uses its last linearisation at unchanged values."""

    __slots__ = ("_latest", "_linearise")

    def __init__(self, linearise: Callable[[list[np.ndarray]], Linearisation]) -> None:
        self._linearise = linearise
        # (the variables' bytes, their linearisation): one tuple, swapped whole.
        self._latest: tuple[bytes, Linearisation] | None = None

    def __call__(
        self, this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[np.ndarray] | None
    ) -> np.ndarray:
        keys = this.keys()
        variables = [values.atVector(key) for key in keys]
        stamp = b"".join(variable.tobytes() for variable in variables)
        latest = self._latest
        if latest is None or latest[0] != stamp:
            latest = (stamp, self._linearise(variables))
            self._latest = latest
        residual, derivatives = latest[1]
        if jacobians is not None:
            for index, derivative in enumerate(derivatives):
                jacobians[index] = derivative
        return residual


def motion_factor(key_i: int, key_j: int, model: BallisticModel, dt: float) -> gtsam.CustomFactor:
    """``gtsam_adapters.motion_factor(key_i, key_j, model, dt)``, memoised."""

    def linearise(variables: list[np.ndarray]) -> Linearisation:
        predicted, d_state, _ = model.propagate_with_jacobians(variables[0], dt)
        return variables[1] - predicted, [-d_state, _IDENTITY]

    return gtsam.CustomFactor(process_noise(model, float(dt)), [key_i, key_j], _Memoised(linearise))


def bounce_factor(
    key_i: int,
    key_j: int,
    key_surface: int,
    model: BallisticModel,
    dt: float,
    plane: ContactPlane,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """``gtsam_adapters.bounce_factor`` (surface variable [restitution, friction]), memoised."""

    def linearise(variables: list[np.ndarray]) -> Linearisation:
        x_i, x_j, surface = variables
        restitution, friction = surface.tolist()
        predicted, d_state, d_e, d_mu, _ = propagate_bounce_with_jacobians(
            model, x_i, dt, plane, restitution, friction
        )
        return x_j - predicted, [-d_state, _IDENTITY, -np.stack([d_e, d_mu], axis=1)]

    return gtsam.CustomFactor(noise, [key_i, key_j, key_surface], _Memoised(linearise))


def camera_factor(key: int, rig: PinholeRig, measured: np.ndarray, sigmas: np.ndarray) -> gtsam.CustomFactor:
    """``gtsam_adapters.pixel_depth_factor`` (3 rows) or ``pixel_factor`` (2 rows), memoised."""
    observed = np.asarray(measured, dtype=np.float64).reshape(-1)
    residual_of = pixel_depth_residual if observed.shape == (3,) else pixel_residual

    def linearise(variables: list[np.ndarray]) -> Linearisation:
        residual, jacobian = residual_of(rig, variables[0], observed)
        return residual, [jacobian]

    noise = measurement_noise(sigmas, observed.shape[0])
    return gtsam.CustomFactor(noise, [key], _Memoised(linearise))


def process_noise(model: BallisticModel, dt: float) -> gtsam.noiseModel.Base:
    """Gaussian.Covariance(model.Q(dt)), shared by the intervals of one frame period (Q depends
    on the spectral density and dt only)."""
    return _process_noise(float(model.accel_psd), dt)


@lru_cache(maxsize=64)
def _process_noise(accel_psd: float, dt: float) -> gtsam.noiseModel.Base:
    # Building the noise model (a Cholesky factor) costs more than a motion factor's linearisation.
    model = BallisticModel(gravity=np.zeros(3), accel_psd=accel_psd)
    return gtsam.noiseModel.Gaussian.Covariance(model.Q(dt))
