"""Learned ball detector: a small TrackNet-style heat-map network over three consecutive frames.

Input: frames t−1, t, t+1, each downscaled to ``input_width`` pixels wide (640
by default, height to keep the aspect ratio, rounded to a multiple of 8) and
stacked into 9 channels; the motion between them is what makes a few-pixel
ball stand out from a ball-coloured patch of wall.  Output, at half that
resolution (CenterNet-style): a ball heat map, a sub-cell offset, the log box
size and, with ``NetworkConfig.disc``, the log diameter of the ball's disc
(:func:`fit_disc_head`): a box spans the streak over the exposure, the disc is
what the depth sampler's size test needs.  Peaks of the heat map (3×3 local
maxima above ``threshold``) are the candidates.  Their heat scores each peak as if
it were alone; a frame holds one ball, so with ``one_ball`` (the default) the
reported confidence is each peak's posterior of being that ball against the
frame's other peaks (:func:`fmograph.detect.base.one_ball_confidence`).  With
``flip_average`` (the default) the maps are the average over each frame triple
and its mirror image (:func:`flip_averaged`), at twice the network's cost.

The network is an encoder-decoder of ~80 k parameters (16-32-48 channels, a
stride-2 stem, two poolings, skip connections): small enough to train on the
CPU in minutes and to run at several frames per second on two cores.  It is
fully convolutional, so it trains on crops (:func:`train_detector`) and runs
on whole frames.

Weights live in ``data/detector_tracknet.pt`` (a dict of tensors plus its
configuration, loaded with ``torch.load(weights_only=True)``; nothing is ever
downloaded).  Train them with :func:`train_detector` on recordings rendered by
the simulator (``labels/NNNNNN.txt`` YOLO boxes), with colour jitter, noise,
flips and time reversal, and with hard negatives: part of the crops are
centred on the network's own false positives, mined from the training frames
during training (:func:`mine_false_positives`) — a player's swinging arm or
head beside a far, few-pixel ball is what it confuses, and random crops rarely
land there.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional

from fmograph.depth import DepthBackground, DepthMethod
from fmograph.detect.base import (
    Candidate,
    DetectionBuilder,
    DetectionReport,
    Frame,
    FrameLike,
    attach_depth,
    iterate_frames,
    one_ball_confidence,
    penalise_recurring,
)
from fmograph.errors import InputError
from fmograph.model import Detections, Scene

WEIGHTS_FORMAT = "fmograph-tracknet-v1"
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "data" / "detector_tracknet.pt"
OUTPUT_STRIDE = 2
_HEAT, _OFFSET_X, _OFFSET_Y, _LOG_W, _LOG_H, _LOG_DISC = range(6)


@dataclass(frozen=True)
class NetworkConfig:
    """Shape of the network (stored with the weights)."""

    channels: tuple[int, int, int] = (16, 32, 48)
    frames: int = 3
    input_width: int = 640
    disc: bool = False  # a sixth map: the ball's disc diameter, streak taken out (fit_disc_head)


def _conv(inputs: int, outputs: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(inputs, outputs, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(outputs),
        nn.ReLU(inplace=True),
    )


class TrackNetLite(nn.Module):
    """Encoder-decoder from 3·frames channels to 5 maps at half resolution (module docstring)."""

    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        self.config = config or NetworkConfig()
        c1, c2, c3 = self.config.channels
        self.stem = nn.Sequential(_conv(3 * self.config.frames, c1, stride=2), _conv(c1, c1))
        self.down1 = nn.Sequential(_conv(c1, c2), _conv(c2, c2))
        self.down2 = nn.Sequential(_conv(c2, c3), _conv(c3, c3))
        self.up1 = _conv(c3 + c2, c2)
        self.up2 = _conv(c2 + c1, c1)
        self.head = nn.Conv2d(c1, 5, 1)
        with torch.no_grad():  # start with a low ball prior (focal-loss practice): p ≈ 0.01
            self.head.bias.zero_()
            self.head.bias[_HEAT] = -4.6
        self.disc_head = (
            nn.Sequential(nn.Conv2d(c1, 8, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(8, 1, 1))
            if self.config.disc
            else None
        )

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, 3·frames, H, W) in [0, 1] → (B, 5 or 6, H/2, W/2): heat logit, offset x, y, log w, log h
        (the box: the ball's streak over the exposure) and, with ``config.disc``, log disc diameter."""
        half = self.stem(frames)
        quarter = self.down1(functional.max_pool2d(half, 2))
        eighth = self.down2(functional.max_pool2d(quarter, 2))
        up = functional.interpolate(eighth, size=quarter.shape[-2:], mode="nearest")
        up = self.up1(torch.cat([up, quarter], dim=1))
        up = functional.interpolate(up, size=half.shape[-2:], mode="nearest")
        up = self.up2(torch.cat([up, half], dim=1))
        if self.disc_head is None:
            return self.head(up)
        return torch.cat([self.head(up), self.disc_head(up)], dim=1)


def flip_averaged(model: nn.Module, frames: torch.Tensor) -> torch.Tensor:
    """The network's maps averaged over each input and its mirror image (test-time augmentation).

    A ball looks the same mirrored, a player's limb beside it need not score the same, and two
    looks at a ball of a few pixels halve the variance of its heat.  The mirror's maps are
    flipped back; its x offset changes sign (a cell's centre maps to the mirrored cell's centre).
    The average is flip-equivariant: a mirrored clip gives the mirrored detections.
    """
    direct = model(frames)
    mirrored = torch.flip(model(torch.flip(frames, dims=[3])), dims=[3])
    sign = torch.ones(direct.shape[1], dtype=direct.dtype, device=direct.device)
    sign[_OFFSET_X] = -1.0
    return 0.5 * (direct + mirrored * sign[None, :, None, None])


def input_size(width: int, height: int, input_width: int) -> tuple[int, int]:
    """(width, height) of the network input for a frame: ``input_width`` wide, height a multiple of 8."""
    scaled = height * input_width / width
    return input_width, max(8, round(scaled / 8.0) * 8)


def downscale(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if (rgb.shape[1], rgb.shape[0]) == size:
        return np.ascontiguousarray(rgb)
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def stack_frames(images: Sequence[np.ndarray]) -> np.ndarray:
    """uint8 (H, W, 3) images → float32 (3·n, H, W) in [0, 1]."""
    return np.concatenate([image.transpose(2, 0, 1) for image in images], axis=0).astype(np.float32) / 255.0


# ------------------------------------------------------------------------------------------
# Peaks → candidates


@dataclass(frozen=True)
class Peaks:
    """Candidates of one frame in network-input pixels (edge-based coordinates)."""

    u: np.ndarray
    v: np.ndarray
    w: np.ndarray
    h: np.ndarray
    conf: np.ndarray
    disc: np.ndarray  # disc diameter (NaN from a network without the disc map)


def extract_peaks(output: torch.Tensor, threshold: float, max_candidates: int) -> list[Peaks]:
    """Heat-map local maxima (3×3) above ``threshold`` → per-image peaks, strongest first."""
    heat = torch.sigmoid(output[:, _HEAT : _HEAT + 1])
    is_peak = heat == functional.max_pool2d(heat, 3, stride=1, padding=1)
    scores = torch.where(is_peak & (heat >= threshold), heat, torch.zeros_like(heat)).flatten(1)
    count = min(max_candidates, scores.shape[1])
    top_scores, top_index = torch.topk(scores, count, dim=1)
    width = output.shape[-1]
    peaks = []
    for b in range(output.shape[0]):
        keep = top_scores[b] > 0
        index = top_index[b][keep]
        rows, cols = index // width, index % width
        maps = output[b, :, rows, cols].detach().cpu().numpy()
        # Cell (row, col) covers input pixels [2·col, 2·col + 2); its centre is at 2·col + 1.
        u = OUTPUT_STRIDE * (cols.cpu().numpy() + 0.5 + maps[_OFFSET_X])
        v = OUTPUT_STRIDE * (rows.cpu().numpy() + 0.5 + maps[_OFFSET_Y])
        peaks.append(
            Peaks(
                u=u.astype(float),
                v=v.astype(float),
                w=np.exp(np.clip(maps[_LOG_W], -3.0, 6.0)).astype(float),
                h=np.exp(np.clip(maps[_LOG_H], -3.0, 6.0)).astype(float),
                conf=top_scores[b][keep].cpu().numpy().astype(float),
                disc=(
                    np.exp(np.clip(maps[_LOG_DISC], -3.0, 6.0)).astype(float)
                    if len(maps) > _LOG_DISC
                    else np.full(len(u), np.nan)
                ),
            )
        )
    return peaks


# ------------------------------------------------------------------------------------------
# Weights


def save_weights(path: str | os.PathLike[str], model: TrackNetLite, extra: dict | None = None) -> None:
    """Write weights + configuration atomically (a plain dict: loadable with weights_only=True)."""
    from fmograph.io.atomic import atomic_path

    payload = {
        "format": WEIGHTS_FORMAT,
        "config": {
            "channels": list(model.config.channels),
            "frames": model.config.frames,
            "input_width": model.config.input_width,
            "disc": model.config.disc,
        },
        "state_dict": {key: value.detach().cpu() for key, value in model.state_dict().items()},
        "training": dict(extra or {}),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as temporary:
        torch.save(payload, temporary)


def load_weights(path: str | os.PathLike[str] | None = None) -> tuple[TrackNetLite, dict]:
    """The network from a weights file (default ``data/detector_tracknet.pt``) and its training notes."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise InputError(
            path, None, None,
            "detector weights not found; train them with `fmograph train-detector RECORDINGS… --out "
            f"{path}` (fmograph.detect.learned.train_detector) or use the classical detector",
        )  # fmt: skip
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # a corrupt or foreign file: say so in one line
        raise InputError(path, None, None, f"not a readable weights file ({type(error).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        raise InputError(path, None, "format", f"not an fmograph detector weights file ({WEIGHTS_FORMAT})")
    raw = payload["config"]
    config = NetworkConfig(
        channels=tuple(int(c) for c in raw["channels"]),  # type: ignore[arg-type]
        frames=int(raw["frames"]),
        input_width=int(raw["input_width"]),
        disc=bool(raw.get("disc", False)),
    )
    model = TrackNetLite(config)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as error:
        raise InputError(path, None, "state_dict", f"weights do not fit the network: {error}") from None
    model.eval()
    return model, dict(payload.get("training", {}))


# ------------------------------------------------------------------------------------------
# Detector


@dataclass(frozen=True)
class LearnedOptions:
    """Knobs of :class:`LearnedDetector`."""

    weights: str | None = None  # None: data/detector_tracknet.pt
    threshold: float = 0.2
    max_candidates: int = 3
    batch_size: int = 4
    threads: int | None = None  # torch CPU threads (None: torch's default)
    depth_method: DepthMethod = "cluster"
    static_penalty: float = 0.5  # see fmograph.detect.base.penalise_recurring; 0 turns it off
    one_ball: bool = True  # conf: posterior of being the frame's one ball (base.one_ball_confidence)
    flip_average: bool = True  # average the maps of each frame and its mirror image (flip_averaged)


class LearnedDetector:
    """Heat-map detector over frame triples (module docstring); a :class:`~fmograph.detect.base.Detector`."""

    def __init__(self, options: LearnedOptions | None = None, *, model: TrackNetLite | None = None) -> None:
        self.options = options or LearnedOptions()
        self.model = model if model is not None else load_weights(self.options.weights)[0]
        # Channels-last is oneDNN's own layout on the CPU: its convolutions skip the reorders and
        # run the net ~1.2x faster, the maps equal to ~1e-6.  (Module.to and eval act in place.)
        self.model.eval().to(memory_format=torch.channels_last)
        self.last_report = DetectionReport()
        self._background = DepthBackground()

    @classmethod
    def load(
        cls, weights: str | os.PathLike[str] | None = None, options: LearnedOptions | None = None
    ) -> LearnedDetector:
        """A detector with the network from ``weights`` (default: the shipped data/detector_tracknet.pt)."""
        options = options or LearnedOptions()
        if weights is not None:
            options = replace(options, weights=os.fspath(weights))
        return cls(options, model=load_weights(options.weights)[0])

    def detect(self, frames: Iterable[FrameLike], *, scene: Scene | None = None) -> Detections:
        """Detect the ball in each frame (the first and last frame reuse themselves as neighbours)."""
        started = time.perf_counter()
        report = DetectionReport()
        builder = DetectionBuilder(report)
        if self.options.threads is not None:
            torch.set_num_threads(self.options.threads)
        self._background = DepthBackground()
        window: list[tuple[Frame, np.ndarray]] = []  # (frame, downscaled rgb), at most 3
        batch: list[tuple[Frame, np.ndarray, tuple[float, float]]] = []
        size: tuple[int, int] | None = None
        for frame in iterate_frames(frames):
            if size is None:
                size = input_size(frame.rgb.shape[1], frame.rgb.shape[0], self.model.config.input_width)
            self._background.push(frame.depth)
            window.append((frame, downscale(frame.rgb, size)))
            if len(window) == 2:  # the first frame: its "previous" is itself
                batch.append(self._triple(window[0], window[0], window[1], size))
            elif len(window) == 3:
                batch.append(self._triple(window[0], window[1], window[2], size))
                window.pop(0)
            if len(batch) >= self.options.batch_size:
                self._run(batch, builder, scene)
                batch = []
        if window and size is not None:
            last = window[-1]
            batch.append(self._triple(window[0] if len(window) > 1 else last, last, last, size))
        if batch:
            self._run(batch, builder, scene)
        detections = builder.build()
        options = self.options
        detections, report.depth_sigma = penalise_recurring(
            detections, report, options.static_penalty, 2.0, 30, options.threshold
        )
        if options.one_ball:
            detections = replace(detections, conf=one_ball_confidence(detections.frame, detections.conf))
        report.seconds = time.perf_counter() - started
        self.last_report = report
        return detections

    @staticmethod
    def _triple(
        previous: tuple[Frame, np.ndarray],
        current: tuple[Frame, np.ndarray],
        following: tuple[Frame, np.ndarray],
        size: tuple[int, int],
    ) -> tuple[Frame, np.ndarray, tuple[float, float]]:
        frame = current[0]
        scale = (size[0] / frame.rgb.shape[1], size[1] / frame.rgb.shape[0])
        return frame, stack_frames([previous[1], current[1], following[1]]), scale

    def _run(
        self, batch: list[tuple[Frame, np.ndarray, tuple[float, float]]], builder: DetectionBuilder,
        scene: Scene | None,
    ) -> None:  # fmt: skip
        inputs = torch.from_numpy(np.stack([item[1] for item in batch]))
        inputs = inputs.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            output = flip_averaged(self.model, inputs) if self.options.flip_average else self.model(inputs)
        peaks = extract_peaks(output, self.options.threshold, self.options.max_candidates)
        for (frame, _, (scale_x, scale_y)), found in zip(batch, peaks, strict=True):
            scale = 0.5 * (scale_x + scale_y)
            candidates = [
                Candidate(
                    float(u / scale_x), float(v / scale_y), float(w / scale_x), float(h / scale_y), float(c),
                    radius_px=float(0.5 * disc / scale),
                )
                for u, v, w, h, c, disc in zip(
                    found.u, found.v, found.w, found.h, found.conf, found.disc, strict=True
                )
            ]
            method = self.options.depth_method
            builder.add(frame, attach_depth(candidates, frame, scene, method, self._background))


# ------------------------------------------------------------------------------------------
# Training


@dataclass
class _Clip:
    frames: np.ndarray  # (N, H, W, 3) uint8 at the network's input size
    boxes: list[np.ndarray]  # per frame (K, 4): u, v, w, h in input pixels
    discs: np.ndarray | None = None  # per frame: the ball's disc diameter in input pixels (NaN: unknown)


@dataclass(frozen=True)
class TrainingReport:
    """What :func:`train_detector` did."""

    out_path: str
    recordings: int
    frames: int
    labelled_frames: int
    steps: int
    seconds: float
    first_loss: float
    last_loss: float
    losses: tuple[float, ...] = field(repr=False, default=())


def load_training_clip(recording: str | os.PathLike[str], input_width: int = 640) -> _Clip:
    """A rendered recording's frames (downscaled) and its YOLO labels, ready for training."""
    from fmograph.detect.labels import read_box_labels
    from fmograph.io.recording import read_recording

    opened = read_recording(recording)
    images = list(opened.rgb)
    if not images:
        raise InputError(recording, None, None, "recording has no frames")
    height, width = images[0].shape[:2]
    size = input_size(width, height, input_width)
    labels = read_box_labels(recording, len(images), width, height)
    scale = np.array([size[0] / width, size[1] / height, size[0] / width, size[1] / height])
    boxes = [labels.boxes[labels.in_frame(i)] * scale for i in range(len(images))]
    # A frame's disc belongs to its label only where it has one ball.
    single = np.array([len(frame_boxes) == 1 for frame_boxes in boxes])
    diameters = _disc_diameters(Path(recording), opened.scene, len(images))
    discs = np.where(single, diameters * scale[0], np.nan)
    return _Clip(np.stack([downscale(image, size) for image in images]), boxes, discs)


def _disc_diameters(recording: Path, scene: Scene | None, frames: int) -> np.ndarray:
    """Per frame, the rendered ball's disc diameter in pixels (``ball_render.csv``; NaN where unknown)."""
    from fmograph.camera import apparent_radius_px
    from fmograph.io.csvtable import read_csv_table

    diameters = np.full(frames, np.nan)
    truth = recording / "ball_render.csv"
    if scene is None or not truth.is_file():
        return diameters
    table = read_csv_table(truth)
    table.require("frame", "surface_depth")
    frame, depth = table.integers("frame"), table.floats("surface_depth", empty=np.nan)
    known = (frame >= 0) & (frame < frames) & (depth > 0)
    diameters[frame[known]] = 2.0 * apparent_radius_px(scene, depth[known] + scene.ball.radius)
    return diameters


def _targets(boxes: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heat (1, h, w), regression targets (4, h, w) and their mask (1, h, w) at output resolution."""
    out_h, out_w = height // OUTPUT_STRIDE, width // OUTPUT_STRIDE
    heat = np.zeros((1, out_h, out_w), np.float32)
    regression = np.zeros((4, out_h, out_w), np.float32)
    mask = np.zeros((1, out_h, out_w), np.float32)
    rows = np.arange(out_h, dtype=np.float32)[:, None] + 0.5
    cols = np.arange(out_w, dtype=np.float32)[None, :] + 0.5
    for u, v, w, h in boxes:
        cu, cv = u / OUTPUT_STRIDE, v / OUTPUT_STRIDE
        col, row = int(np.floor(cu)), int(np.floor(cv))
        if not (0 <= col < out_w and 0 <= row < out_h):
            continue
        sigma = max(0.8, 0.25 * min(w, h) / OUTPUT_STRIDE)
        blob = np.exp(-((cols - cu) ** 2 + (rows - cv) ** 2) / (2.0 * sigma**2))
        heat[0] = np.maximum(heat[0], blob)
        heat[0, row, col] = 1.0
        regression[:, row, col] = (
            cu - (col + 0.5),
            cv - (row + 0.5),
            math.log(max(w, 0.5)),
            math.log(max(h, 0.5)),
        )
        mask[0, row, col] = 1.0
    return heat, regression, mask


def detector_loss(
    output: torch.Tensor, heat: torch.Tensor, regression: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss on the heat map + L1 on offsets and log sizes at the peaks."""
    probability = torch.sigmoid(output[:, _HEAT : _HEAT + 1]).clamp(1e-4, 1 - 1e-4)
    positive = heat >= 1.0
    positives = positive.float().sum().clamp(min=1.0)
    positive_loss = -((1 - probability) ** 2 * torch.log(probability))[positive].sum()
    negative_loss = -((1 - heat) ** 4 * probability**2 * torch.log(1 - probability))[~positive].sum()
    heat_loss = (positive_loss + negative_loss) / positives
    difference = (output[:, _OFFSET_X:] - regression).abs() * mask
    offset_loss = difference[:, :2].sum() / positives
    size_loss = difference[:, 2:].sum() / positives
    return heat_loss + offset_loss + 0.1 * size_loss


def _triple_indices(index: int, count: int) -> list[int]:
    """Frames t−1, t, t+1 of a clip, a clip's end standing in for its missing neighbour."""
    return [max(index - 1, 0), index, min(index + 1, count - 1)]


def mine_false_positives(
    model: TrackNetLite, clips: Sequence[_Clip], threshold: float, radius: float, batch_size: int = 8
) -> np.ndarray:
    """Where the network fires away from every labelled ball: rows (clip, frame, u, v) in input pixels.

    Bootstrapping (Sung & Poggio's hard-negative mining): random crops rarely land
    on the few things that look like a ball — a player's hand or racquet swinging
    past a far, few-pixel ball — so :func:`train_detector` centres a share of its
    crops on these.  A peak within ``radius`` pixels (or half the box) of a label
    is the ball, not a false positive.
    """
    was_training = model.training
    model.eval()
    found: list[tuple[int, int, float, float]] = []
    with torch.inference_mode():
        for clip_index, clip in enumerate(clips):
            count = len(clip.frames)
            for start in range(0, count, batch_size):
                indices = range(start, min(start + batch_size, count))
                stacked = np.stack([stack_frames(clip.frames[_triple_indices(i, count)]) for i in indices])
                peaks = extract_peaks(model(torch.from_numpy(stacked)), threshold, max_candidates=5)
                for index, frame_peaks in zip(indices, peaks, strict=True):
                    boxes = clip.boxes[index]
                    for u, v in zip(frame_peaks.u, frame_peaks.v, strict=True):
                        if len(boxes):
                            reach = np.maximum(radius, 0.5 * boxes[:, 2:4].max(axis=1))
                            if np.any(np.hypot(boxes[:, 0] - u, boxes[:, 1] - v) <= reach):
                                continue
                        found.append((clip_index, index, float(u), float(v)))
    model.train(was_training)
    return np.array(found, dtype=float).reshape(-1, 4)


def _sample(
    clips: list[_Clip], crop: int, rng: np.random.Generator, ball_share: float,
    hard_negatives: np.ndarray | None = None, hard_share: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """One augmented training example: (9, crop, crop) frames and its targets.

    ``ball_share`` of the crops hold a labelled ball, ``hard_share`` are centred
    near one of ``hard_negatives`` (rows of :func:`mine_false_positives`; the
    crop keeps any ball it happens to hold), the rest lie anywhere.
    """
    draw = rng.random()
    if hard_negatives is not None and len(hard_negatives) and draw >= 1.0 - hard_share:
        clip_index, index, u, v = hard_negatives[int(rng.integers(len(hard_negatives)))]
        clip = clips[int(clip_index)]
        return _augmented(clip, int(index), *_crop_holding(clip, u, v, crop, rng), crop, rng)
    clip = clips[int(rng.integers(len(clips)))]
    count, height, width = clip.frames.shape[:3]
    labelled = [i for i, boxes in enumerate(clip.boxes) if len(boxes)]
    if labelled and draw < ball_share:
        index, x0, y0 = _around_ball(clip, labelled, crop, rng)
    else:
        index = int(rng.integers(count))
        x0 = int(rng.integers(0, max(width - crop, 0) + 1))
        y0 = int(rng.integers(0, max(height - crop, 0) + 1))
    return _augmented(clip, index, x0, y0, crop, rng)


def _around_ball(
    clip: _Clip, labelled: Sequence[int], crop: int, rng: np.random.Generator
) -> tuple[int, int, int]:
    """A labelled frame of the clip and a crop origin (x0, y0) that holds its ball."""
    index = labelled[int(rng.integers(len(labelled)))]
    u, v = clip.boxes[index][0, :2]
    return (index, *_crop_holding(clip, u, v, crop, rng))


def _crop_holding(clip: _Clip, u: float, v: float, crop: int, rng: np.random.Generator) -> tuple[int, int]:
    """A crop origin (x0, y0) that puts pixel (u, v) at a random place 15–85 % across the crop."""
    height, width = clip.frames.shape[1:3]
    x0 = int(np.clip(u - rng.uniform(0.15, 0.85) * crop, 0, max(width - crop, 0)))
    y0 = int(np.clip(v - rng.uniform(0.15, 0.85) * crop, 0, max(height - crop, 0)))
    return x0, y0


def _augmented(
    clip: _Clip, index: int, x0: int, y0: int, crop: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The crop at (x0, y0) of frame ``index`` and its neighbours, augmented, with its targets."""
    neighbours = _triple_indices(index, len(clip.frames))
    if rng.random() < 0.05:  # as at a clip's ends, where a frame stands in for its missing neighbour
        neighbours[0 if rng.random() < 0.5 else 2] = index
    if rng.random() < 0.5:  # time runs either way for appearance
        neighbours.reverse()
    images = clip.frames[neighbours, y0 : y0 + crop, x0 : x0 + crop].astype(np.float32)
    boxes = clip.boxes[index].copy()
    if len(boxes):
        boxes[:, 0] -= x0
        boxes[:, 1] -= y0
    crop_h, crop_w = images.shape[1:3]
    if rng.random() < 0.5:  # mirror left-right
        images = images[:, :, ::-1]
        if len(boxes):
            boxes[:, 0] = crop_w - boxes[:, 0]
    # Colour jitter (the same for the three frames), then sensor noise.
    gain = rng.uniform(0.75, 1.25) * rng.uniform(0.9, 1.1, size=3)
    offset = rng.uniform(-20.0, 20.0)
    grey = images.mean(axis=3, keepdims=True)
    saturation = rng.uniform(0.7, 1.3)
    images = grey + (images - grey) * saturation
    images = images * gain + offset + rng.normal(0.0, rng.uniform(0.0, 4.0), images.shape)
    images = np.clip(images, 0.0, 255.0) / 255.0
    stacked = np.concatenate([image.transpose(2, 0, 1) for image in images], axis=0).astype(np.float32)
    heat, regression, mask = _targets(boxes, crop_h, crop_w)
    return stacked, heat, regression, mask


def train_detector(
    data_dirs: Sequence[str | os.PathLike[str]],
    out_path: str | os.PathLike[str],
    epochs: int = 30,
    *,
    steps_per_epoch: int = 50,
    batch_size: int = 32,
    crop: int = 128,
    learning_rate: float = 3e-3,
    ball_share: float = 0.7,
    config: NetworkConfig | None = None,
    seed: int = 0,
    threads: int | None = None,
    time_limit: float | None = None,
    log: Callable[[str], None] | None = print,
    initial: TrackNetLite | None = None,
    hard_share: float = 0.3,
    mining_epochs: Sequence[int] | None = None,
    mining_threshold: float = 0.2,
    mining_radius: float = 3.0,
) -> TrainingReport:
    """Train the heat-map network on rendered recordings (folders with ``labels/``); save to ``out_path``.

    Each step draws ``batch_size`` random crops (``ball_share`` of them around a
    labelled ball, the rest anywhere) with augmentation; AdamW with a cosine
    learning-rate decay over ``epochs × steps_per_epoch`` steps.  ``time_limit``
    (seconds) stops early (the weights so far are saved).  ``initial`` continues
    from a network instead of random weights.  After each epoch in
    ``mining_epochs`` (counted from 1) the network is run over every training
    frame and its false positives above ``mining_threshold``
    (:func:`mine_false_positives`) replace the hard negatives that ``hard_share``
    of the later crops are centred on; by default after each quarter of the
    epochs but the last (the shipped weights' recipe: 10, 20 and 30 of 40).
    """
    if not data_dirs:
        raise InputError("<data_dirs>", None, None, "no training recordings given")
    if epochs < 1 or steps_per_epoch < 1 or batch_size < 1 or crop < 16:
        raise ValueError("epochs, steps_per_epoch and batch_size must be positive, crop at least 16")
    if not 0.0 <= hard_share <= 1.0 - ball_share:
        raise ValueError("hard_share must lie in [0, 1 - ball_share]")
    if mining_epochs is None:
        mining_epochs = tuple(quarter * epochs // 4 for quarter in (1, 2, 3))
    started = time.perf_counter()
    if threads is not None:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = initial if initial is not None else TrackNetLite(config)
    clips = [load_training_clip(path, model.config.input_width) for path in data_dirs]
    model.train()
    total_steps = epochs * steps_per_epoch
    optimiser = torch.optim.AdamW(model.parameters(), lr=learning_rate, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=learning_rate, total_steps=total_steps, pct_start=0.05
    )
    losses: list[float] = []
    hard_negatives: np.ndarray | None = None
    mined: list[int] = []
    step = 0
    for epoch in range(epochs):
        epoch_losses = []
        for _ in range(steps_per_epoch):
            samples = [
                _sample(clips, crop, rng, ball_share, hard_negatives, hard_share) for _ in range(batch_size)
            ]
            inputs, heat, regression, mask = (
                torch.from_numpy(np.stack(part)) for part in zip(*samples, strict=True)
            )
            loss = detector_loss(model(inputs), heat, regression, mask)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            step += 1
            epoch_losses.append(float(loss.detach()))
            if time_limit is not None and time.perf_counter() - started > time_limit:
                break
        losses.append(float(np.mean(epoch_losses)))
        if log is not None:
            log(f"epoch {epoch + 1}/{epochs}: loss {losses[-1]:.4f} ({time.perf_counter() - started:.0f} s)")
        if epoch + 1 in mining_epochs and epoch + 1 < epochs and hard_share > 0.0:
            hard_negatives = mine_false_positives(model, clips, mining_threshold, mining_radius)
            mined.append(len(hard_negatives))
            if log is not None:
                log(f"mined {len(hard_negatives)} false positives ({time.perf_counter() - started:.0f} s)")
        if time_limit is not None and time.perf_counter() - started > time_limit:
            if log is not None:
                log(f"time limit {time_limit:.0f} s reached after {step} of {total_steps} steps")
            break
    model.eval()
    seconds = time.perf_counter() - started
    notes = {
        "recordings": [os.fspath(path) for path in data_dirs],
        "steps": step,
        "batch_size": batch_size,
        "crop": crop,
        "seconds": seconds,
        "final_loss": losses[-1],
        "hard_share": hard_share,
        "mined_false_positives": mined,
        "config": asdict(model.config),
    }
    save_weights(out_path, model, notes)
    return TrainingReport(
        out_path=os.fspath(out_path),
        recordings=len(clips),
        frames=sum(len(clip.frames) for clip in clips),
        labelled_frames=sum(sum(1 for boxes in clip.boxes if len(boxes)) for clip in clips),
        steps=step,
        seconds=seconds,
        first_loss=losses[0],
        last_loss=losses[-1],
        losses=tuple(losses),
    )


def fit_disc_head(
    model: TrackNetLite,
    data_dirs: Sequence[str | os.PathLike[str]],
    steps: int = 400,
    *,
    batch_size: int = 24,
    crop: int = 64,
    learning_rate: float = 1e-2,
    seed: int = 0,
    threads: int | None = None,
    log: Callable[[str], None] | None = print,
) -> tuple[TrackNetLite, float]:
    """The network with its disc map fitted on rendered recordings; the final mean |log error|.

    A box spans the ball's streak over the exposure, so its short side overstates
    the ball's disc wherever the ball crosses both image axes, and a depth
    sampler that reads the box as the disc expects the ball nearer than it is.
    The disc map (``config.disc``) regresses the disc diameter itself, learned
    from the renderer's truth (``ball_render.csv``: the ball's depth, hence its
    disc).  Only the small disc head trains (L1 on the log diameter at the
    ball's cell); the rest of the network is frozen in evaluation mode, so its
    heat map, offsets and boxes — and every detection — stay bit for bit.
    """
    if steps < 1 or batch_size < 1 or crop < 16:
        raise ValueError("steps and batch_size must be positive, crop at least 16")
    if threads is not None:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if not model.config.disc:
        widened = TrackNetLite(replace(model.config, disc=True))
        missing, unexpected = widened.load_state_dict(model.state_dict(), strict=False)
        assert not unexpected and all(key.startswith("disc_head.") for key in missing)
        model = widened
    assert model.disc_head is not None
    clips = [load_training_clip(path, model.config.input_width) for path in data_dirs]
    known = [(clip, np.flatnonzero(np.isfinite(clip.discs))) for clip in clips if clip.discs is not None]
    usable = [(clip, frames.tolist()) for clip, frames in known if frames.size]
    if not usable:
        raise InputError(data_dirs[0], None, "ball_render.csv", "no recording has the rendered ball's depth")
    model.eval()
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    parameters = list(model.disc_head.parameters())
    for parameter in parameters:
        parameter.requires_grad_(True)
    optimiser = torch.optim.AdamW(parameters, lr=learning_rate, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=learning_rate, total_steps=steps, pct_start=0.1
    )
    error = float("nan")
    for step in range(steps):
        inputs, targets, masks = [], [], []
        for _ in range(batch_size):
            clip, frames = usable[int(rng.integers(len(usable)))]
            index, x0, y0 = _around_ball(clip, frames, crop, rng)
            stacked, _, _, mask = _augmented(clip, index, x0, y0, crop, rng)
            inputs.append(stacked)
            masks.append(mask)
            targets.append(np.full_like(mask, math.log(float(clip.discs[index]))))  # type: ignore[index]
        mask = torch.from_numpy(np.stack(masks))
        output = model(torch.from_numpy(np.stack(inputs)))[:, _LOG_DISC : _LOG_DISC + 1]
        loss = ((output - torch.from_numpy(np.stack(targets))).abs() * mask).sum() / mask.sum().clamp(min=1.0)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        error = float(loss.detach())
        if log is not None and (step + 1) % 100 == 0:
            log(f"disc head step {step + 1}/{steps}: mean |log error| {error:.3f}")
    for parameter in model.parameters():
        parameter.requires_grad_(True)
    model.eval()
    return model, error


def add_disc_head(
    weights: str | os.PathLike[str],
    data_dirs: Sequence[str | os.PathLike[str]],
    steps: int = 400,
    *,
    seed: int = 0,
    threads: int | None = None,
    log: Callable[[str], None] | None = print,
) -> float:
    """:func:`fit_disc_head` on the network in ``weights``, written back with its notes; the error."""
    model, notes = load_weights(weights)
    model, error = fit_disc_head(model, data_dirs, steps, seed=seed, threads=threads, log=log)
    save_weights(weights, model, {**notes, "disc_head": {"steps": steps, "final_error": error}})
    return error
