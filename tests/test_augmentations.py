"""The training augmentations in flow space (docs/conventions.md §9): each against an
independent route (the exact flow of a plane), and the draws' options checked."""

import numpy as np
import pytest

from vocal_jax.data import augmentations


def _plane_flow(motion: np.ndarray, *, size: int = 33, focal: float = 40.0, depth: float = 10.0) -> np.ndarray:
    """Exact dense flow of the plane z = depth for a camera (principal point at the window
    centre) moving by ``motion`` (x, y, z, roll, pitch, yaw): the independent route."""
    from vocal_jax import geometry

    c = (size - 1) / 2
    u, v = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64))
    points = np.stack([(u - c) / focal * depth, (v - c) / focal * depth, np.full(u.shape, depth)], axis=-1)
    to_next = geometry.invert_se3(geometry.se3_from_6dof(motion))
    moved = points @ to_next[:3, :3].T + to_next[:3, 3]
    return np.stack([focal * moved[..., 0] / moved[..., 2] + c - u, focal * moved[..., 1] / moved[..., 2] + c - v], axis=-1)


def test_mirrored_flow_is_the_flow_of_the_mirrored_motion():
    from vocal_jax import geometry

    rng = np.random.default_rng(3)
    for _ in range(5):
        motion = np.concatenate([rng.normal(scale=0.3, size=3), rng.normal(scale=0.05, size=3)])
        np.testing.assert_allclose(augmentations.mirror_flow(_plane_flow(motion)), _plane_flow(geometry.mirror_6dof(motion)), atol=1e-9)
    # and a batch of windows: each mirrored on its own
    batch = np.stack([_plane_flow(np.array([0.2, 0, 1.0, 0, 0.02, 0])), _plane_flow(np.array([-0.1, 0, 0.5, 0, -0.03, 0.01]))])
    np.testing.assert_array_equal(augmentations.mirror_flow(batch)[1], augmentations.mirror_flow(batch[1]))


def test_flow_of_a_scaled_motion_is_the_scaled_flow_to_first_order():
    """docs/conventions.md §9, the speed scale: s × the flow is the flow of s × the six numbers
    up to second-order terms: for a car's motion per frame over a plane 10 m ahead, within 5 %
    of the flow, and under 15 % of what the factor itself changes."""
    rng = np.random.default_rng(5)
    for s in (0.8, 1.25):
        for _ in range(4):
            motion = np.concatenate([rng.normal(scale=0.05, size=2), [rng.uniform(0.3, 1.2)], rng.normal(scale=0.01, size=3)])
            base, scaled = _plane_flow(motion), _plane_flow(s * motion)
            change = np.abs(scaled - base).mean()
            off = np.abs(scaled - s * base).mean()
            assert off < 0.05 * np.abs(base).mean() and off < 0.15 * change, (s, motion)


def test_dropped_flow_is_zero_on_smooth_blobs_of_the_share_asked():
    """docs/conventions.md §9, the flow dropout: zero on the asked share of the window, where the
    resized field is highest (a few blobs, not scattered pixels), the rest untouched."""
    rng = np.random.default_rng(2)
    window = rng.normal(size=(64, 64, 2)).astype(np.float32) + 3.0  # no zero vectors of its own
    for area in (0.1, 0.3, 0.5):
        field = rng.normal(size=(augmentations.DROPOUT_GRID, augmentations.DROPOUT_GRID))
        out = augmentations.drop_flow(window, field, area)
        zero = (out == 0).all(axis=-1)
        assert abs(zero.mean() - area) < 0.01
        np.testing.assert_array_equal(out[~zero], window[~zero])
        assert (out == 0).any(axis=-1).sum() == zero.sum()  # both components of a vector, never one
        # smooth blobs: the zeroed pixels' 4-neighbours are mostly zeroed too
        inner = zero[1:-1, 1:-1]
        around = zero[:-2, 1:-1] & zero[2:, 1:-1] & zero[1:-1, :-2] & zero[1:-1, 2:]
        assert around[inner].mean() > 0.5  # scattered pixels of the same share: about area⁴
    np.testing.assert_array_equal(augmentations.drop_flow(window, field, 0.0), window)


def test_shortened_road_rows_fall_linearly_to_the_factor_and_never_lengthen():
    """docs/conventions.md §9, the road shortfall: rows above the start untouched, then a factor
    falling linearly from 1 to the bottom row's; every vector only shortened, its direction kept."""
    rng = np.random.default_rng(3)
    window = rng.normal(size=(64, 48, 2)).astype(np.float32)
    for start, factor in ((0.6, 0.2), (0.8, 0.5), (0.95, 1.0)):
        out = augmentations.shorten_road(window, start, factor)
        first = int(np.ceil(start * 64))
        np.testing.assert_array_equal(out[:first], window[:first])
        ratio = out[first:, :, 0] / window[first:, :, 0]
        np.testing.assert_allclose(ratio, np.broadcast_to(ratio[:, :1], ratio.shape), rtol=1e-6)  # one factor a row
        np.testing.assert_allclose(ratio[-1], factor, rtol=1e-6)
        assert np.all(np.diff(ratio[:, 0]) <= 1e-7) and np.all(ratio <= 1.0 + 1e-7)
        np.testing.assert_allclose(np.diff(ratio[:, 0]), (factor - 1.0) / (64 - first), atol=1e-6)  # linear
    np.testing.assert_array_equal(augmentations.shorten_road(window, 0.7, 1.0), window)


def test_options_out_of_range_are_refused_in_one_line():
    for bad, match in ((dict(mirror=1.5), "mirror must be a probability"), (dict(road_shortfall=-0.1), "road_shortfall must be a probability"),
                       (dict(flow_dropout=2.0), "flow_dropout must be a probability"), (dict(speed_scale=0.5), "speed_scale must be in"),
                       (dict(speed_scale=augmentations.MAX_SPEED_SCALE + 0.1), "speed_scale must be in")):
        with pytest.raises(ValueError, match=match):
            augmentations.Augmentations(**bad)
    assert not augmentations.Augmentations().any and augmentations.Augmentations(flow_dropout=0.1).any


def test_each_draw_comes_after_the_ones_before_it():
    """Turning one more augmentation on leaves the earlier ones' draws as they were."""
    idx = np.arange(64)
    mirror_only = augmentations.Augmentations(mirror=0.5).draw(idx, np.random.default_rng(1))
    everything = augmentations.Augmentations(mirror=0.5, speed_scale=1.5, flow_dropout=0.3, road_shortfall=0.5).draw(idx, np.random.default_rng(1))
    np.testing.assert_array_equal(mirror_only[1], everything[1])
    assert 0 < everything[1].sum() < 64 and (everything[2] != 1).all() and 0 < (everything[3] > 0).sum() < 64 and 0 < (everything[6] < 1).sum() < 64
