"""Load (or, the first time after an install, compile) every kernel before a stream starts.

numba compiles a kernel at its first call, for the argument types of that call; with
``cache=True`` later processes load the machine code instead.  The first frames of a stream
would pay for it (~15 s spread over them after an install, ~0.1 s from the cache), so
``OnlineSmoother`` calls :func:`warm_up` when it is made: each kernel runs once, through the
wrappers the frames use, with the argument types they pass.  A kernel a stream reaches with
other types compiles then (once per install).
"""

from __future__ import annotations

import numpy as np

from fmograph.smoother.compiled.bounce import bounce_map_of
from fmograph.smoother.compiled.measurement import candidate_update
from fmograph.smoother.compiled.motion import motion_map, rolling_residual_of
from fmograph.smoother.filter import NO_PLANE, first_contact, plane_contact_time, predict
from fmograph.smoother.forecast import rolling_transition
from fmograph.smoother.gating import kalman_update
from fmograph.smoother.online_forecast import FastForecaster
from fmograph.smoother.online_window import OnlineContext

_DONE: list[bool] = []  # a process warms up once


def warm_up(context: OnlineContext, forecaster: FastForecaster) -> None:
    """Run each kernel once on the context's model, planes and camera (once per process)."""
    if _DONE:
        return
    model, surfaces, options = context.model, context.surfaces, context.options
    dt = 1.0 / 60.0
    covariance = 0.01 * np.eye(6)
    flying = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0])
    predict(model, surfaces, flying, covariance, dt, options)
    forecaster(flying, covariance, 0.0, 0.2, dt)
    context.near_plane(flying[None, :], np.array([dt]))
    motion_map(model, dt)(flying)
    for rows in (2, 3):  # a pixel, and a pixel with its depth
        jacobian = np.c_[np.eye(rows), np.zeros((rows, 6 - rows))]
        kalman_update(flying, covariance, np.zeros(rows), jacobian, np.eye(rows))
        context.camera_residual(context.rig, flying, np.zeros(rows))
    candidate_update(
        flying, covariance, np.zeros(3), np.zeros((3, 6)), 1.0, 0.05, True
    )  # (gating.kalman_step)
    for index, plane in enumerate(surfaces.planes):
        towards = np.r_[plane.normal * (plane.offset + 0.01), -5.0 * plane.normal]  # meets it at once
        predict(model, surfaces, towards, covariance, dt, options)
        forecaster(towards, covariance, 0.0, 0.2, dt)
        plane_contact_time(model, surfaces, index, towards, dt)
        first_contact(model, surfaces, towards, dt)
        bounce_map_of(model, dt, plane)(towards, 0.8, 0.1)
    if context.floor != NO_PLANE:
        floor = surfaces.planes[context.floor]
        along = np.array([1.0, 0.0, 0.0]) - floor.normal[0] * floor.normal
        resting = np.r_[floor.normal * floor.offset, along]
        forecaster(resting, covariance, 0.0, 0.2, dt)
        rolling_transition(model, surfaces, context.floor, resting, dt)
        rolling_residual_of(context.rolling_model, dt, floor)(resting, resting)
    _DONE.append(True)
