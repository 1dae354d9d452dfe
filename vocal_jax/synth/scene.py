"""The scene around a camera path: layout, textures, light and the clearance guarantee.

:func:`build_world` lays a world of one family (:mod:`vocal_jax.synth.worlds`) out around a
*whole* path (:mod:`vocal_jax.synth.road`), so that no path, however long or looped, runs
through geometry: a ground height field ``CAMERA_HEIGHT`` below the camera, blocks beside the
path (buildings, fences, hedges, openings), objects along it (parked cars, poles, kiosks,
trees), markings painted on the road, and a sky box at infinity (where a family asks for them
also a pavement of its own texture laid on the ground, whose texture is then the verges',
hatched paint and guard rails). A polygon within
``CLEARANCE`` of any point of the path (the ground and its markings: within
``GROUND_CLEARANCE``) is dropped, and facades are cut where the inner side of a tight turn
folds over.

Surfaces are textured by world coordinates (the two levelled axes across a polygon's dominant
normal axis) with tileable 1/f noise (the ground faint, as real asphalt is), so coplanar pieces
look alike where they meet; road markings are flat paint on the ground's height field
(:mod:`vocal_jax.synth.ground`); the sky is bright and nearly flat, as real skies are. A family with
a sun shades each polygon by Lambert's law (its brightness is fixed in the world, so shading
moves with the scene as texture does; cast shadows are not drawn). Everything is a function of
the family and the seed; each feature beyond the original street world (foliage, trees, sun,
markings) draws from its own random stream, so adding one leaves the others' layout as it was.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import scipy.fft
from scipy.spatial import cKDTree

from vocal_jax.synth import ground as groundlib
from vocal_jax.synth.ground import PAINT_GREY
from vocal_jax.synth.render import SKY_FACES, Polygons, make_polygons
from vocal_jax.synth.road import FOLD_MIN, STATION_STEP, chords, road, unfolded_runs
from vocal_jax.synth.texture import Material, mip_pyramid
from vocal_jax.synth.worlds import FAMILIES, Family

CLEARANCE = 3.0
"""No facade or object comes closer than this (m) to any point of the path."""
GROUND_CLEARANCE = 1.0
"""No ground polygon comes closer than this (m) to any point of the path."""
FACADE_PIECE, FACADE_TOL = 10.0, 0.15
"""Longest facade piece (m); chord tolerance (m) of its polyline (cut where the offset curve folds
over: :data:`vocal_jax.synth.road.FOLD_MIN`)."""
FOOT = 1.0
"""Facades and objects reach this far (m) below the ground, so none floats."""
TRUNK = (0.25, 0.45)
"""Range of a tree trunk's side (m); the crown starts at 45–65 % of the tree's height."""
LANE_MARGIN = 1.5
"""Extra lateral clearance (m) of objects on the left where oncoming traffic drives."""
FACADE_GAIN, OBJECT_GAIN = ((0.7, 1.25), (-25.0, 25.0)), ((0.6, 1.3), (-30.0, 30.0))
"""Ranges of the brightness gain and offset drawn per facade block and per object."""
GROUND, FACADE, OBJECT, PAINT, FOLIAGE, PAVEMENT, RAIL = 0, 1, 2, 3, 4, 5, 6
"""Material indices. The last three are made only for the families that use them (up to the
last one a family uses; one it skips below that is a flat placeholder that no polygon uses)."""
MATERIAL_OF = {"facade": FACADE, "object": OBJECT, "foliage": FOLIAGE}
TEXTURE_SIZE = (2048, 2048, 1024, 8, 1024, 2048, 64)
"""Texture side (texels) of the ground, facade, object, paint, foliage, pavement and rail materials."""
TEXEL = (0.015, 0.025, 0.01, 0.05, 0.02, 0.015, 0.0125)
"""Texel size (m) at mip level 0 of the ground, facade, object, paint, foliage, pavement and rail materials."""
SKY_SIZE = 1024
"""Texture side of a sky-box face (a face spans 90°, about 1400 pixels at KITTI's focal)."""
WINDOW_GRID, WINDOW_SHADE = 16, 0.45
"""Facade windows per texture period in each direction (a 3.2 m grid); panes keep this
fraction of the wall's brightness."""
SUN_PEAK = 1.3
"""Brightness factor of a surface facing the sun squarely (one facing away: SUN_PEAK · ambient)."""
RAIL_PIECE = 4.0
"""A guard rail's longest straight piece (m): its top stays within centimetres of its height above a sloping road."""
RAIL_RIBS = ((0.15, 205.0), (0.35, 150.0), (0.5, 190.0), (1.0, 85.0))
"""A rail's grey by height in its texture period (0.8 m, about its height; fractions of it, from
the top): the upper ridge's highlight, the groove, the lower ridge, the shadow beneath."""
RAGGED_PIECE = (2.0, 4.0)
"""Range of the length (m) of a ragged block's pieces, each of its own height."""
# The extra features of a family draw from their own streams of the seed.
FOLIAGE_STREAM, TREE_STREAM, SUN_STREAM, MARKING_STREAM = 0xF01, 0x7EE, 0x5A9, 0x11E
PAVEMENT_STREAM, HATCH_STREAM, RAIL_STREAM, RAGGED_STREAM = 0xA5F, 0x4A7, 0x4A1, 0x2A6


def pink_noise(rng: np.random.Generator, n: int, *, beta: float = 1.0) -> np.ndarray:
    """Tileable noise with amplitude spectrum 1/f^beta (detail at every scale).

    Returns:
      (n, n) float32, zero mean, unit standard deviation; it tiles the plane.
    """
    freq = np.hypot(np.fft.fftfreq(n).astype(np.float32)[:, None], np.fft.rfftfreq(n).astype(np.float32)[None, :])
    freq[0, 0] = np.inf  # no DC: the mean is set by the material
    spectrum = scipy.fft.rfft2(rng.standard_normal((n, n), dtype=np.float32))
    spectrum *= freq ** np.float32(-beta)
    out = scipy.fft.irfft2(spectrum, s=(n, n))
    return (out - out.mean()) / out.std()


def _to_uint8(x: np.ndarray) -> np.ndarray:
    """Round and clip to 8-bit grey."""
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def _texture(rng: np.random.Generator, n: int, look, *, windows: bool) -> np.ndarray:
    """(n, n) float32 tileable texture of a material look, with a window grid if asked."""
    f32 = np.float32
    tex = f32(look.mean) + f32(look.contrast) * pink_noise(rng, n, beta=look.beta)
    if windows:
        # Windows: darker panes on a grid that divides the period, so the texture still tiles.
        cell = n // WINDOW_GRID
        u = np.arange(n) % cell
        pane = ((u > 0.2 * cell) & (u < 0.7 * cell))[:, None] & ((u > 0.3 * cell) & (u < 0.75 * cell))[None, :]
        tex = np.where(pane, f32(WINDOW_SHADE) * tex, tex)
    if look.grain:
        tex += f32(look.grain) * rng.standard_normal((n, n), dtype=f32)
    return tex


def make_materials(rng: np.random.Generator, family: Family = FAMILIES["street"], *, seed: int = 0) -> tuple[tuple[Material, ...], tuple[np.ndarray, ...]]:
    """The ground, facade, object, paint (and foliage, pavement, rail) textures with mip levels, and the six sky-box faces.

    The sky is brighter above the horizon and a hazy, ground-like grey below it (what shows
    through gaps beyond the ground's edge), with clouds of 1/f noise: points at infinity. The
    foliage, pavement and rail textures, made only for families that use them, each draw from
    their own stream of ``seed``, so the other textures are the same with them or without.
    """
    f32 = np.float32
    textures = [_texture(rng, n, look, windows=m == FACADE and family.windows) for m, (n, look) in enumerate(zip(TEXTURE_SIZE[:3], family.looks[:3]))]
    materials = [Material(mip_pyramid(_to_uint8(t)), texel=s) for t, s in zip(textures, TEXEL)]
    materials.append(Material(mip_pyramid(np.full((TEXTURE_SIZE[PAINT],) * 2, PAINT_GREY, np.uint8)), texel=TEXEL[PAINT]))
    a = (np.arange(SKY_SIZE, dtype=f32) + 0.5) / SKY_SIZE * 2 - 1
    grid = np.stack([*np.meshgrid(a, a, indexing="xy"), np.ones((SKY_SIZE, SKY_SIZE), f32)], -1)
    (hi_mean, hi_rise), (lo_mean, lo_rise), (c0, c1, beta) = family.sky.above, family.sky.below, family.sky.clouds
    faces = []
    for face in SKY_FACES:
        d = grid @ face.astype(f32)
        up = -d[..., 1] / np.sqrt((d * d).sum(-1))  # sine of the elevation
        base = np.where(up > 0, hi_mean + hi_rise * np.sqrt(np.abs(up)), lo_mean + lo_rise * up)
        faces.append(_to_uint8(base + (c0 + c1 * np.clip(up, 0, 1)) * pink_noise(rng, SKY_SIZE, beta=beta)))
    used = family.optional_materials
    for index in range(FOLIAGE, FOLIAGE + max((i + 1 for i, u in enumerate(used) if u), default=0)):
        if not used[index - FOLIAGE]:
            tex = np.full((8, 8), PAINT_GREY, np.uint8)
        elif index == FOLIAGE:
            tex = _to_uint8(_texture(np.random.default_rng([seed, FOLIAGE_STREAM]), TEXTURE_SIZE[FOLIAGE], family.looks[-1], windows=False))
        elif index == PAVEMENT:
            tex = _to_uint8(_texture(np.random.default_rng([seed, PAVEMENT_STREAM]), TEXTURE_SIZE[PAVEMENT], family.pavement.look, windows=False))
        else:
            tex = _rail_texture(np.random.default_rng([seed, RAIL_STREAM]))
        materials.append(Material(mip_pyramid(tex), texel=TEXEL[index]))
    return tuple(materials), tuple(faces)


def _rail_texture(rng: np.random.Generator) -> np.ndarray:
    """(n, n) uint8 texture of a guard rail's metal: ribs across its rows (height), a faint grain
    and nothing else along its columns (the length of the rail)."""
    n = TEXTURE_SIZE[RAIL]
    frac = (np.arange(n) + 0.5) / n
    grey = np.select([frac < edge for edge, _ in RAIL_RIBS], [g for _, g in RAIL_RIBS])
    return _to_uint8(grey[:, None] + 2.0 * rng.standard_normal((n, n)))


def _rails(rng: np.random.Generator, st: dict[str, np.ndarray], family: Family) -> list[np.ndarray]:
    """The family's guard rails: vertical bands (4, 3) along the whole road on each side that has
    one, in straight pieces of at most RAIL_PIECE m."""
    barrier = family.barrier
    if barrier is None:
        return []
    polys = []
    everywhere = np.arange(len(st["s"]))
    for side, offsets in ((1.0, barrier.right), (-1.0, barrier.left)):
        if offsets is None:
            continue
        offset, tall = rng.uniform(*offsets), rng.uniform(*barrier.height)
        polys += [_upright(qa, qb, g, tall) for qa, qb, g in _offset_pieces(st, everywhere, side * offset, lambda: RAIL_PIECE)]
    return polys


def _offset_pieces(st: dict[str, np.ndarray], idx: np.ndarray, lateral: float, piece: Callable[[], float]) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The straight pieces of the line ``lateral`` m right of the stations ``idx`` (cut where it
    folds over): each piece's two ends (3,) and the ground heights (k,) of the stations it spans.
    ``piece()`` gives the longest piece of each unfolded run, drawn as the run starts."""
    ok = 1.0 - lateral * st["curvature"][idx] >= FOLD_MIN
    q = st["pos"][idx] + lateral * st["right"][idx]
    for run in unfolded_runs(ok):
        for a, b in chords(q[run][:, [0, 2]], FACADE_TOL, piece()):
            yield q[run[a]], q[run[b]], st["ground"][idx[run[a : b + 1]]]


def _upright(qa: np.ndarray, qb: np.ndarray, ground: np.ndarray, tall: float) -> np.ndarray:
    """(4, 3) vertical rectangle from ``qa`` to ``qb``: from FOOT below the lowest ground under it
    to ``tall`` above the highest (y is down)."""
    bottom, top = ground.max() + FOOT, ground.min() - tall
    return np.array([[qa[0], bottom, qa[2]], [qb[0], bottom, qb[2]], [qb[0], top, qb[2]], [qa[0], top, qa[2]]])


def _facades(rng: np.random.Generator, st: dict[str, np.ndarray], family: Family, *, seed: int) -> tuple[list[np.ndarray], list[int], list[tuple[float, float]]]:
    """Vertical rectangles in blocks along both sides of the path (the family's block kinds).

    Returns:
      polygons (4, 3), their materials and their brightness gains.
    """
    rag = np.random.default_rng([seed, RAGGED_STREAM])
    probs = np.array([blk.probability for blk in family.blocks])
    polys, materials, gains = [], [], []
    for side in (-1.0, 1.0):
        s = 0.0
        while s < st["s"][-1]:
            length = rng.uniform(*family.block_length)
            blk = family.blocks[rng.choice(len(family.blocks), p=probs / probs.sum())]
            offset, height = rng.uniform(*blk.offset), rng.uniform(*blk.height)
            gain = (rng.uniform(*FACADE_GAIN[0]), rng.uniform(*FACADE_GAIN[1]))
            if blk.material is not None:
                idx = np.flatnonzero((st["s"] >= s) & (st["s"] < s + length + STATION_STEP))
                piece = (lambda: rag.uniform(*RAGGED_PIECE)) if blk.ragged else (lambda: FACADE_PIECE)
                for qa, qb, g in _offset_pieces(st, idx, side * offset, piece):
                    tall = height * (1.0 + blk.ragged * rag.uniform(-1.0, 1.0)) if blk.ragged else height
                    polys.append(_upright(qa, qb, g, tall))
                    materials.append(MATERIAL_OF[blk.material])
                    gains.append(gain)
            s += length
    return polys, materials, gains


def box(centre: np.ndarray, along: np.ndarray, across: np.ndarray, size: tuple[float, float, float], bottom: float) -> list[np.ndarray]:
    """The four sides and the top of a box standing on ``bottom``, wound to face outwards."""
    w, length, h = size
    top = bottom - h - FOOT * 0.3
    base = [centre + sa * 0.5 * length * along + sb * 0.5 * w * across for sa, sb in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    lo = [np.array([p[0], bottom, p[2]]) for p in base]
    hi = [np.array([p[0], top, p[2]]) for p in base]
    faces = [np.stack([lo[i], lo[(i + 1) % 4], hi[(i + 1) % 4], hi[i]]) for i in range(4)] + [np.stack(hi)]
    mid = np.array([centre[0], 0.5 * (bottom + top), centre[2]])
    out = []
    for f in faces:
        normal = np.cross(f, np.roll(f, -1, axis=0)).sum(axis=0)
        out.append(f if normal @ (f.mean(axis=0) - mid) > 0 else f[::-1].copy())
    return out


def _objects(rng: np.random.Generator, st: dict[str, np.ndarray], family: Family, *, seed: int) -> list[tuple[list[np.ndarray], int, tuple[float, float]]]:
    """Boxes along both sides of the path (the family's objects): (five faces, material, gain)
    each; a tree is two boxes, its trunk and its crown."""
    probs = np.array([t.probability for t in family.things])
    tree_rng = np.random.default_rng([seed, TREE_STREAM])
    out = []
    for side in (-1.0, 1.0):
        margin = LANE_MARGIN if side < 0 and family.traffic.oncoming else 0.0
        s = rng.uniform(0.0, family.object_gap[1])
        while s < st["s"][-1]:
            thing = family.things[rng.choice(len(family.things), p=probs / probs.sum())]
            size = tuple(rng.uniform(*r) for r in thing.size)
            i = int(np.searchsorted(st["s"], s))
            lateral = CLEARANCE + margin + 0.5 * max(size[0], size[1]) + rng.uniform(*thing.lateral)
            centre = st["pos"][i] + side * lateral * st["right"][i]
            gain = (rng.uniform(*OBJECT_GAIN[0]), rng.uniform(*OBJECT_GAIN[1]))
            ground = st["ground"][i] + FOOT * 0.3
            if thing.kind == "tree":
                trunk, crown_from = tree_rng.uniform(*TRUNK), tree_rng.uniform(0.45, 0.65) * size[2]
                out.append((box(centre, st["tangent"][i], st["right"][i], (trunk, trunk, crown_from), ground), OBJECT, gain))
                crown = (size[0], size[1], size[2] - crown_from - FOOT * 0.3)
                out.append((box(centre, st["tangent"][i], st["right"][i], crown, st["ground"][i] - crown_from), FOLIAGE, (1.0, 0.0)))
            else:
                out.append((box(centre, st["tangent"][i], st["right"][i], size, ground), OBJECT, gain))
            s += rng.uniform(*family.object_gap)
    return out


def polygon_distance(poly: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Euclidean distances from points to a planar convex polygon (its interior included).

    Args:
      poly: (4, 3) vertices (a triangle repeats one).
      points: (m, 3) query points.

    Returns:
      (m,) distances.

    >>> square = np.array([[0., 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    >>> polygon_distance(square, np.array([[0.5, 0.5, 2.0], [3.0, 0.5, 0.0]])).tolist()
    [2.0, 2.0]
    """
    normal = np.cross(poly, np.roll(poly, -1, axis=0)).sum(axis=0)
    normal /= np.linalg.norm(normal)
    height = (points - poly[0]) @ normal
    proj = points - height[:, None] * normal
    edges = np.roll(poly, -1, axis=0) - poly  # (4, 3)
    rel = proj[:, None, :] - poly[None]  # (m, 4, 3)
    inside = (np.cross(edges[None], rel) @ normal >= -1e-12).all(axis=1)
    rel_pts = points[:, None, :] - poly[None]
    t = np.clip((rel_pts @ edges.T).diagonal(axis1=1, axis2=2) / np.maximum((edges**2).sum(1), 1e-18), 0.0, 1.0)
    edge_dist = np.linalg.norm(rel_pts - t[..., None] * edges[None], axis=2).min(axis=1)
    return np.where(inside, np.abs(height), edge_dist)


def _clear(polys: list[np.ndarray], path_tree: cKDTree, path: np.ndarray, clearance: float) -> np.ndarray:
    """(len(polys),) bool: no path point lies within ``clearance`` of the polygon."""
    ok = np.ones(len(polys), bool)
    for i, poly in enumerate(polys):
        centre = poly.mean(axis=0)
        near = path_tree.query_ball_point(centre, np.linalg.norm(poly - centre, axis=1).max() + clearance)
        if near:
            ok[i] = polygon_distance(poly, path[near]).min() >= clearance
    return ok


def _tex_axes(rng: np.random.Generator, polys: np.ndarray, material: np.ndarray) -> np.ndarray:
    """(P, 2, 4) texture maps: the two levelled axes across each polygon's dominant normal axis.

    Offsets are random per material and shifted by whole texture periods to lie near each
    polygon, which keeps texel coordinates small (OpenCV's warp loses precision far out)
    without changing what any point looks like.
    """
    normal = np.cross(polys, np.roll(polys, -1, axis=1)).sum(axis=1)
    dominant = np.abs(normal).argmax(axis=1)
    pick = np.array([[2, 1], [0, 2], [0, 1]])[dominant]  # normal x: (z, y); y: (x, z); z: (x, y)
    axes = np.zeros((len(polys), 2, 4))
    rows = np.arange(len(polys))
    axes[rows, 0, pick[:, 0]] = 1.0
    axes[rows, 1, pick[:, 1]] = 1.0
    period = np.array([n * t for n, t in zip(TEXTURE_SIZE, TEXEL)])[material]
    offsets = np.concatenate([rng.uniform(0, 1, size=(3, 2)), np.zeros((4, 2))])  # paint is flat: no offset
    # Drawn last, so worlds without these keep their offsets (a rail's ribs need none: they run along it).
    for optional in (FOLIAGE, PAVEMENT):
        if (material == optional).any():
            offsets[optional] = rng.uniform(0, 1, size=2)
    offset = offsets[material] * period[:, None]
    coord = np.einsum("pai,pi->pa", axes[:, :, :3], polys.mean(axis=1)) + offset
    axes[:, :, 3] = offset - period[:, None] * np.round(coord / period[:, None])
    return axes


def _sun_shading(rng: np.random.Generator, polys: np.ndarray, two_sided: np.ndarray, path: np.ndarray, family: Family) -> np.ndarray:
    """(P,) Lambert brightness factor of each polygon under the family's sun (levelled frame).

    A one-sided polygon's normal is its winding's (its visible side); a two-sided one (a
    facade) is seen from the road, so its normal is turned towards the nearest path point.
    """
    elevation = np.radians(rng.uniform(*family.sun))
    azimuth = rng.uniform(0.0, 2 * np.pi)
    sun = np.array([np.cos(elevation) * np.sin(azimuth), -np.sin(elevation), np.cos(elevation) * np.cos(azimuth)])  # y is down
    normal = np.cross(polys, np.roll(polys, -1, axis=1)).sum(axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    centre = polys.mean(axis=1)
    _, nearest = cKDTree(path).query(centre)
    flip = two_sided & (np.einsum("pi,pi->p", normal, path[nearest] - centre) < 0)
    normal[flip] *= -1
    return SUN_PEAK * (family.ambient + (1 - family.ambient) * np.maximum(normal @ sun, 0.0))


def build_world(poses: np.ndarray, *, seed: int, family: Family = FAMILIES["street"], clearance: float = CLEARANCE) -> Polygons:
    """The world of one family around a whole camera path.

    Args:
      poses: (n, 4, 4) world-from-camera poses of the path the world is built around.
      seed: the random seed of the layout, the textures and the light.
      family: what the world is made of (:data:`vocal_jax.synth.worlds.FAMILIES`).
      clearance: facades and objects keep at least this distance (m) from every point of the
        path (the path densified to ``road.PATH_STEP``); the ground keeps ``GROUND_CLEARANCE``.

    Returns:
      The world, ready for :func:`vocal_jax.synth.render.render`.

    >>> from vocal_jax.synth.paths import car_path
    >>> w = build_world(car_path(20, seed=0), seed=0)
    >>> bool(len(w.vertices) > 0 and (w.material == GROUND).any())
    True
    """
    rng = np.random.default_rng(seed)
    r = road(poses)
    path, st, level = r.path, r.stations, r.level
    path_tree = cKDTree(path)
    materials, sky = make_materials(rng, family, seed=seed)

    cells, height = groundlib.height_field(st)
    ground = groundlib.ground_polygons(cells, height)
    facades, facade_material, facade_gain = _facades(rng, st, family, seed=seed)
    boxes = _objects(rng, st, family, seed=seed)
    marks, mark_gain = groundlib.markings(np.random.default_rng([seed, MARKING_STREAM]), r, family, height)
    pavement = groundlib.pavement(r, family, height)
    hatches = groundlib.hatches(np.random.default_rng([seed, HATCH_STREAM]), r, family, height)
    marks += hatches
    mark_gain += [(1.0, 0.0)] * len(hatches)
    rails = _rails(np.random.default_rng([seed, RAIL_STREAM]), st, family)
    facades += rails
    facade_material += [RAIL] * len(rails)
    facade_gain += [(1.0, 0.0)] * len(rails)
    flat = ground + pavement + marks
    polys = flat + facades
    keep = np.concatenate([_clear(flat, path_tree, path, GROUND_CLEARANCE), _clear(facades, path_tree, path, clearance)])
    material = [GROUND] * len(ground) + [PAVEMENT] * len(pavement) + [PAINT] * len(marks) + facade_material
    gain = [(1.0, 0.0)] * (len(ground) + len(pavement)) + mark_gain + facade_gain
    two_sided = [False] * len(flat) + [True] * len(facades)
    for faces, mat, g in boxes:
        box_ok = _clear(faces, path_tree, path, clearance).all()
        polys += faces
        keep = np.concatenate([keep, np.full(len(faces), box_ok)])
        material += [mat] * len(faces)
        gain += [g] * len(faces)
        two_sided += [False] * len(faces)
    vertices = np.stack(polys)[keep]
    material = np.array(material)[keep]
    two_sided = np.array(two_sided)[keep]
    gain = np.array(gain)[keep]
    if family.sun is not None:
        gain = gain * _sun_shading(np.random.default_rng([seed, SUN_STREAM]), vertices, two_sided, path, family)[:, None]
    axes = _tex_axes(rng, vertices, material)
    # Back to world coordinates: X_w = Lᵀ X_l, and a texture axis a_l · X_l = (a_l L) · X_w.
    axes[:, :, :3] = axes[:, :, :3] @ level
    return make_polygons(vertices @ level, axes, material, materials, sky, two_sided=two_sided, gain=gain, sky_rotation=level)
