"""Learned (TrackNet-style) detector: network shapes, peaks, targets, training, weights."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from synthetic_rgbd import ball_clip
from torch import nn

from fmograph.detect.learned import (
    DEFAULT_WEIGHTS,
    LearnedDetector,
    LearnedOptions,
    NetworkConfig,
    TrackNetLite,
    _Clip,
    _sample,
    _targets,
    detector_loss,
    extract_peaks,
    fit_disc_head,
    input_size,
    load_weights,
    mine_false_positives,
    save_weights,
    train_detector,
)
from fmograph.errors import InputError
from fmograph.io.scene import write_scene

TINY = NetworkConfig(channels=(8, 12, 16), input_width=320)


def write_recording(folder: Path, clip) -> None:
    """A recording folder (rgb/*.png, labels/*.txt, timestamps.csv) from a synthetic clip."""
    (folder / "rgb").mkdir(parents=True)
    (folder / "labels").mkdir()
    cam = clip.scene.camera
    rows = ["frame,t"]
    for i, rgb in enumerate(clip.frames):
        cv2.imwrite(str(folder / "rgb" / f"{i:06d}.png"), rgb[..., ::-1])
        size = 2.0 * clip.radius_px[i] + 2.0
        inside = 0 <= clip.u[i] < cam.width and 0 <= clip.v[i] < cam.height
        label = (
            f"0 {clip.u[i] / cam.width:.6f} {clip.v[i] / cam.height:.6f} {size / cam.width:.6f} "
            f"{size / cam.height:.6f}\n"
            if inside
            else ""
        )
        (folder / "labels" / f"{i:06d}.txt").write_text(label)
        rows.append(f"{i},{i / 60.0}")
    (folder / "timestamps.csv").write_text("\n".join(rows) + "\n")


def test_forward_and_backward_shapes() -> None:
    model = TrackNetLite(TINY)
    inputs = torch.rand(2, 9, 64, 96, requires_grad=False)
    output = model(inputs)
    assert output.shape == (2, 5, 32, 48)
    heat, regression, mask = (torch.from_numpy(np.stack(t)) for t in zip(
        _targets(np.array([[40.0, 20.0, 6.0, 4.0]]), 64, 96),
        _targets(np.zeros((0, 4)), 64, 96), strict=True))  # fmt: skip
    loss = detector_loss(output, heat, regression, mask)
    loss.backward()
    assert math.isfinite(float(loss.detach()))
    assert all(p.grad is not None and torch.all(torch.isfinite(p.grad)) for p in model.parameters())
    # The default network stays small (a few hundred kB of weights).
    assert sum(p.numel() for p in TrackNetLite().parameters()) < 200_000


def test_targets_round_trip_through_peak_extraction() -> None:
    boxes = np.array([[41.3, 17.6, 7.0, 5.0], [12.2, 50.9, 4.0, 4.0]])
    heat, regression, mask = _targets(boxes, 64, 96)
    assert mask.sum() == 2 and heat.max() == 1.0
    logit = np.log(np.clip(heat, 1e-6, 1 - 1e-6) / (1 - np.clip(heat, 1e-6, 1 - 1e-6)))
    output = torch.from_numpy(np.concatenate([logit, regression], axis=0)[None])
    (peaks,) = extract_peaks(output, threshold=0.5, max_candidates=5)
    order = np.argsort(peaks.u)
    assert peaks.u[order] == pytest.approx([12.2, 41.3], abs=1e-4)
    assert peaks.v[order] == pytest.approx([50.9, 17.6], abs=1e-4)
    assert peaks.w[order] == pytest.approx([4.0, 7.0], rel=1e-4)
    assert peaks.h[order] == pytest.approx([4.0, 5.0], rel=1e-4)
    assert np.all(peaks.conf > 0.99)
    (one,) = extract_peaks(output, threshold=0.5, max_candidates=1)
    assert len(one.u) == 1
    (none,) = extract_peaks(output - 20.0 * (torch.arange(5) == 0).float()[None, :, None, None], 0.5, 5)
    assert len(none.u) == 0


def test_input_size_keeps_aspect_in_multiples_of_eight() -> None:
    assert input_size(1280, 720, 640) == (640, 360)
    assert input_size(672, 376, 640) == (640, 360)
    assert input_size(1920, 1080, 512) == (512, 288)


def test_training_reduces_the_loss_and_weights_round_trip(tmp_path: Path) -> None:
    clip = ball_clip(12, seed=3)
    write_recording(tmp_path / "clip", clip)
    report = train_detector(
        [tmp_path / "clip"], tmp_path / "w.pt", epochs=5, steps_per_epoch=6, batch_size=6, crop=48,
        learning_rate=1e-2, config=TINY, log=None,
    )  # fmt: skip
    assert report.steps == 30 and report.labelled_frames == 12
    assert report.last_loss < 0.85 * report.first_loss, report.losses
    model, notes = load_weights(tmp_path / "w.pt")
    assert model.config == TINY and notes["steps"] == 30
    assert len(notes["mined_false_positives"]) == 3  # by default after each quarter of 5 epochs: 1, 2, 3
    detector = LearnedDetector(
        LearnedOptions(weights=str(tmp_path / "w.pt"), threshold=0.0, max_candidates=2)
    )
    detections = detector.detect([(i, i / 60.0, rgb) for i, rgb in enumerate(clip.frames)], scene=clip.scene)
    assert detector.last_report.frames == 12
    assert set(detections.frame.tolist()) == set(range(12))  # threshold 0: every frame has its best peaks
    assert np.all(detections.w > 0) and np.all((detections.conf >= 0) & (detections.conf <= 1))


class _FixedHeat(nn.Module):
    """A stand-in network whose heat map peaks at given input pixels (u, v), the same every frame."""

    def __init__(self, points: list[tuple[float, float]]) -> None:
        super().__init__()
        self.points = points

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        batch, _, height, width = frames.shape
        output = torch.full((batch, 5, height // 2, width // 2), -10.0)
        output[:, 1:] = 0.0
        for u, v in self.points:
            output[:, 0, int(v // 2), int(u // 2)] = 3.0
        return output


def test_mining_returns_the_peaks_away_from_the_labelled_ball() -> None:
    frames = np.zeros((4, 64, 96, 3), np.uint8)
    ball = np.array([[41.0, 21.0, 4.0, 4.0]])
    boxes = [ball, ball, np.zeros((0, 4)), ball]
    clips = [_Clip(frames, boxes)]
    model = _FixedHeat([(41.0, 21.0), (81.0, 51.0)]).train()
    mined = mine_false_positives(model, clips, threshold=0.5, radius=3.0, batch_size=3)
    # Every frame's far peak is a false positive; the one on the ball counts only where no ball is labelled.
    far = mined[np.hypot(mined[:, 2] - 81.0, mined[:, 3] - 51.0) < 1.5]
    near = mined[np.hypot(mined[:, 2] - 41.0, mined[:, 3] - 21.0) < 1.5]
    assert far[:, 1].tolist() == [0, 1, 2, 3] and near[:, 1].tolist() == [2]
    assert len(mined) == 5 and np.all(mined[:, 0] == 0)
    assert model.training  # the network is handed back in the mode it came in


def test_hard_negative_crops_hold_the_mined_spot() -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (5, 96, 160, 3), dtype=np.uint8)
    clip = _Clip(frames, [np.array([[20.0, 20.0, 4.0, 4.0]])] * 5)
    hard = np.array([[0.0, 3.0, 130.0, 70.0]])
    for _ in range(20):
        stacked, heat, _, mask = _sample([clip], 48, rng, ball_share=0.0, hard_negatives=hard, hard_share=1.0)
        assert stacked.shape == (9, 48, 48)
        # The crop is the one around (130, 70) (far from the ball: no positive in its targets).
        assert mask.sum() == 0 and heat.max() < 0.01
    # Without hard negatives the same call falls back to crops anywhere.
    stacked, *_ = _sample([clip], 48, rng, ball_share=0.0, hard_negatives=None, hard_share=1.0)
    assert stacked.shape == (9, 48, 48)


def test_training_with_mining_records_what_it_mined(tmp_path: Path) -> None:
    clip = ball_clip(8, seed=2)
    write_recording(tmp_path / "clip", clip)
    report = train_detector(
        [tmp_path / "clip"], tmp_path / "w.pt", epochs=3, steps_per_epoch=2, batch_size=4, crop=48,
        config=TINY, log=None, hard_share=0.2, mining_epochs=(1, 2), mining_threshold=0.0,
    )  # fmt: skip
    _, notes = load_weights(tmp_path / "w.pt")
    # Threshold 0: every frame's peaks away from the ball are mined, at both mining epochs.
    assert len(notes["mined_false_positives"]) == 2 and min(notes["mined_false_positives"]) >= 8
    assert notes["hard_share"] == 0.2 and report.steps == 6
    with pytest.raises(ValueError, match="hard_share"):
        train_detector([tmp_path / "clip"], tmp_path / "x.pt", epochs=1, hard_share=0.5, log=None)


def test_detector_batches_and_edges_match_single_frames() -> None:
    torch.manual_seed(0)
    model = TrackNetLite(TINY).eval()
    clip = ball_clip(7, seed=1)
    frames = [
        (i, i / 60.0, rgb, depth) for i, (rgb, depth) in enumerate(zip(clip.frames, clip.depths, strict=True))
    ]
    options = dict(threshold=0.0, max_candidates=1)
    batched = LearnedDetector(LearnedOptions(batch_size=3, **options), model=model).detect(
        frames, scene=clip.scene
    )
    single = LearnedDetector(LearnedOptions(batch_size=1, **options), model=model).detect(
        frames, scene=clip.scene
    )
    assert batched.frame.tolist() == list(range(7)) == single.frame.tolist()
    assert np.allclose(batched.u, single.u, atol=1e-3) and np.allclose(batched.conf, single.conf, atol=1e-5)
    one = LearnedDetector(LearnedOptions(**options), model=model).detect(frames[:1])
    assert one.frame.tolist() == [0]


def test_missing_or_bad_weights_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="train-detector"):
        load_weights(tmp_path / "nothing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="weights"):
        load_weights(tmp_path / "junk.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="format"):
        load_weights(tmp_path / "other.pt")
    save_weights(tmp_path / "tiny.pt", TrackNetLite(TINY))
    model, _ = load_weights(tmp_path / "tiny.pt")
    assert model.config == TINY


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no shipped weights in data/")
def test_shipped_weights_find_the_ball_on_a_rendered_recording(tmp_path: Path) -> None:
    from fmograph.detect.labels import read_box_labels
    from fmograph.io.recording import read_recording
    from fmograph.metrics import precision_recall_f1
    from fmograph.sim.render import render_recording
    from fmograph.sim.scenarios import make_scenario

    model, notes = load_weights()
    assert notes["steps"] > 0
    shot = make_scenario("5", 11, fps=60.0, resolution="vga", duration=0.8)
    render_recording(shot, tmp_path / "rec", seed=11)
    recording = read_recording(tmp_path / "rec")
    detections = LearnedDetector(model=model).detect(recording.frames(), scene=recording.scene)
    cam = recording.scene.camera
    labels = read_box_labels(tmp_path / "rec", len(recording), cam.width, cam.height)
    confident = detections.subset(detections.conf >= 0.3)
    metrics = precision_recall_f1(
        confident.frame, np.column_stack([confident.u, confident.v]), labels.frame,
        np.column_stack([labels.u, labels.v]), 5.0,
    )  # fmt: skip
    assert metrics["recall"] >= 0.8 and metrics["precision"] >= 0.8, metrics


def test_train_detector_command_mines_and_rejects_bad_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from fmograph.cli import main

    write_recording(tmp_path / "clip", ball_clip(6, seed=4))
    base = ["train-detector", str(tmp_path / "clip"), "--out", str(tmp_path / "w.pt"), "--epochs", "2",
            "--steps", "1", "--batch", "2", "--crop", "32"]  # fmt: skip
    assert main([*base, "--mine-at", "1", "--hard-share", "0.2"]) == 0
    _, notes = load_weights(tmp_path / "w.pt")
    assert notes["steps"] == 2 and notes["hard_share"] == 0.2 and len(notes["mined_false_positives"]) == 1
    # No ball_render.csv: the weights are kept without a disc map, and the command says so.
    assert "disc map not fitted" in capsys.readouterr().err and "disc_head" not in notes
    assert main([*base, "--mine-at", "one"]) == 2
    assert "--mine-at" in capsys.readouterr().err
    assert main([*base, "--hard-share", "0.5"]) == 2


def test_the_disc_head_learns_the_rendered_diameter_and_leaves_the_rest_alone(tmp_path: Path) -> None:
    clip = ball_clip(10, seed=5)
    write_recording(tmp_path / "clip", clip)
    cam = clip.scene.camera
    # The renderer's truth: the ball's near-surface depth, hence its disc (here 2·radius_px).
    depth = cam.fx * clip.scene.ball.radius / clip.radius_px - clip.scene.ball.radius
    rows = ["frame,surface_depth"] + [f"{i},{z:.6f}" for i, z in enumerate(depth)]
    (tmp_path / "clip" / "ball_render.csv").write_text("\n".join(rows) + "\n")
    write_scene(tmp_path / "clip" / "scene.json", clip.scene)
    torch.manual_seed(0)
    model = TrackNetLite(TINY).eval()
    frames = torch.rand(1, 9, 64, 96)
    with torch.no_grad():
        before = model(frames)
    fitted, error = fit_disc_head(model, [tmp_path / "clip"], steps=60, batch_size=6, crop=48, log=None)
    assert fitted.config.disc and fitted.disc_head is not None and model.disc_head is None
    with torch.no_grad():
        after = fitted(frames)
    assert after.shape[1] == 6 and torch.equal(after[:, :5], before)  # heat, offsets and boxes bit for bit
    assert error < 0.5  # mean |log diameter error| at the ball's cell
    save_weights(tmp_path / "disc.pt", fitted)
    loaded, _ = load_weights(tmp_path / "disc.pt")
    assert loaded.config.disc
    # Without the renderer's truth there is nothing to fit.
    (tmp_path / "clip" / "ball_render.csv").unlink()
    with pytest.raises(InputError, match="ball_render"):
        fit_disc_head(model, [tmp_path / "clip"], steps=2, log=None)


def test_the_disc_map_reaches_the_depth_sampler() -> None:
    model = _FixedHeat([(41.0, 21.0)])

    class WithDisc(nn.Module):
        def forward(self, frames: torch.Tensor) -> torch.Tensor:
            output = model(frames)
            disc = torch.full_like(output[:, :1], math.log(3.0))
            return torch.cat([output, disc], dim=1)

    (peaks,) = extract_peaks(WithDisc()(torch.zeros(1, 9, 64, 96)), threshold=0.5, max_candidates=3)
    assert peaks.disc.tolist() == pytest.approx([3.0])
    (plain,) = extract_peaks(model(torch.zeros(1, 9, 64, 96)), threshold=0.5, max_candidates=3)
    assert np.isnan(plain.disc).all()


def test_flip_averaged_maps_make_the_detector_mirror_equivariant() -> None:
    torch.manual_seed(5)
    model = TrackNetLite(TINY).eval()
    clip = ball_clip(6, seed=4)
    width = clip.frames[0].shape[1]
    plain = [(i, i / 60.0, rgb) for i, rgb in enumerate(clip.frames)]
    mirrored = [(i, i / 60.0, np.ascontiguousarray(rgb[:, ::-1])) for i, rgb in enumerate(clip.frames)]
    options = dict(threshold=0.0, max_candidates=3, static_penalty=0.0)

    def run(frames: list, flip_average: bool) -> np.ndarray:
        detector = LearnedDetector(LearnedOptions(flip_average=flip_average, **options), model=model)
        found = detector.detect(frames)
        order = np.lexsort((-found.conf, found.frame))
        return np.column_stack([found.frame, found.u, found.v, found.conf])[order]

    direct, reflected = run(plain, True), run(mirrored, True)
    assert direct.shape == reflected.shape and len(direct) > 6
    assert np.array_equal(direct[:, 0], reflected[:, 0])
    assert np.allclose(direct[:, 1], width - reflected[:, 1], atol=1e-3)
    assert np.allclose(direct[:, 2], reflected[:, 2], atol=1e-3)
    assert np.allclose(direct[:, 3], reflected[:, 3], rtol=1e-5, atol=0.0)
    # the plain network is not mirror-equivariant, so the checks above can fail
    single, single_reflected = run(plain, False), run(mirrored, False)
    assert not np.allclose(single[:, 3], single_reflected[:, 3], rtol=1e-5, atol=0.0)
