"""What every detector shares: the one-ball posterior over a frame's candidates."""

from __future__ import annotations

import itertools

import numpy as np
import torch
from synthetic_rgbd import ball_clip

from fmograph.detect.base import one_ball_confidence
from fmograph.detect.learned import LearnedDetector, LearnedOptions, NetworkConfig, TrackNetLite


def enumerated_posterior(conf: list[float]) -> list[float]:
    """P(peak i is the ball | at most one peak is), enumerating every on/off assignment."""
    weight = np.zeros(len(conf))
    evidence = 0.0
    for states in itertools.product((0, 1), repeat=len(conf)):
        if sum(states) > 1:
            continue
        p = np.prod([c if s else 1.0 - c for c, s in zip(conf, states, strict=True)])
        evidence += p
        weight += p * np.array(states)
    return list(weight / evidence)


def test_one_ball_posterior_matches_enumerating_the_hypotheses() -> None:
    frames = np.array([3, 3, 3, 5, 7, 7])
    conf = np.array([0.9, 0.35, 0.2, 0.6, 0.5, 0.5])
    posterior = one_ball_confidence(frames, conf)
    expected = [*enumerated_posterior([0.9, 0.35, 0.2]), 0.6, *enumerated_posterior([0.5, 0.5])]
    assert np.allclose(posterior, expected, atol=1e-12)
    assert np.isclose(posterior[3], 0.6, rtol=1e-12)  # a lone peak keeps its confidence
    assert posterior[1] < 0.1 < 0.8 < posterior[0]  # a weak rival beside a strong peak falls
    assert posterior[4] == posterior[5] < 0.5
    for frame in (3, 7):
        assert posterior[frames == frame].sum() < 1.0


def test_one_ball_posterior_keeps_saturated_peaks_finite_and_handles_no_rows() -> None:
    posterior = one_ball_confidence(np.array([0, 0, 1]), np.array([1.0, 1.0, 1.0]))
    assert np.all(np.isfinite(posterior))
    assert np.allclose(posterior[:2], 0.5, atol=1e-5) and posterior[2] > 0.999
    assert one_ball_confidence(np.zeros(0, dtype=int), np.zeros(0)).size == 0


def test_learned_detector_reports_the_one_ball_posterior() -> None:
    torch.manual_seed(3)
    model = TrackNetLite(NetworkConfig(channels=(8, 12, 16), input_width=320)).eval()
    clip = ball_clip(5, seed=2)
    frames = [(i, i / 60.0, rgb) for i, rgb in enumerate(clip.frames)]
    options = dict(threshold=0.0, max_candidates=3, static_penalty=0.0)
    alone = LearnedDetector(LearnedOptions(one_ball=False, **options), model=model).detect(frames)
    rivals = LearnedDetector(LearnedOptions(**options), model=model).detect(frames)
    assert np.bincount(alone.frame).max() > 1  # frames with rival peaks, so the posterior can differ
    assert np.array_equal(alone.u, rivals.u) and np.array_equal(alone.frame, rivals.frame)
    assert np.allclose(rivals.conf, one_ball_confidence(alone.frame, alone.conf))
    shared = np.bincount(alone.frame)[alone.frame] > 1
    assert np.all(rivals.conf[shared] < alone.conf[shared])
