"""The ground of a synthetic world and what is laid on it: the height field, markings, pavement.

The ground is a height field on a grid of ``GROUND_CELL`` m cells around the whole path
(:mod:`vocal_jax.synth.road`), ``CAMERA_HEIGHT`` below the cameras on average. What a family
paints or lays on it follows the road: straight pieces within centimetres of the curve and of the
ground (:func:`vocal_jax.synth.road.chords`), cut where they would fold over on the inner side of
a tight turn, lifted a little above the ground so that they never z-fight with it: the road
markings (``MARKING_LIFT``), hatched paint, and a pavement of its own texture (``PAVEMENT_LIFT``,
below the markings) for families whose ground beyond the road is a verge. The scene
(:mod:`vocal_jax.synth.scene`) gives each its material.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from vocal_jax.synth.road import FOLD_MIN, STATION_STEP, Road, chords, unfolded_runs
from vocal_jax.synth.worlds import Family

GROUND_CELL, GROUND_RADIUS, GROUND_SMOOTH = 12.0, 45.0, 8.0
"""Ground grid cell (m); the grid covers cells within GROUND_RADIUS of the path; heights are a
Gaussian (σ = GROUND_SMOOTH m) average of the ground under the path."""
PLANAR_TOL = 1e-3
"""A ground cell is one quad when its corners are this coplanar (m), else two triangles."""
GROUND_NEIGHBOURS = 64
"""Stations averaged into the height of each ground-grid corner."""
_CELL_CORNERS = ((0, 0), (1, 0), (1, 1), (0, 1))
PAINT_GREY = 200
"""The paint material's one grey: road markings are flat (one mip level, so a marking is drawn
in one piece at any depth), each marking's gain sets its own grey."""
MARKING_PIECE, MARKING_TOL, MARKING_LIFT, MARKING_JITTER = 12.0, 0.01, 0.02, 15.0
"""A road marking's longest straight piece (m), its largest deviation (m) from the curve and the
ground, its height (m) above the ground (so it never z-fights with it), and how far its grey
varies between worlds."""
PAVEMENT_STRIP, PAVEMENT_LIFT = 2.0, 0.01
"""A pavement is laid in strips at most this wide (m), this far (m) above the ground (and below
the markings, MARKING_LIFT)."""


def height_field(st: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[tuple[int, int], float]]:
    """The ground grid: (c, 2) integer cells within GROUND_RADIUS of the stations, and the
    height (levelled y) of every cell corner."""
    xz = st["pos"][:, [0, 2]]
    lo = np.floor((xz.min(axis=0) - GROUND_RADIUS) / GROUND_CELL).astype(int)
    hi = np.ceil((xz.max(axis=0) + GROUND_RADIUS) / GROUND_CELL).astype(int)
    ix, iz = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
    cells = np.stack([ix.ravel(), iz.ravel()], axis=1)
    dist, _ = cKDTree(xz).query((cells + 0.5) * GROUND_CELL)
    cells = cells[dist <= GROUND_RADIUS]
    corners = np.unique(np.concatenate([cells + d for d in _CELL_CORNERS]), axis=0)
    k = min(GROUND_NEIGHBOURS, len(st["s"]))
    d, nearest = cKDTree(xz).query(corners * GROUND_CELL, k=k)
    d, nearest = d.reshape(len(corners), k), nearest.reshape(len(corners), k)
    w = np.exp(-(d**2 - d[:, :1] ** 2) / (2 * GROUND_SMOOTH**2))
    return cells, {tuple(c): h for c, h in zip(corners.tolist(), (w * st["ground"][nearest]).sum(1) / w.sum(1))}


def ground_polygons(cells: np.ndarray, height: dict[tuple[int, int], float]) -> list[np.ndarray]:
    """Height-field cells (quads, or the triangle pairs (v0, v1, v2), (v0, v2, v3) where not planar)."""
    polys = []
    for cx, cz in cells.tolist():
        v = [np.array([(cx + dx) * GROUND_CELL, height[(cx + dx, cz + dz)], (cz + dz) * GROUND_CELL]) for dx, dz in _CELL_CORNERS]
        if abs(v[0][1] + v[2][1] - v[1][1] - v[3][1]) < PLANAR_TOL:
            polys.append(np.stack(v))
        else:
            polys += [np.stack([v[0], v[1], v[2], v[2]]), np.stack([v[0], v[2], v[3], v[3]])]
    return polys


def ground_height(xz: np.ndarray, height: dict[tuple[int, int], float]) -> np.ndarray:
    """(n,) height (levelled y) of the ground polygons of :func:`ground_polygons` at points ``xz`` (n, 2).

    A cell's triangles are (v0, v1, v2) where its local u ≥ w and (v0, v2, v3) elsewhere; on a
    planar quad the two agree to within PLANAR_TOL.
    """
    cell = np.floor(xz / GROUND_CELL).astype(int)
    u, w = (xz / GROUND_CELL - cell).T
    h = np.array([[height[(cx + dx, cz + dz)] for dx, dz in _CELL_CORNERS] for cx, cz in cell.tolist()]).reshape(-1, 4)
    lower = h[:, 0] + u * (h[:, 1] - h[:, 0]) + w * (h[:, 2] - h[:, 1])
    upper = h[:, 0] + u * (h[:, 2] - h[:, 3]) + w * (h[:, 3] - h[:, 0])
    return np.where(u >= w, lower, upper)


def markings(rng: np.random.Generator, r: Road, family: Family, height: dict[tuple[int, int], float]) -> tuple[list[np.ndarray], list[tuple[float, float]]]:
    """The family's road markings: straight quads (at most MARKING_PIECE m, within MARKING_TOL of
    the curve) MARKING_LIFT above the ground, of paint at each marking's grey (each world draws
    its dash phases and its paint's grey ± MARKING_JITTER).

    Returns:
      polygons (4, 3), wound to face up, and their brightness gains.
    """
    polys, gains = [], []
    end = r.stations["s"][-1]
    for mark in family.markings:
        gain = ((mark.grey + rng.uniform(-MARKING_JITTER, MARKING_JITTER)) / PAINT_GREY, 0.0)
        if mark.dash is None:
            spans = [(0.0, end)]
        else:
            period = mark.dash[0] + mark.dash[1]
            starts = np.arange(rng.uniform(0.0, period), end - mark.dash[0], period)
            spans = [(a, a + mark.dash[0]) for a in starts]
        for a, b in spans:
            quads = _band(r, height, mark.lateral, mark.width, a, b, MARKING_LIFT)
            polys += quads
            gains += [gain] * len(quads)
    return polys, gains


def _band(r: Road, height: dict[tuple[int, int], float], lateral: float, width: float, a: float, b: float, lift: float) -> list[np.ndarray]:
    """Flat quads (4, 3) of a band ``width`` m wide centred ``lateral`` m right of the path, from
    arc length ``a`` to ``b``, ``lift`` m above the ground, wound to face up; cut where its
    offset line folds over (the inner side of a tight turn)."""
    s = np.append(np.arange(a, b, STATION_STEP), b)
    st = r.at(s)
    ok = 1.0 - lateral * np.interp(s, r.stations["s"], r.stations["curvature"]) >= FOLD_MIN
    centre = st["pos"] + lateral * st["right"]
    centre[:, 1] = ground_height(centre[:, [0, 2]], height) - lift
    half = 0.5 * width * st["right"]
    polys = []
    for run in unfolded_runs(ok):
        for i, j in (run[[p, q]] for p, q in chords(centre[run], MARKING_TOL, MARKING_PIECE)):
            quad = np.stack([centre[i] - half[i], centre[i] + half[i], centre[j] + half[j], centre[j] - half[j]])
            quad[:, 1] = ground_height(quad[:, [0, 2]], height) - lift
            polys.append(_face_up(quad))
    return polys


def _face_up(quad: np.ndarray) -> np.ndarray:
    """The quad wound so that its visible side faces up (y is down)."""
    normal = np.cross(quad, np.roll(quad, -1, axis=0)).sum(axis=0)
    return quad if normal[1] < 0 else quad[::-1].copy()


def pavement(r: Road, family: Family, height: dict[tuple[int, int], float]) -> list[np.ndarray]:
    """The family's asphalt across its pavement's lateral extent, in strips of at most
    PAVEMENT_STRIP m, PAVEMENT_LIFT above the ground (the verges beyond it are the ground)."""
    if family.pavement is None:
        return []
    left, right = family.pavement.lateral
    count = int(np.ceil((right - left) / PAVEMENT_STRIP))
    width = (right - left) / count
    end = r.stations["s"][-1]
    return [quad for k in range(count) for quad in _band(r, height, left + (k + 0.5) * width, width, 0.0, end, PAVEMENT_LIFT)]


def hatches(rng: np.random.Generator, r: Road, family: Family, height: dict[tuple[int, int], float]) -> list[np.ndarray]:
    """The family's hatched paint: slanted bars across its band, in stretches along the road."""
    hatch = family.hatch
    if hatch is None:
        return []
    (a, b), end = hatch.band, r.stations["s"][-1]
    slant = (b - a) / np.tan(np.radians(hatch.angle))  # how far along the road a bar runs
    along = hatch.stripe / np.sin(np.radians(hatch.angle))  # a bar's width along the road
    polys = []
    start = rng.uniform(0.0, hatch.spacing[1])
    while start < end:
        length = rng.uniform(*hatch.length)
        for s0 in np.arange(start, min(start + length, end - slant - along), along + hatch.gap):
            s = np.array([s0, s0 + along, s0 + along + slant, s0 + slant])
            lat = np.array([a, a, b, b])
            curvature = np.interp(s, r.stations["s"], r.stations["curvature"])
            if (1.0 - lat * curvature < FOLD_MIN).any():
                continue
            st = r.at(s)
            quad = st["pos"] + lat[:, None] * st["right"]
            quad[:, 1] = ground_height(quad[:, [0, 2]], height) - MARKING_LIFT
            polys.append(_face_up(quad))
        start += rng.uniform(*hatch.spacing)
    return polys
