"""factors._single: the plain-float one-row path gives the batched path's numbers, bit for bit."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from factors import (
    BallisticModel,
    ContactPlane,
    PinholeRig,
    _single,
    contact_time,
    motion_residual,
    pixel_depth_residual,
    pixel_residual,
    predict_pixel_depth,
    propagate_bounce,
    propagate_bounce_with_jacobians,
)
from factors.bounce import _locate_contact, contact_gap
from factors.gtsam_adapters import motion_factor

RADIUS = 0.028575
DRAGS = [0.0, 0.0194, 0.1]


def random_gravity(rng: np.random.Generator) -> np.ndarray:
    return np.array([0.0, 0.0, -9.81]) if rng.random() < 0.5 else rng.normal(scale=6.0, size=3)


def assert_rows_equal(batched: tuple[np.ndarray, ...], single: tuple[np.ndarray, ...], row: int) -> None:
    """Exactly equal (so in particular within 1e-12): the same float operations in the same order."""
    assert len(batched) == len(single)
    for batch_part, single_part in zip(batched, single, strict=True):
        np.testing.assert_array_equal(single_part, batch_part[row])


@pytest.mark.parametrize("drag", DRAGS)
@pytest.mark.parametrize("max_step", [1 / 60, 1 / 120])
def test_one_row_motion_equals_the_batch(drag: float, max_step: float) -> None:
    rng = np.random.default_rng(int(drag * 1e4) + int(1 / max_step))
    rows = 12
    for _ in range(4):
        model = BallisticModel(random_gravity(rng), drag=drag, max_step=max_step)
        positions, velocities = rng.uniform(-3, 3, (rows, 3)), rng.normal(scale=25.0, size=(rows, 3))
        states = np.concatenate([positions, velocities], axis=1)
        states[0, 3:] = 0.0  # at rest: the |v| → 0 limit of the drag Jacobian
        dts = rng.choice([1 / 60, 1 / 30, 0.0, -0.05, 0.013, 0.2, rng.uniform(-0.05, 0.3)], size=rows)
        propagated = model.propagate(states, dts)
        jacobians = model.propagate_with_jacobians(states, dts)
        sensitivities = model.propagate_with_sensitivities(states, dts)
        # A few rows go row by row through the plain-float path; a dozen through numpy.
        few = model.propagate_with_sensitivities(states[:3], dts[:3])
        for batch_part, few_part in zip(sensitivities, few, strict=True):
            np.testing.assert_array_equal(few_part, batch_part[:3])
        for row in range(rows):
            x, dt = states[row], dts[row]
            np.testing.assert_array_equal(model.propagate(x, dt), propagated[row])
            assert_rows_equal(jacobians, model.propagate_with_jacobians(x, dt), row)
            assert_rows_equal(sensitivities, model.propagate_with_sensitivities(x, float(dt)), row)
            # A (1, 6) call with a (1,) dt takes the same path and keeps the batch axis.
            one = model.propagate_with_jacobians(x[None, :], np.array([dt]))
            assert one[0].shape == (1, 6) and one[1].shape == (1, 6, 6)
            assert_rows_equal(jacobians, tuple(part[0] for part in one), row)


def states_meeting(plane: ContactPlane, rng: np.random.Generator, rows: int, dt: float) -> np.ndarray:
    """States whose straight path meets the plane between 0.3·dt before and 0.3·dt after the interval."""
    normal = plane.normal
    velocity = rng.normal(scale=15.0, size=(rows, 3))
    normal_speed = velocity @ normal
    velocity -= np.outer(np.where(normal_speed > 0, 2 * normal_speed, 0.0), normal)  # approaching
    velocity -= np.outer(rng.uniform(0.05, 5.0, rows), normal)
    time_to_contact = rng.uniform(-0.3, 1.3, rows) * dt
    contact_point = rng.normal(size=(rows, 3))
    contact_point -= np.outer(contact_point @ normal - plane.offset, normal)  # onto the plane
    return np.concatenate([contact_point - velocity * time_to_contact[:, None], velocity], axis=1)


@pytest.mark.parametrize("drag", DRAGS)
def test_one_row_bounce_and_contact_time_equal_the_batch(drag: float) -> None:
    rng = np.random.default_rng(17 + int(drag * 1e4))
    rows = 10
    for dt in (1 / 60, 1 / 30, 0.013, 0.2):
        model = BallisticModel(random_gravity(rng), drag=drag)
        plane = ContactPlane(rng.normal(size=3), rng.uniform(-2, 2))
        states = states_meeting(plane, rng, rows, dt)
        restitution = rng.uniform(0.3, 1.0, rows)
        friction = rng.uniform(0.0, 0.5, rows)
        bounced = propagate_bounce_with_jacobians(model, states, dt, plane, restitution, friction)
        final = propagate_bounce(model, states, dt, plane, restitution, friction)
        tau = contact_time(model, states, dt, plane)
        assert np.isfinite(tau).any() and np.isnan(tau).any()  # contacts inside and outside the interval
        few = propagate_bounce_with_jacobians(model, states[:4], dt, plane, restitution[:4], friction[:4])
        for batch_part, few_part in zip(bounced, few, strict=True):
            np.testing.assert_array_equal(few_part, batch_part[:4])
        np.testing.assert_array_equal(contact_time(model, states[:4], dt, plane), tau[:4])
        for row in range(rows):
            x, e, mu = states[row], float(restitution[row]), float(friction[row])
            assert_rows_equal(bounced, propagate_bounce_with_jacobians(model, x, dt, plane, e, mu), row)
            np.testing.assert_array_equal(propagate_bounce(model, x, dt, plane, e, mu), final[row])
            np.testing.assert_array_equal(contact_time(model, x, dt, plane), tau[row])
            one = propagate_bounce_with_jacobians(model, x[None, :], np.array([dt]), plane, e, mu)
            assert_rows_equal(bounced, tuple(part[0] for part in one), row)


@pytest.mark.parametrize("drag", DRAGS)
def test_one_row_contact_gap_equals_the_batch(drag: float) -> None:
    """A few rows' contact gap, read from the remembered one-row contacts, is the batched gap:
    contacts inside the interval, ahead of it and behind it, bit for bit."""
    rng = np.random.default_rng(29 + int(drag * 1e4))
    rows = 12
    for dt in (1 / 60, 0.013, 0.2):
        model = BallisticModel(random_gravity(rng), drag=drag)
        plane = ContactPlane(rng.normal(size=3), rng.uniform(-2, 2))
        states = states_meeting(plane, rng, rows, dt)
        gap, d_gap = contact_gap(model, states, dt, plane)
        assert np.any(gap == 0.0) and np.any(gap != 0.0)
        for start in range(0, rows, 3):
            few_gap, few_d_gap = contact_gap(model, states[start : start + 3], dt, plane)
            np.testing.assert_array_equal(few_gap, gap[start : start + 3])
            np.testing.assert_array_equal(few_d_gap, d_gap[start : start + 3])


def test_remembered_contacts_are_the_computed_ones_and_the_memo_stays_bounded(monkeypatch) -> None:
    rng = np.random.default_rng(3)
    model = BallisticModel(np.array([0.0, 0.0, -9.81]), drag=0.0194)
    plane = ContactPlane(np.array([0.0, 0.0, 1.0]), 0.0)
    monkeypatch.setattr(_single, "CONTACT_MEMO_SIZE", 16)
    states = states_meeting(plane, rng, 40, 1 / 60)
    for _ in range(2):  # the second round reads what the first remembered (or recomputes it)
        for row in states.tolist():
            args = (model._constants, row, 1 / 60, 1, plane._data.normal, plane.offset)
            assert _single.locate_contact(*args) == _single._locate_contact(*args)
            assert len(_single._contacts) <= 16


def test_reach_test_skips_only_planes_the_path_cannot_cross() -> None:
    """contact_time with its out-of-reach shortcut equals the full node search on every row."""
    rng = np.random.default_rng(5)
    model = BallisticModel(np.array([0.0, 9.81, 0.0]), drag=0.0194)
    rows = 3000
    states = np.concatenate([rng.uniform(-2, 2, (rows, 3)), rng.normal(scale=35.0, size=(rows, 3))], 1)
    floor = ContactPlane(np.array([0.0, -1.0, 0.0]), -1.0)
    for plane in (floor, ContactPlane(np.array([1.0, 0.3, 0.0]), -1.5)):
        for dt in (1 / 60, 0.1):
            tau = contact_time(model, states, dt, plane)
            count = int(np.ceil(dt / model.max_step - 1e-9))
            substep = np.full(rows, dt / count)
            slot, offset, found = _locate_contact(model, states, substep, count, plane)
            full_search = np.where(found, slot * substep + offset, np.nan)
            np.testing.assert_array_equal(tau, full_search)
            assert 0 < np.isfinite(tau).sum() < rows


def test_one_row_measurements_equal_the_batch() -> None:
    rng = np.random.default_rng(8)
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation *= np.sign(np.linalg.det(rotation))
    rig = PinholeRig(1050.0, 1040.0, 640.0, 360.0, rotation, rng.normal(size=3), RADIUS)
    camera = np.column_stack([rng.uniform(-1, 1, 20), rng.uniform(-0.6, 0.6, 20), rng.uniform(0.5, 9.0, 20)])
    states = np.concatenate([camera @ rotation.T + rig.translation, rng.normal(size=(20, 3))], axis=1)
    measured = rng.normal(size=(20, 3))
    batched = pixel_depth_residual(rig, states, measured)
    pixels = pixel_residual(rig, states, measured[:, :2])
    predicted = predict_pixel_depth(rig, states[:, :3])
    for row in range(20):
        assert_rows_equal(batched, pixel_depth_residual(rig, states[row], measured[row]), row)
        assert_rows_equal(pixels, pixel_residual(rig, states[row], measured[row, :2]), row)
        np.testing.assert_array_equal(predict_pixel_depth(rig, states[row, :3]), predicted[row])


@pytest.mark.parametrize("speed", [80.0, 90.0])
def test_default_substep_keeps_the_rk4_error_far_below_a_micrometre(speed: float) -> None:
    """One RK4 step per 1/60 s frame (the default max_step) against a 256× finer reference."""
    rng = np.random.default_rng(9)
    directions = rng.normal(size=(300, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    states = np.concatenate([np.zeros((300, 3)), speed * directions], axis=1)
    model = BallisticModel(np.array([0.0, 0.0, -9.81]), drag=0.0194)
    fine = replace(model, max_step=model.max_step / 256)
    error = model.propagate(states, 1 / 60) - fine.propagate(states, 1 / 60)
    assert np.linalg.norm(error[:, :3], axis=1).max() < 1e-7
    assert np.linalg.norm(error[:, 3:], axis=1).max() < 1e-7


def test_cached_process_noise_is_a_fresh_copy_equal_to_the_formula() -> None:
    model = BallisticModel(np.zeros(3), accel_psd=2.5)
    first = model.Q(1 / 60)
    first[0, 0] = 123.0  # a caller's in-place change must not reach the cache
    again = model.Q(1 / 60)
    np.testing.assert_array_equal(again, model.Q(np.array([1 / 60]))[0])
    assert again[0, 0] == pytest.approx(2.5 * (1 / 60) ** 3 / 3, rel=1e-15)
    np.testing.assert_array_equal(model.Q(np.float64(-0.05)), model.Q(np.array([-0.05]))[0])
    assert replace(model, accel_psd=1.0).Q(1 / 60)[5, 5] == pytest.approx(1 / 60)


def test_motion_factor_with_estimated_drag_follows_the_drag_variable() -> None:
    model = BallisticModel(np.array([0.0, 9.81, 0.0]), drag=0.0194)
    x_i = np.array([0.1, 0.2, 3.0, 20.0, 3.0, -10.0])
    x_j = model.propagate(x_i, 1 / 60) + 0.01
    keys = [gtsam.symbol("x", 0), gtsam.symbol("x", 1), gtsam.symbol("k", 0)]
    factor = motion_factor(keys[0], keys[1], model, 1 / 60, key_drag=keys[2])
    for drag in (0.0194, 0.03, 0.05, 0.03):
        values = gtsam.Values()
        values.insert(keys[0], x_i)
        values.insert(keys[1], x_j)
        values.insert(keys[2], np.array([drag]))
        residual = motion_residual(replace(model, drag=drag), x_i, x_j, 1 / 60)[0]
        whitened = factor.noiseModel().R() @ residual
        assert factor.error(values) == pytest.approx(0.5 * float(whitened @ whitened), rel=1e-12)
        _, b = factor.linearize(values).jacobian()
        np.testing.assert_allclose(b, -whitened, rtol=1e-12, atol=1e-9)
