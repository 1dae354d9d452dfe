"""Other vehicles: cars that move on their own through a synthetic world.

Flow-based odometry reads the camera's motion from how the whole image moves; a car that moves
by itself breaks that. A family's :class:`vocal_jax.synth.worlds.Traffic` puts a car ahead in
the camera's lane, whose distance ahead varies smoothly with the distance driven (so it stops
when the camera stops), and oncoming cars in the lane to the left, each at its own constant
speed. Cars follow the road's stations (:class:`vocal_jax.synth.road.Road`), and their texture
is fixed to their body, so their image motion is exactly the one their own motion and the
camera's induce. :func:`layer` builds the moving world of one instant, drawn over the static
world by depth (:class:`vocal_jax.synth.dataset.Frames`). The labels stay the camera's
motion: what the model must learn to ignore.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vocal_jax.synth import scene
from vocal_jax.synth.render import Polygons, make_polygons
from vocal_jax.synth.road import Road
from vocal_jax.synth.worlds import CAR, LANE_OFFSET, Family

GAP_WAVELENGTH = (80.0, 400.0)
"""Range of the distance driven (m) over which the lead car's gap goes through one cycle."""
TRAFFIC_STREAM = 0x7AF
"""The traffic draws from its own stream of the sequence's seed."""


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """A car on the road.

    Attributes:
      size: (width, length, height) in metres.
      lateral: signed distance (m) of its centre from the path, positive to the right.
      s: (n,) its arc length along the road's stations at each frame.
      gain: brightness gain and offset of its body.
    """

    size: tuple[float, float, float]
    lateral: float
    s: np.ndarray
    gain: tuple[float, float]


def plan(r: Road, family: Family, *, seed: int) -> list[Vehicle]:
    """The vehicles of a sequence, at every frame.

    Args:
      r: the road of the sequence's path.
      family: its world family (``family.traffic`` sets the traffic).
      seed: the sequence's seed.

    Returns:
      The vehicles (none for a family without traffic).

    >>> from vocal_jax.synth.paths import car_path
    >>> from vocal_jax.synth.road import road
    >>> from vocal_jax.synth.worlds import family
    >>> plan(road(car_path(10, seed=0)), family("street"), seed=0)
    []
    """
    traffic = family.traffic
    rng = np.random.default_rng([seed, TRAFFIC_STREAM])
    n = len(r.frame_s)
    out = []
    size = lambda: tuple(float(rng.uniform(*lim)) for lim in CAR)  # noqa: E731
    gain = lambda: (float(rng.uniform(*scene.OBJECT_GAIN[0])), float(rng.uniform(*scene.OBJECT_GAIN[1])))  # noqa: E731
    if traffic.lead and rng.random() < traffic.lead:
        lo, hi = traffic.lead_gap
        k, phase = 2 * np.pi / rng.uniform(*GAP_WAVELENGTH), rng.uniform(0, 2 * np.pi)
        gap = lo + (hi - lo) * (0.5 + 0.5 * np.sin(k * (r.frame_s - r.frame_s[0]) + phase))
        out.append(Vehicle(size(), 0.0, r.frame_s + gap, gain()))
    length = r.frame_s[-1] - r.frame_s[0]
    for _ in range(rng.poisson(traffic.oncoming * max(length, 50.0) / 100.0) if traffic.oncoming else 0):
        speed = rng.uniform(*traffic.speed) / 10.0  # m per frame at 10 Hz
        meet = rng.uniform(0, n - 1)  # the frame at which it passes the camera
        s_meet = np.interp(meet, np.arange(n), r.frame_s)
        out.append(Vehicle(size(), -LANE_OFFSET, s_meet - speed * (np.arange(n) - meet), gain()))
    return out


def body(v: Vehicle, r: Road, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Where vehicle ``v`` is at fractional frame ``t`` (levelled frame): its centre on the
    ground, forward and right axes (unit, horizontal), and its ground height. Between frames
    its arc length is interpolated, beyond the ends extrapolated."""
    n = len(v.s)
    if n == 1:
        s = float(v.s[0])
    else:
        j = min(max(int(np.floor(t)), 0), n - 2)
        s = float(v.s[j] + (t - j) * (v.s[j + 1] - v.s[j]))
    at = r.at(np.array([s]))
    along, across = at["tangent"][0], at["right"][0]
    return at["pos"][0] + v.lateral * across, along, across, float(at["ground"][0])


def body_pose(v: Vehicle, r: Road, t: float) -> np.ndarray:
    """(4, 4) world-from-body transform of vehicle ``v`` at fractional frame ``t`` (body axes:
    forward, right, down): a point of the car at X_b is at ``body_pose @ X_b`` in the world."""
    centre, along, across, _ = body(v, r, t)
    out = np.eye(4)
    out[:3, :3] = r.level.T @ np.stack([along, across, np.cross(along, across)], axis=1)
    out[:3, 3] = r.level.T @ centre
    return out


def layer(vehicles: list[Vehicle], r: Road, t: float, world: Polygons) -> Polygons | None:
    """The moving world at fractional frame ``t``: each vehicle a textured box (None: no vehicle).

    ``world`` lends its materials and sky (the sky is not drawn for a layer). A face's texture
    axes are the car's own, so the texture rides with it.
    """
    if not vehicles:
        return None
    polys, axes, gains = [], [], []
    up = np.array([0.0, -1.0, 0.0])
    for v in vehicles:
        centre, along, across, ground = body(v, r, t)
        for f in scene.box(centre, along, across, v.size, ground + scene.FOOT * 0.3):
            normal = np.cross(f, np.roll(f, -1, axis=0)).sum(axis=0)
            # The two body axes across the face: texture coordinates fixed to the car.
            basis = sorted((along, across, up), key=lambda a: abs(a @ normal))[:2]
            axes.append([[*a, -(a @ centre)] for a in basis])
            polys.append(f)
            gains.append(v.gain)
    vertices = np.stack(polys) @ r.level
    tex = np.array(axes)
    tex[:, :, :3] = tex[:, :, :3] @ r.level
    material = np.full(len(polys), scene.OBJECT)
    return make_polygons(vertices, tex, material, world.materials, world.sky, two_sided=np.zeros(len(polys), bool), gain=np.array(gains))
