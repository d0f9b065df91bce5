"""Compiled (numba) kernels of the per-frame online path — the forecast, the filter's
prediction, the gating update and the window's factors, for one state at a time — and of the
batch's segment solves: the linearisation of each factor family and the bounce schedule
(``linearise``, ``schedule``).

A frame of the online smoother asks for a 0.2 s forecast (a dozen RK4 steps, plane tests at
every node, a 6×6 Jacobian per step), a filter prediction, an EKF update and the GTSAM factors'
linearisations.  In Python floats and small numpy calls those cost more than the solver
itself; compiled they cost a few µs each.

Bits: the kernels that mirror ``factors._single`` (the RK4 map with its tangent, the bounce
map, the contact search, the camera projection) repeat its arithmetic operation for operation.
numba emits plain IEEE double operations in source order (no fused multiply–add, no
re-association without ``fastmath``), so they give the same bits as the batch code; the tests
in ``tests/test_smoother_compiled.py`` check it bit for bit.  Matrix products written as loops
(covariance propagation, the Kalman update) agree to rounding.

``factors`` stays numpy + gtsam only: the compiled maps reach its GTSAM adapters through their
``propagate`` / ``residual_of`` arguments.  ``cache=True`` keeps the machine code beside these
files (``__pycache__``): the first process after an install compiles (~15 s, spread over the
first calls, or all at once in :func:`warmup.warm_up`), later ones load it (~0.1 s).
"""

JIT = {"cache": True, "nogil": True, "error_model": "numpy"}
"""The options of every kernel here (``error_model="numpy"``: a division by zero gives inf/NaN
as numpy does, instead of raising)."""
