"""Factors for tracking a ballistic ball: motion, bounce, rolling, hit and camera measurements.

Vectorised numpy residuals and exact Jacobians (for the batch smoother) and thin GTSAM
adapters (``factors.gtsam_adapters``; its names are also reachable here, imported on first
use so that the numpy side loads without gtsam).
Depends only on numpy, gtsam and the standard library.
"""

from factors.bounce import (
    ContactPlane,
    contact_gap,
    contact_time,
    propagate_bounce,
    propagate_bounce_with_jacobians,
    reflect_matrix,
)
from factors.magnus import magnus_increment
from factors.measurement import (
    PinholeRig,
    depth_sigma,
    pixel_depth_residual,
    pixel_residual,
    predict_pixel_depth,
)
from factors.motion import BallisticModel
from factors.numerical import central_difference
from factors.residuals import (
    bounce_residual,
    contact_gap_residual,
    hit_residual,
    lifted_motion_residual,
    motion_residual,
    rolling_residual,
)
from factors.rolling import plane_basis, rolling_covariance, rolling_model

_ADAPTERS = (
    "bounce_factor",
    "contact_gap_factor",
    "hit_factor",
    "lifted_motion_factor",
    "measurement_noise",
    "motion_factor",
    "pixel_depth_factor",
    "pixel_factor",
    "rolling_factor",
    "state_prior",
    "surface_prior",
)


def __getattr__(name: str) -> object:
    if name in _ADAPTERS:
        from factors import gtsam_adapters

        return getattr(gtsam_adapters, name)
    raise AttributeError(f"module 'factors' has no attribute {name!r}")


__all__ = [
    "BallisticModel",
    "ContactPlane",
    "PinholeRig",
    "bounce_residual",
    "central_difference",
    "contact_gap",
    "contact_gap_residual",
    "contact_time",
    "depth_sigma",
    "hit_residual",
    "lifted_motion_residual",
    "magnus_increment",
    "motion_residual",
    "pixel_depth_residual",
    "pixel_residual",
    "predict_pixel_depth",
    "propagate_bounce",
    "propagate_bounce_with_jacobians",
    "plane_basis",
    "reflect_matrix",
    "rolling_covariance",
    "rolling_model",
    "rolling_residual",
    *_ADAPTERS,
]
