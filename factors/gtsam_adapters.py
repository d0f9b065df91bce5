"""Thin GTSAM adapters: the numpy residuals of this package as ``gtsam.CustomFactor`` objects.

Variables: a ball state is a length-6 Vector ``[x, y, z, vx, vy, vz]`` (e.g. under
``gtsam.symbol('x', k)``); a plane's surface parameters are one Vector2 ``[restitution,
friction]``; the drag k, when it is estimated, is a Vector1.  The error functions call the
same numpy code the batch smoother uses (batch of one), so a GTSAM graph and the smoother agree.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from functools import lru_cache, partial

import gtsam
import numpy as np

from factors.bounce import ContactPlane, propagate_bounce, propagate_bounce_with_jacobians
from factors.measurement import PinholeRig, pixel_depth_residual, pixel_residual
from factors.motion import STATE_DIM, BallisticModel
from factors.residuals import contact_gap_residual, hit_residual, lifted_motion_residual, rolling_residual
from factors.rolling import rolling_covariance

# Usual 95 %-efficiency tuning constants of the M-estimators (in units of σ).
DEFAULT_ROBUST_K = {"huber": 1.345, "cauchy": 2.3849}

JacobianList = list[np.ndarray] | None

# d r/d x_j of the motion and bounce residuals r = x_j − f(x_i); GTSAM copies it, so one is shared.
_IDENTITY = np.eye(STATE_DIM)
_IDENTITY.setflags(write=False)


class _DragModels:
    """The model with the drag read from the graph, rebuilt only when that value changes.

    GTSAM evaluates a factor several times at the same values (error, then linearize), and
    ``dataclasses.replace`` costs more than the propagation itself.
    """

    def __init__(self, model: BallisticModel) -> None:
        self.latest = (model.drag, model)  # one tuple, swapped whole: safe if GTSAM calls from threads

    def at(self, values: gtsam.Values, key: int) -> BallisticModel:
        drag = float(values.atVector(key)[0])
        latest_drag, model = self.latest
        if drag != latest_drag:
            model = replace(model, drag=drag)
            self.latest = (drag, model)
        return model


class _Memoised:
    """An error function that re-uses its last result while its variables have not moved.

    ISAM2 re-linearises every factor of a window when it re-eliminates most of it, nearly all
    at the very points they were last linearised at; each is a Python callback re-running the
    RK4 propagation with its Jacobians (~40 µs).  A repeat costs a few µs.
    """

    __slots__ = ("_error", "_latest")

    def __init__(self, error: Callable[[gtsam.CustomFactor, gtsam.Values, JacobianList], np.ndarray]) -> None:
        self._error = error
        # (the variables' bytes, residual, Jacobians): one tuple, swapped whole.
        self._latest: tuple[bytes, np.ndarray, list[np.ndarray]] | None = None

    def __call__(self, this: gtsam.CustomFactor, values: gtsam.Values, jacobians: JacobianList) -> np.ndarray:
        keys = this.keys()
        stamp = b"".join(values.atVector(key).tobytes() for key in keys)
        latest = self._latest
        if latest is None or latest[0] != stamp:
            derivatives: list[np.ndarray] = [np.empty(0)] * len(keys)  # each filled by the error
            latest = (stamp, self._error(this, values, derivatives), derivatives)
            self._latest = latest
        if jacobians is not None:
            for index, derivative in enumerate(latest[2]):
                jacobians[index] = derivative
        return latest[1]


def _custom(
    noise: gtsam.noiseModel.Base, keys: list[int], error: Callable[..., np.ndarray], memoise: bool
) -> gtsam.CustomFactor:
    return gtsam.CustomFactor(noise, keys, _Memoised(error) if memoise else error)


def motion_factor(
    key_i: int,
    key_j: int,
    model: BallisticModel,
    dt: float,
    noise: gtsam.noiseModel.Base | None = None,
    *,
    key_drag: int | None = None,
    memoise: bool = False,
    propagate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
) -> gtsam.CustomFactor:
    """Ballistic motion from state i to state j over dt: r = x_j − propagate(x_i, dt).

    ``noise`` defaults to Gaussian.Covariance(model.Q(dt)); with ``key_drag`` the drag is read
    from that Vector1 variable instead of ``model.drag``; ``memoise`` re-uses the last
    linearisation while the variables stay put (for incremental smoothers, see ``_Memoised``).
    ``propagate``: x_i → (x_next, d x_next/d x_i), the model's map over dt in place of
    ``model.propagate_with_jacobians`` (a compiled copy of it, say); not with ``key_drag``.
    """
    if noise is None:
        noise = _process_noise(model, dt)
    if propagate is not None:
        if key_drag is not None:
            raise ValueError("a supplied propagate has no drag derivative: not with key_drag")
        return _custom(noise, [key_i, key_j], partial(_supplied_motion_error, propagate), memoise)
    keys = [key_i, key_j] if key_drag is None else [key_i, key_j, key_drag]
    drag_models = None if key_drag is None else _DragModels(model)
    return _custom(noise, keys, partial(_motion_error, model, float(dt), drag_models), memoise)


def lifted_motion_factor(
    key_i: int,
    key_j: int,
    key_lift: int,
    model: BallisticModel,
    dt: float,
    noise: gtsam.noiseModel.Base | None = None,
) -> gtsam.CustomFactor:
    """Motion with a spin lift (Vector3 ``s`` under ``key_lift``, :mod:`factors.magnus`):
    r = x_j − propagate(x_i, dt) − Δ_lift.  One lift variable is shared by the factors of a
    flight piece; give it a prior (e.g. ``gtsam.PriorFactorVector`` around 0)."""
    if noise is None:
        noise = _process_noise(model, dt)
    error = partial(_lifted_motion_error, model, float(dt))
    return gtsam.CustomFactor(noise, [key_i, key_j, key_lift], error)


def bounce_factor(
    key_i: int,
    key_j: int,
    key_surface: int,
    model: BallisticModel,
    dt: float,
    plane: ContactPlane,
    noise: gtsam.noiseModel.Base,
    *,
    key_drag: int | None = None,
    memoise: bool = False,
    propagate: Callable[[np.ndarray, float, float], tuple[np.ndarray, ...]] | None = None,
) -> gtsam.CustomFactor:
    """A bounce on ``plane`` between states i and j; the surface variable is [restitution, friction].

    ``propagate``: (x_i, e, μ) → (x_next, d/d x_i, d/d e, d/d μ), the bounce map over dt in place
    of ``propagate_bounce_with_jacobians`` (a compiled copy of it, say); not with ``key_drag``.
    """
    if propagate is not None:
        if key_drag is not None:
            raise ValueError("a supplied propagate has no drag derivative: not with key_drag")
        keys = [key_i, key_j, key_surface]
        return _custom(noise, keys, partial(_supplied_bounce_error, propagate), memoise)
    keys = [key_i, key_j, key_surface] if key_drag is None else [key_i, key_j, key_surface, key_drag]
    drag_models = None if key_drag is None else _DragModels(model)
    return _custom(noise, keys, partial(_bounce_error, model, float(dt), plane, drag_models), memoise)


def rolling_factor(
    key_i: int,
    key_j: int,
    model: BallisticModel,
    dt: float,
    plane: ContactPlane,
    contact_sigma: float,
    normal_speed_sigma: float,
    *,
    memoise: bool = False,
    residual_of: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, ...]] | None = None,
) -> gtsam.CustomFactor:
    """Rolling along ``plane`` from state i to state j (:mod:`factors.rolling`): motion under
    gravity's tangential part along the plane, state j held on it (σ in metres and m/s; the
    white acceleration along the plane is ``model.accel_psd``'s).  ``residual_of``: (x_i, x_j) →
    (r, d r/d x_i, d r/d x_j) in place of ``rolling_residual`` (a compiled copy of it, say)."""
    covariance = rolling_covariance(model, float(dt), float(contact_sigma), float(normal_speed_sigma))
    noise = gtsam.noiseModel.Gaussian.Covariance(covariance)
    if residual_of is None:
        residual_of = partial(rolling_residual, model, dt=float(dt), plane=plane)
    return _custom(noise, [key_i, key_j], partial(_pair_error, residual_of), memoise)


def contact_gap_factor(
    key_i: int, model: BallisticModel, dt: float, plane: ContactPlane, sigma: float
) -> gtsam.CustomFactor:
    """With a bounce factor from state i: its interval's path must meet ``plane`` (σ in metres)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
    return gtsam.CustomFactor(noise, [key_i], partial(_contact_gap_error, model, float(dt), plane))


def hit_factor(key_i: int, key_j: int, dt: float, sigma: float) -> gtsam.CustomFactor:
    """A racquet hit: position continuous, velocity free (isotropic position σ in metres)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(3, float(sigma))
    residual_of = partial(hit_residual, dt=float(dt))
    return gtsam.CustomFactor(noise, [key_i, key_j], partial(_pair_error, residual_of))


def pixel_depth_factor(
    key: int,
    rig: PinholeRig,
    measured: np.ndarray,
    sigmas: np.ndarray,
    robust: str | None = None,
    robust_k: float | None = None,
    memoise: bool = False,
    residual_of: Callable[[PinholeRig, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
) -> gtsam.CustomFactor:
    """A detection [u, v, surface depth] of the state under ``key`` (σ in px, px, m).

    ``residual_of``: (rig, x, measured) → (residual, d residual/d x) for one state, in place of
    ``pixel_depth_residual`` (a compiled copy of it, say).
    """
    observed = _vector(measured, 3, "measured")
    noise = measurement_noise(sigmas, 3, robust, robust_k)
    error = partial(_camera_error, residual_of or pixel_depth_residual, rig, observed)
    return _custom(noise, [key], error, memoise)


def pixel_factor(
    key: int,
    rig: PinholeRig,
    measured: np.ndarray,
    sigmas: np.ndarray,
    robust: str | None = None,
    robust_k: float | None = None,
    memoise: bool = False,
    residual_of: Callable[[PinholeRig, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
) -> gtsam.CustomFactor:
    """A detection [u, v] without depth (``residual_of`` as ``pixel_depth_factor``'s)."""
    observed = _vector(measured, 2, "measured")
    noise = measurement_noise(sigmas, 2, robust, robust_k)
    error = partial(_camera_error, residual_of or pixel_residual, rig, observed)
    return _custom(noise, [key], error, memoise)


def state_prior(key: int, mean: np.ndarray, covariance: np.ndarray) -> gtsam.PriorFactorVector:
    """A Gaussian prior on a state (built-in PriorFactorVector)."""
    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=np.float64).reshape(6, 6))
    return gtsam.PriorFactorVector(key, _vector(mean, STATE_DIM, "mean"), noise)


def surface_prior(
    key: int, restitution: float, friction: float, sigmas: np.ndarray
) -> gtsam.PriorFactorVector:
    """A prior on a surface variable [restitution, friction] with σ (2,)."""
    noise = gtsam.noiseModel.Diagonal.Sigmas(_vector(sigmas, 2, "sigmas"))
    return gtsam.PriorFactorVector(key, np.array([restitution, friction], dtype=np.float64), noise)


def measurement_noise(
    sigmas: np.ndarray, dim: int, robust: str | None = None, robust_k: float | None = None
) -> gtsam.noiseModel.Base:
    """Diagonal noise with σ, optionally wrapped in a Huber or Cauchy M-estimator."""
    base = gtsam.noiseModel.Diagonal.Sigmas(_vector(sigmas, dim, "sigmas"))
    if robust is None:
        return base
    kind = robust.lower()
    if kind not in DEFAULT_ROBUST_K:
        raise ValueError(f"robust must be None, 'huber' or 'cauchy', got {robust!r}")
    k = DEFAULT_ROBUST_K[kind] if robust_k is None else float(robust_k)
    estimator = (gtsam.noiseModel.mEstimator.Huber if kind == "huber" else gtsam.noiseModel.mEstimator.Cauchy)
    return gtsam.noiseModel.Robust.Create(estimator.Create(k), base)


def _process_noise(model: BallisticModel, dt: float) -> gtsam.noiseModel.Base:
    if dt == 0:
        raise ValueError("a motion factor over dt = 0 has no process noise: pass noise explicitly")
    return _process_noise_model(float(model.accel_psd), float(dt))


@lru_cache(maxsize=64)
def _process_noise_model(accel_psd: float, dt: float) -> gtsam.noiseModel.Base:
    # Q depends on the spectral density and dt only, and building the noise model (a Cholesky
    # factor) costs more than a motion factor's linearisation: the intervals of one frame
    # period share it.
    covariance = BallisticModel(gravity=np.zeros(3), accel_psd=accel_psd).Q(dt)
    return gtsam.noiseModel.Gaussian.Covariance(covariance)


def _vector(values: np.ndarray, dim: int, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.shape != (dim,):
        raise ValueError(f"{name} must have {dim} entries, got {array.shape}")
    return array


def _motion_error(
    model: BallisticModel,
    dt: float,
    drag_models: _DragModels | None,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: JacobianList,
) -> np.ndarray:
    # residuals.motion_residual for one pair, without its batch-shape handling (same arithmetic).
    keys = this.keys()
    x_i = values.atVector(keys[0])
    x_j = values.atVector(keys[1])
    if drag_models is not None:
        model = drag_models.at(values, keys[2])
    if jacobians is None:
        return x_j - model.propagate(x_i, dt)
    predicted, d_state, d_drag = model.propagate_with_jacobians(x_i, dt)
    jacobians[0] = -d_state
    jacobians[1] = _IDENTITY
    if drag_models is not None:
        jacobians[2] = -d_drag[:, None]
    return x_j - predicted


def _supplied_motion_error(
    propagate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: JacobianList,
) -> np.ndarray:
    keys = this.keys()
    predicted, d_state = propagate(values.atVector(keys[0]))
    if jacobians is not None:
        jacobians[0] = -d_state
        jacobians[1] = _IDENTITY
    return values.atVector(keys[1]) - predicted


def _lifted_motion_error(
    model: BallisticModel, dt: float, this: gtsam.CustomFactor, values: gtsam.Values, jacobians: JacobianList
) -> np.ndarray:
    keys = this.keys()
    residual, d_i, d_j, _, d_lift = lifted_motion_residual(
        model, values.atVector(keys[0]), values.atVector(keys[1]), dt, values.atVector(keys[2])
    )
    if jacobians is not None:
        jacobians[0], jacobians[1], jacobians[2] = d_i, d_j, d_lift
    return residual


def _bounce_error(
    model: BallisticModel,
    dt: float,
    plane: ContactPlane,
    drag_models: _DragModels | None,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: JacobianList,
) -> np.ndarray:
    # residuals.bounce_residual for one pair, without its batch-shape handling (same arithmetic).
    keys = this.keys()
    x_i = values.atVector(keys[0])
    x_j = values.atVector(keys[1])
    restitution, friction = values.atVector(keys[2]).tolist()
    if drag_models is not None:
        model = drag_models.at(values, keys[3])
    if jacobians is None:
        return x_j - propagate_bounce(model, x_i, dt, plane, restitution, friction)
    predicted, d_state, d_e, d_mu, d_drag = propagate_bounce_with_jacobians(
        model, x_i, dt, plane, restitution, friction
    )
    jacobians[0] = -d_state
    jacobians[1] = _IDENTITY
    jacobians[2] = -np.stack([d_e, d_mu], axis=1)
    if drag_models is not None:
        jacobians[3] = -d_drag[:, None]
    return x_j - predicted


def _supplied_bounce_error(
    propagate: Callable[[np.ndarray, float, float], tuple[np.ndarray, ...]],
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: JacobianList,
) -> np.ndarray:
    keys = this.keys()
    restitution, friction = values.atVector(keys[2]).tolist()
    predicted, d_state, d_e, d_mu = propagate(values.atVector(keys[0]), restitution, friction)
    if jacobians is not None:
        jacobians[0] = -d_state
        jacobians[1] = _IDENTITY
        jacobians[2] = -np.stack([d_e, d_mu], axis=1)
    return values.atVector(keys[1]) - predicted


def _contact_gap_error(
    model: BallisticModel,
    dt: float,
    plane: ContactPlane,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: JacobianList,
) -> np.ndarray:
    residual, d_i = contact_gap_residual(model, values.atVector(this.keys()[0]), dt, plane)
    if jacobians is not None:
        jacobians[0] = d_i
    return residual


def _pair_error(
    residual_of: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, ...]],
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: JacobianList,
) -> np.ndarray:
    """A factor on two states whose residual function gives (r, d r/d x_i, d r/d x_j, …)."""
    keys = this.keys()
    residual, d_i, d_j = residual_of(values.atVector(keys[0]), values.atVector(keys[1]))[:3]
    if jacobians is not None:
        jacobians[0] = d_i
        jacobians[1] = d_j
    return residual


def _camera_error(
    residual_of: Callable[[PinholeRig, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    rig: PinholeRig,
    measured: np.ndarray,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: JacobianList,
) -> np.ndarray:
    """Error of a camera factor on one state: ``residual_of`` is the pixel or pixel+depth residual."""
    residual, jacobian = residual_of(rig, values.atVector(this.keys()[0]), measured)
    if jacobians is not None:
        jacobians[0] = jacobian
    return residual
