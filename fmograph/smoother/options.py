"""Estimator settings shared by the filter, the batch smoother and the online smoother.

Every default is a physical or statistical quantity, not a constant tuned to one data set:
the noise levels describe a ZED-2i-like stereo camera and a YOLO-like detector, the gates are
chi-square quantiles.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from scipy.special import chdtri


@dataclass(frozen=True)
class SmootherOptions:
    """Noise model, gates and track management for every fmograph estimator."""

    # --- measurement noise -------------------------------------------------------------
    pixel_sigma: float = 1.5
    """1-σ of a detection's centre in pixels for a small, sharp box."""
    pixel_sigma_per_box_px: float = 0.06
    """Extra centre σ per pixel of box size: a motion-blurred streak locates its centre less well."""
    depth_sigma_base: float = 0.02
    """Depth σ at zero range (m): the depth sample's own spread on a 57 mm ball."""
    depth_sigma_per_m2: float = 0.004
    """Stereo depth σ grows with z²: σ_z = z²·σ_disparity/(f·baseline) ≈ 0.004·z² for a ZED 2i."""

    depth_bleed_rate: float = 0.05
    """Prior fraction of a small ball's depths that read what lies behind it instead (stereo
    sees through a ball a few pixels wide: the wall, or a player).  The online smoother's seeds
    weigh a depth near the plane behind by it (``filter.seed_depth``), and the batch's
    re-association against the smoothed track drops a depth behind it where the bleed (the
    plane behind read through the ball, or something between) is the likelier reading
    (``gating.bleed_more_likely``: about 3σ behind instead of the χ² gate's 3.9σ, nearer for a
    reading at the plane); 0 turns that test off.  The online smoother's gates (track and
    tentatives) drop a depth by the same test where the plane behind lies more than 3σ beyond the
    prediction (``gating.reads_background``): 60 seeds of sensor-dropout runs, lagged mean
    17.27 → 15.12 cm.  The batch's initial filter keeps the χ² gate alone (with the test there,
    against a prediction whose range may be overconfident after a stretch without depth, 20
    seeds of sensor-dropout runs lost two to a wrong basin: mean 7.41 → 8.02 cm)."""

    size_range_sigma_relative: float | None = 0.5
    """Relative σ of the range implied by the box size, for tracks without depth; None: unused."""

    # --- motion model ------------------------------------------------------------------
    accel_psd: float = 4.0
    """White-acceleration spectral density (m²/s³): spin (Magnus) and drag-coefficient errors."""
    estimate_drag: bool = False
    """Estimate the drag coefficient as a graph variable (needs long, fast flights)."""
    lift_sigma: float | None = 0.2
    """Batch only: prior σ (1/s) of each flight piece's spin lift s = c_M·ω in the final solve
    of a track, the Magnus acceleration being s × v (:mod:`factors.magnus`).  0.2 1/s is a
    lift of 6 m/s² at 30 m/s, a hard-spun ball; None: no lift variables."""
    lift_min_intervals: int = 8
    """Flight pieces shorter than this many intervals get no lift variable."""
    lift_max_pieces: int = 100
    """A track with more flight pieces than this is finally solved without lifts (they are dense
    columns of the banded system's border: memory O(frames × pieces), time O(frames × pieces²));
    a 30 s rally has about 50."""
    final_accel_psd: float | None = 2.0
    """Batch only: ``accel_psd`` of a track's final solve (``batch._final_solve``), with the spin
    lift modelled, so the white acceleration is left with drag and spin-decay errors; None:
    ``accel_psd``."""
    bounce_velocity_sigma: float = 0.05
    """Extra velocity σ (m/s) at a bounce: spin, deformation, surface unevenness."""
    bounce_velocity_sigma_relative: float = 0.03
    """… plus this fraction of the speed."""
    restitution_sigma: float = 0.1
    """Prior σ of each plane's coefficient of restitution around the scene's value."""
    friction_sigma: float = 0.1
    """Prior σ of each plane's tangential friction around the scene's value."""
    hit_position_sigma: float = 0.05
    """σ (m) of position continuity across an interval with an unexplained velocity change."""

    # --- gating (chi-square quantiles) ----------------------------------------------------
    gate_probability: float = 0.9999
    """A true detection's pixel is kept with this probability under the Gaussian model (≈4.3σ).

    Detector centres are heavy-tailed, so a few real detections fall outside; wider gates
    (1 − 1e-7) kept those and fixed two wrong-basin runs in scenario 2 but let distractors into
    rallies (median rally ADE 8 → 12 cm; ``bench/bench_batch.py`` and the README say more)."""
    track_gate_probability: float | None = 1.0 - 1e-8
    """The pixel gate against the smoothed track (the batch's re-association, ≈6.1σ); None:
    ``gate_probability``.  Against a prediction a wide gate lets distractors in, but the
    smoothed track's covariance is centimetres, and clutter rarely lands that close, while
    the detector's heavy-tailed centres put a true detection beyond 4.3σ now and then; those
    count.  Outlier precision in ``bench/bench_batch.py`` (medians of 10 seeds) went from
    0.84/0.86/0.92/0.87 to 0.97/1.00/1.00/0.93 in scenarios 1/3/5/rallies at the same recall,
    batch ADE within ±0.2 cm."""
    depth_gate_probability: float = 0.9999
    """A good depth is kept with this probability (≈3.9σ); depths that bled to the court behind
    the ball are also caught by the background test (``batch._reassociate``)."""
    hit_test_probability: float = 0.999
    """Motion residuals beyond this quantile make an interval a racquet-hit candidate."""

    # --- track management --------------------------------------------------------------
    max_gap: float = 0.5
    """Seconds without an accepted detection after which a track ends."""
    confirm_hits: int = 4
    """Accepted detections a tentative track needs before it becomes a track …"""
    confirm_window: int = 6
    """… within this many frames."""
    max_tentative: int = 16
    """Tentative tracks followed at once (the most recent candidates win)."""
    max_join_gap: float = 0.25
    """Filter tracks closer than this (s) are joined with a racquet hit in between."""
    initial_speed_sigma: float = 25.0
    """Velocity σ (m/s) of a new tentative track."""
    max_speed: float = 90.0
    """Speeds above this are impossible for a hand-hit ball: such a jump starts a new track."""

    online_start: bool = True
    """Batch only: also start each track's graph from the fixed-lag online smoother's solution on
    the same detections (solved window by window, so a wrong range or bounce schedule in one
    stretch does not spread; 20 seeds × 6 scenarios: mean ADE 5.8 → 5.5 cm, 15.5 → 13.7 cm with
    sparse depth).  It costs about 1 ms per frame; False for speed."""

    robust_scale: float = 2.5
    """Cauchy scale (σ) of the first, robust pass over all candidates the filter associated."""

    # --- solver ---
    linear_solver: str = "banded"
    """``"banded"``: vectorised normal equations + LAPACK band Cholesky (fast); ``"gtsam"``: the
    same whitened factors as a ``gtsam.GaussianFactorGraph`` of ``JacobianFactor``s, eliminated by
    GTSAM's multifrontal solver (the reference; both agree to round-off)."""
    scale_covariance: bool = True
    """Scale the covariances each batch track reports by its a posteriori variance factor (χ²
    over the redundancy, ``graph.variance_factor``): honest covariances on a camera whose noise
    differs from the configured one.  The estimate, and the batch's gates (set for the
    configured σ), do not change."""
    max_iterations: int = 15
    max_outer_iterations: int = 4
    convergence_tolerance: float = 1e-5
    """Stop when an iteration lowers χ² by less than this fraction (GN converges quadratically)."""

    @cached_property
    def gate_pixel(self) -> float:
        return float(chdtri(2, 1.0 - self.gate_probability))

    @cached_property
    def gate_pixel_track(self) -> float:
        probability = self.track_gate_probability
        if probability is None:
            probability = self.gate_probability
        return float(chdtri(2, 1.0 - probability))

    @cached_property
    def gate_depth(self) -> float:
        return float(chdtri(1, 1.0 - self.depth_gate_probability))

    @cached_property
    def gate_pixel_depth(self) -> float:
        return float(chdtri(3, 1.0 - self.gate_probability))

    @cached_property
    def hit_test_threshold(self) -> float:
        return float(chdtri(6, 1.0 - self.hit_test_probability))
