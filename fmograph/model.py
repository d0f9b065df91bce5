"""The data model: frozen dataclasses over numpy arrays.

Conventions used everywhere in fmograph:

* The *camera frame* follows OpenCV: x right, y down, z forward (metres).
* ``Scene.world_from_camera`` maps camera coordinates to the world frame:
  ``p_world = R @ p_cam + t``.  With the identity default the world frame *is*
  the camera frame, and gravity then defaults to +9.81 m/s² along camera +y.
* A state is ``[x, y, z, vx, vy, vz]`` in the world frame.
* A plane is ``normal · p = offset`` with a unit ``normal`` pointing into the
  playing volume; the ball's centre stays at ``normal · p >= offset + radius``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

if TYPE_CHECKING:
    import pandas
    from matplotlib.axes import Axes

AIR_DENSITY = 1.204  # kg/m³ at 20 °C, sea level
STANDARD_GRAVITY = 9.81

RACQUETBALL_RADIUS = 0.028575  # 57.15 mm diameter
RACQUETBALL_MASS = 0.0397  # kg

TrackStatus = Literal["observed", "filled", "forecast"]
TRACK_STATUSES: tuple[str, ...] = ("observed", "filled", "forecast")


def in_box(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Whether points (…, 3) lie in the axis-aligned box ``[lower, upper]`` (2, 3), edges included."""
    return np.all((points >= box[0]) & (points <= box[1]), axis=-1)


def _frozen_array(values: object, dtype: type = float, shape: tuple[int, ...] | None = None) -> np.ndarray:
    array = np.array(values, dtype=dtype)
    if shape is not None and array.shape != shape:
        raise ValueError(f"expected shape {shape}, got {array.shape}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics; ``distortion`` holds OpenCV's (k1, k2, p1, p2, k3)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    fps: float = 60.0
    distortion: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError("camera width and height must be positive")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError("camera fx and fy must be positive")
        if self.fps <= 0:
            raise ValueError("camera fps must be positive")
        if self.distortion is not None:
            object.__setattr__(self, "distortion", _frozen_array(self.distortion, shape=(5,)))

    @property
    def matrix(self) -> np.ndarray:
        """The 3×3 intrinsic matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return self.distortion is not None and bool(np.any(self.distortion != 0.0))


@dataclass(frozen=True)
class Ball:
    """A ball described by size, mass and drag coefficient (any ball fits this)."""

    radius: float = RACQUETBALL_RADIUS
    mass: float = RACQUETBALL_MASS
    drag_coefficient: float = 0.5

    def __post_init__(self) -> None:
        if self.radius <= 0 or self.mass <= 0 or self.drag_coefficient < 0:
            raise ValueError("ball radius and mass must be positive, drag_coefficient non-negative")

    @property
    def drag_per_metre(self) -> float:
        """k in a_drag = −k·|v|·v (1/m): ½·ρ·Cd·A / m."""
        area = np.pi * self.radius**2
        return 0.5 * AIR_DENSITY * self.drag_coefficient * area / self.mass


@dataclass(frozen=True)
class Plane:
    """A bounce surface ``normal · p = offset`` (world frame, normal into the volume).

    ``extent``: None for a plane without edges (a court's walls, floor and ceiling), else a (2, 3)
    world box ``[lower, upper]`` the ball's centre lies in when it touches this surface (a table):
    outside the box the ball passes the plane's level freely (no bounce, no "behind the plane").
    """

    name: str
    normal: np.ndarray
    offset: float
    restitution: float = 0.8
    friction: float = 0.0
    extent: np.ndarray | None = None

    def __post_init__(self) -> None:
        normal = np.asarray(self.normal, dtype=float)
        norm = float(np.linalg.norm(normal))
        if normal.shape != (3,) or norm == 0.0:
            raise ValueError("plane normal must be a non-zero 3-vector")
        object.__setattr__(self, "normal", _frozen_array(normal / norm))
        if not 0.0 <= self.restitution <= 1.0:
            raise ValueError("plane restitution must lie in [0, 1]")
        if not 0.0 <= self.friction < 1.0:
            raise ValueError("plane friction must lie in [0, 1)")
        if self.extent is not None:
            extent = np.asarray(self.extent, dtype=float)
            if extent.shape != (2, 3) or not np.all(np.isfinite(extent)) or np.any(extent[0] > extent[1]):
                raise ValueError("plane extent must be [lower [x, y, z], upper [x, y, z]], lower <= upper")
            object.__setattr__(self, "extent", _frozen_array(extent))

    def covers(self, points: np.ndarray) -> np.ndarray:
        """Whether points (…, 3) lie where the surface is (inside its extent; everywhere without one)."""
        points = np.asarray(points, dtype=float)
        if self.extent is None:
            return np.ones(points.shape[:-1], dtype=bool)
        return in_box(points, self.extent)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of points (…, 3) from the plane, positive inside the volume."""
        return np.asarray(points) @ self.normal - self.offset


@dataclass(frozen=True)
class Scene:
    """Camera, its pose in the world, gravity, the ball and the bounce planes."""

    camera: Camera
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gravity: np.ndarray | None = None
    ball: Ball = field(default_factory=Ball)
    planes: tuple[Plane, ...] = ()

    def __post_init__(self) -> None:
        rotation = np.asarray(self.rotation, dtype=float)
        if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6):
            raise ValueError("world_from_camera R must be a 3×3 rotation matrix")
        if np.linalg.det(rotation) < 0:
            raise ValueError("world_from_camera R must have determinant +1")
        object.__setattr__(self, "rotation", _frozen_array(rotation))
        object.__setattr__(self, "translation", _frozen_array(self.translation, shape=(3,)))
        # Default: the world is the camera frame rotated by R, and "down" is camera +y.
        gravity = rotation @ np.array([0.0, STANDARD_GRAVITY, 0.0]) if self.gravity is None else self.gravity
        object.__setattr__(self, "gravity", _frozen_array(gravity, shape=(3,)))
        object.__setattr__(self, "planes", tuple(self.planes))

    @property
    def has_world_frame(self) -> bool:
        """True when world_from_camera is not the identity."""
        return not (np.allclose(self.rotation, np.eye(3)) and np.allclose(self.translation, 0.0))

    def plane(self, name: str) -> Plane:
        for plane in self.planes:
            if plane.name == name:
                return plane
        raise KeyError(name)

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        """Points (…, 3) from the world frame to the camera frame."""
        return (np.asarray(points) - self.translation) @ self.rotation

    def camera_to_world(self, points: np.ndarray) -> np.ndarray:
        """Points (…, 3) from the camera frame to the world frame."""
        return np.asarray(points) @ self.rotation.T + self.translation

    def with_planes(self, planes: tuple[Plane, ...]) -> Scene:
        return replace(self, planes=tuple(planes))


TIME_UNIT_TOLERANCE = 100.0
"""How far the median time per frame may lie from the camera's frame period (either way) before
``t`` is taken for another unit than seconds."""


def time_unit_problem(frame: np.ndarray, t: np.ndarray, fps: float) -> str | None:
    """Why ``t`` cannot be seconds for a camera at ``fps``, or None.

    Times in milliseconds or nanoseconds (a camera's raw timestamps) made every frame a gap of
    seconds or years, and each detection started a track of its own.  The median time per frame
    number, against the camera's period, tells the unit apart from any real frame rate."""
    frames, first = np.unique(np.asarray(frame), return_index=True)
    if frames.size < 2 or not fps > 0:
        return None
    period = float(np.median(np.diff(np.asarray(t, dtype=float)[first]) / np.diff(frames)))
    nominal = 1.0 / fps
    if nominal / TIME_UNIT_TOLERANCE <= period <= nominal * TIME_UNIT_TOLERANCE:
        return None
    return (
        f"{period:.6g} s per frame (median) where {fps:g} frames/s give {nominal:.6g} s: t must be seconds "
        "and frame the camera's frame count"
    )


@dataclass(frozen=True)
class Detections:
    """Ball detections, one row per candidate; several rows may share a frame.

    ``u, v`` are the box centre in pixels, ``w, h`` its size, ``depth`` the
    measured z-depth of the ball's visible surface in metres (NaN when missing).
    ``depth_sigma`` is the depth sensor's own 1-σ of each depth (m; NaN where it
    gave none), or None when the source reports no per-detection σ at all.
    Frames with no row had no detection.
    """

    frame: np.ndarray
    t: np.ndarray
    u: np.ndarray
    v: np.ndarray
    w: np.ndarray
    h: np.ndarray
    conf: np.ndarray
    depth: np.ndarray
    depth_sigma: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", _frozen_array(self.frame, dtype=np.int64))
        n = self.frame.shape[0]
        names = ("t", "u", "v", "w", "h", "conf", "depth")
        if self.depth_sigma is not None:
            names += ("depth_sigma",)
        for name in names:
            column = _frozen_array(getattr(self, name))
            if column.shape != (n,):
                raise ValueError(f"column {name} has {column.shape} rows, frame has {n}")
            object.__setattr__(self, name, column)
        if self.depth_sigma is not None and np.any(self.depth_sigma[np.isfinite(self.depth_sigma)] < 0):
            raise ValueError("depth_sigma must be non-negative (NaN where unknown)")
        if n > 1 and np.any(np.diff(self.frame) < 0):
            raise ValueError("detections must be sorted by frame")

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @property
    def has_depth(self) -> np.ndarray:
        return np.isfinite(self.depth) & (self.depth > 0)

    def subset(self, mask_or_index: np.ndarray) -> Detections:
        """The rows selected by a boolean mask or an index array (order kept)."""
        return Detections(
            frame=self.frame[mask_or_index],
            t=self.t[mask_or_index],
            u=self.u[mask_or_index],
            v=self.v[mask_or_index],
            w=self.w[mask_or_index],
            h=self.h[mask_or_index],
            conf=self.conf[mask_or_index],
            depth=self.depth[mask_or_index],
            depth_sigma=None if self.depth_sigma is None else self.depth_sigma[mask_or_index],
        )

    @staticmethod
    def empty() -> Detections:
        z = np.zeros(0)
        return Detections(np.zeros(0, dtype=np.int64), z, z, z, z, z, z, z)

    @staticmethod
    def from_arrays(
        frame: np.ndarray,
        u: np.ndarray,
        v: np.ndarray,
        *,
        fps: float,
        t: np.ndarray | None = None,
        w: np.ndarray | None = None,
        h: np.ndarray | None = None,
        conf: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        depth_sigma: np.ndarray | None = None,
    ) -> Detections:
        """Build detections with defaults: t = frame/fps, w = h = NaN, conf = 1, depth = NaN, no depth σ."""
        frame = np.asarray(frame, dtype=np.int64)
        n = frame.shape[0]
        nan = np.full(n, np.nan)
        return Detections(
            frame=frame,
            t=frame / fps if t is None else t,
            u=u,
            v=v,
            w=nan if w is None else w,
            h=nan if h is None else h,
            conf=np.ones(n) if conf is None else conf,
            depth=nan if depth is None else depth,
            depth_sigma=depth_sigma,
        )


@dataclass(frozen=True)
class BounceEvent:
    """A bounce found by a tracker: when, on which plane, and how hard.

    ``plane`` is a scene plane's name, ``"unknown"`` for a velocity change that
    no plane explains, or ``"hit"`` for a racquet hit.
    """

    t: float
    plane: str
    track: int = 0
    position: np.ndarray | None = None
    speed_before: float = float("nan")
    speed_after: float = float("nan")
    restitution: float = float("nan")


@dataclass(frozen=True)
class DetectionVerdicts:
    """What a tracker decided about each input detection row (aligned with the input).

    ``mahalanobis`` is the distance of the detection from its predicted
    measurement under the predicted covariance (NaN where not computed);
    ``reason`` is ``""`` for accepted rows, else e.g. ``"gate"``, ``"other_candidate"``,
    ``"undone"`` (inside the batch track's gates, left out because taking it made the track worse),
    ``"depth_only"`` (pixel kept, depth dropped), ``"not_ballistic"`` (followed by a batch track
    where it hovered, :mod:`fmograph.smoother.plausibility`), ``"outside_track"``.
    """

    accepted: np.ndarray
    mahalanobis: np.ndarray
    depth_accepted: np.ndarray
    reason: np.ndarray

    def __post_init__(self) -> None:
        n = np.shape(self.accepted)[0]
        object.__setattr__(self, "accepted", _frozen_array(self.accepted, dtype=bool, shape=(n,)))
        object.__setattr__(self, "mahalanobis", _frozen_array(self.mahalanobis, shape=(n,)))
        object.__setattr__(self, "depth_accepted", _frozen_array(self.depth_accepted, dtype=bool, shape=(n,)))
        reason = np.array(self.reason, dtype=object)
        if reason.shape != (n,):
            raise ValueError("reason must have one entry per detection")
        reason.setflags(write=False)
        object.__setattr__(self, "reason", reason)

    def counts(self) -> dict[str, int]:
        """How many rows were accepted and how many were skipped for each reason."""
        out = {"accepted": int(self.accepted.sum())}
        for reason in sorted(set(self.reason.tolist()) - {""}):
            out[reason] = int(np.sum(self.reason == reason))
        return out


@dataclass(frozen=True)
class Track:
    """A smoothed (or forecast) ball track, one row per frame and track.

    ``covariance`` is (N, 6, 6) when the estimator provides the full state
    covariance, else (N, 3, 3) for position only.  ``status`` is one of
    ``observed`` (a detection was accepted in that frame), ``filled`` (no
    accepted detection: estimated from the motion model) or ``forecast``
    (beyond the last detection).
    """

    frame: np.ndarray
    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    status: np.ndarray
    track_id: np.ndarray
    bounces: tuple[BounceEvent, ...] = ()
    plane_restitution: dict[str, float] = field(default_factory=dict)
    verdicts: DetectionVerdicts | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", _frozen_array(self.frame, dtype=np.int64))
        n = self.frame.shape[0]
        object.__setattr__(self, "t", _frozen_array(self.t, shape=(n,)))
        object.__setattr__(self, "position", _frozen_array(self.position, shape=(n, 3)))
        object.__setattr__(self, "velocity", _frozen_array(self.velocity, shape=(n, 3)))
        covariance = np.array(self.covariance, dtype=float)
        if covariance.shape not in ((n, 3, 3), (n, 6, 6)):
            raise ValueError(f"covariance must be ({n}, 3, 3) or ({n}, 6, 6), got {covariance.shape}")
        covariance.setflags(write=False)
        object.__setattr__(self, "covariance", covariance)
        status = np.array(self.status, dtype=object)
        if status.shape != (n,):
            raise ValueError("status must have one entry per row")
        bad = set(status.tolist()) - set(TRACK_STATUSES)
        if bad:
            raise ValueError(f"unknown track status {sorted(bad)}")
        status.setflags(write=False)
        object.__setattr__(self, "status", status)
        object.__setattr__(self, "track_id", _frozen_array(self.track_id, dtype=np.int64, shape=(n,)))
        object.__setattr__(self, "bounces", tuple(self.bounces))

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @property
    def position_covariance(self) -> np.ndarray:
        """(N, 3, 3) position covariance."""
        return self.covariance[:, :3, :3]

    @property
    def position_sigma(self) -> np.ndarray:
        """(N, 3) 1-σ of x, y, z."""
        return np.sqrt(np.maximum(np.einsum("nii->ni", self.position_covariance), 0.0))

    def to_pandas(self, scene: Scene | None = None) -> pandas.DataFrame:
        """One DataFrame row per track row, with the track file's columns.

        ``frame, t, x, y, z, vx, vy, vz, sx, sy, sz, status, track``, the position covariance
        ``cxx, cxy, cxz, cyy, cyz, czz``, and with a ``scene`` the re-projected pixel ``u, v``.
        Bounces: :func:`fmograph.bounce_table`.

        >>> track.to_pandas(scene).query("status == 'observed'")[["t", "x", "y", "z"]]  # doctest: +SKIP
        """
        import pandas as pd  # deferred: pandas is slow to import and the core does not need it

        from fmograph.io.track import COVARIANCE_COLUMNS, TRACK_COLUMNS, track_columns

        if scene is not None:
            columns = track_columns(self, scene)
        else:
            sigma, covariance = self.position_sigma, self.position_covariance
            columns = {"frame": self.frame, "t": self.t}
            for axis, name in enumerate("xyz"):
                columns[name] = self.position[:, axis]
                columns[f"v{name}"] = self.velocity[:, axis]
                columns[f"s{name}"] = sigma[:, axis]
            columns["status"] = self.status
            columns["track"] = self.track_id
            for name, (i, j) in COVARIANCE_COLUMNS.items():
                columns[name] = covariance[:, i, j]
        order = [name for name in TRACK_COLUMNS if name in columns]
        frame = pd.DataFrame({name: np.array(columns[name]) for name in order})
        return frame.astype({"status": str})

    def plot(self, **options: Any) -> Axes:
        """A 3D plot of the track (:func:`fmograph.viz.plot_track`: ``truth``, ``scene``, ``ax``, ``out``).

        >>> track.plot(truth=shot.truth, scene=shot.scene, out="track.png")   # doctest: +SKIP
        """
        from fmograph.viz import plot_track  # deferred: matplotlib

        return plot_track(self, **options)

    def subset(self, mask_or_index: np.ndarray) -> Track:
        index = np.arange(len(self))[mask_or_index]
        keep_tracks = set(self.track_id[index].tolist())
        return replace(
            self,
            frame=self.frame[index],
            t=self.t[index],
            position=self.position[index],
            velocity=self.velocity[index],
            covariance=self.covariance[index],
            status=self.status[index],
            track_id=self.track_id[index],
            bounces=tuple(b for b in self.bounces if b.track in keep_tracks),
        )

    @staticmethod
    def empty(state_dim: int = 6, verdicts: DetectionVerdicts | None = None) -> Track:
        """A track with no rows (``state_dim`` 6: full state covariance, 3: position only)."""
        return Track(
            frame=np.zeros(0, dtype=np.int64),
            t=np.zeros(0),
            position=np.zeros((0, 3)),
            velocity=np.zeros((0, 3)),
            covariance=np.zeros((0, state_dim, state_dim)),
            status=np.zeros(0, dtype=object),
            track_id=np.zeros(0, dtype=np.int64),
            verdicts=verdicts,
        )

    @staticmethod
    def concatenate(tracks: list[Track]) -> Track:
        """Rows of several tracks in order (their covariances must share a shape)."""
        if not tracks:
            raise ValueError("nothing to concatenate")
        dims = {t.covariance.shape[1] for t in tracks}
        if len(dims) > 1:
            # Widen 3×3 position covariances to 6×6 with unknown (NaN) velocity blocks.
            widened = []
            for t in tracks:
                if t.covariance.shape[1] == 3:
                    cov = np.full((len(t), 6, 6), np.nan)
                    cov[:, :3, :3] = t.covariance
                    t = replace(t, covariance=cov)
                widened.append(t)
            tracks = widened
        restitution: dict[str, float] = {}
        for t in tracks:
            restitution.update(t.plane_restitution)
        return Track(
            frame=np.concatenate([t.frame for t in tracks]),
            t=np.concatenate([t.t for t in tracks]),
            position=np.concatenate([t.position for t in tracks]),
            velocity=np.concatenate([t.velocity for t in tracks]),
            covariance=np.concatenate([t.covariance for t in tracks]),
            status=np.concatenate([t.status for t in tracks]),
            track_id=np.concatenate([t.track_id for t in tracks]),
            bounces=tuple(b for t in tracks for b in t.bounces),
            plane_restitution=restitution,
        )


@dataclass(frozen=True)
class Truth:
    """Ground-truth ball states per frame (from the simulator or a real capture)."""

    frame: np.ndarray
    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray | None = None
    visible: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", _frozen_array(self.frame, dtype=np.int64))
        n = self.frame.shape[0]
        object.__setattr__(self, "t", _frozen_array(self.t, shape=(n,)))
        object.__setattr__(self, "position", _frozen_array(self.position, shape=(n, 3)))
        if self.velocity is not None:
            object.__setattr__(self, "velocity", _frozen_array(self.velocity, shape=(n, 3)))
        if self.visible is not None:
            object.__setattr__(self, "visible", _frozen_array(self.visible, dtype=bool, shape=(n,)))

    def __len__(self) -> int:
        return int(self.frame.shape[0])
