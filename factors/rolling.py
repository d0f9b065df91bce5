"""Rolling (or sliding) along a plane between two states: the ball stays in contact.

A ball on the floor is held up by the floor: the normal part of gravity is cancelled, and what
is left moves it along the plane — drag and, on a slope, the tangential part of gravity.  Fitted
as free flight, a rolling ball without depth hovers: its pixels lie on rays, and the white
acceleration of the motion model cancels gravity at a cost of only g²·T/q a stretch.

The residual is written in the plane's frame ``[t₁, t₂, n]`` for the position and the velocity:

* tangential rows (0, 1 and 3, 4): ``x_j − f(x_i)`` with ``f`` the ballistic RK4 map of a model
  whose gravity is the plane's tangential part — the motion factor's process noise ``Q(dt)`` is
  isotropic, so it applies to these rows unchanged;
* normal rows (2, 5): the end state's contact ``n·p_j − offset`` and its normal velocity
  ``n·v_j`` (each with a σ of its own: the plane's uncertainty and the tiny hops of a ball that is
  settling), so every state of a rolling stretch is held on the plane.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from factors.bounce import ContactPlane
from factors.motion import BallisticModel

NORMAL_ROWS = (2, 5)
"""Rows of the residual that hold the contact (position) and the normal velocity."""


def plane_basis(plane: ContactPlane) -> np.ndarray:
    """(3, 3) rows t₁, t₂, n: an orthonormal frame of the plane, n its normal."""
    normal = plane.normal
    # The world axis least aligned with n gives a well-conditioned first tangent.
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    first = np.cross(normal, helper)
    first /= np.linalg.norm(first)
    second = np.cross(normal, first)
    return np.vstack([first, second, normal])


def rolling_model(model: BallisticModel, plane: ContactPlane) -> BallisticModel:
    """``model`` with the plane's reaction: gravity keeps only its part along the plane."""
    normal = plane.normal
    gravity = model.gravity - float(model.gravity @ normal) * normal
    return replace(model, gravity=gravity)


def rolling_covariance(
    model: BallisticModel, dt: float, contact_sigma: float, normal_speed_sigma: float
) -> np.ndarray:
    """(6, 6) covariance of the rows of :func:`factors.residuals.rolling_residual`: Q(dt) along
    the plane, the contact and normal-velocity σ² on the normal rows (independent of the rest)."""
    covariance = np.array(model.Q(dt), dtype=np.float64).reshape(6, 6)
    for row in NORMAL_ROWS:
        covariance[row, :] = 0.0
        covariance[:, row] = 0.0
    covariance[2, 2] = contact_sigma**2
    covariance[5, 5] = normal_speed_sigma**2
    return covariance
