"""The street scene around a camera path: layout, textures and the clearance guarantee.

:func:`build_world` lays a world out around a *whole* path, so that no path, however long or
looped, runs through geometry: a ground height field ``CAMERA_HEIGHT`` below the camera,
blocks of buildings, fences and openings beside the path, parked cars, poles and kiosks, and a
textured sky box at infinity. A polygon within ``CLEARANCE`` of any point of the path (the
ground: within ``GROUND_CLEARANCE``) is dropped, and facades are cut where the inner side of a
tight turn folds over. The layout runs on ``PATH_EXTENSION`` m beyond both ends of the path, so
the first and last frames look down a street.

Surfaces are textured by world coordinates (the two levelled axes across a polygon's dominant
normal axis) with tileable 1/f noise, so flow is well posed at every scale and coplanar pieces
look alike where they meet. Geometry is built in a *levelled* frame (world rotated so that the
cameras' mean "down" is +y) and rotated back, so replayed trajectories whose first camera is
tilted still get level ground. Everything is a function of the seed.
"""

from __future__ import annotations

import numpy as np
import scipy.fft
from scipy.spatial import cKDTree

from vocal_jax.data.render import SKY_FACES, Material, World, make_world, mip_pyramid

CAMERA_HEIGHT = 1.65
"""Height (m) of the camera above the ground, as on KITTI's car."""
CLEARANCE = 3.0
"""No facade or object comes closer than this (m) to any point of the path."""
GROUND_CLEARANCE = 1.0
"""No ground polygon comes closer than this (m) to any point of the path."""
PATH_STEP = 0.25
"""Spacing (m) of the densified path used for the clearance checks."""
STATION_STEP = 1.0
"""Arc-length spacing (m) of the path stations that facades and objects are placed from."""
PATH_EXTENSION = 120.0
"""The stations run on this far (m) straight beyond both ends of the path."""
GROUND_CELL, GROUND_RADIUS, GROUND_SMOOTH = 12.0, 45.0, 8.0
"""Ground grid cell (m); the grid covers cells within GROUND_RADIUS of the path; heights are a
Gaussian (σ = GROUND_SMOOTH m) average of the ground under the path."""
PLANAR_TOL = 1e-3
"""A ground cell is one quad when its corners are this coplanar (m), else two triangles."""
BLOCK_LENGTH = (15.0, 60.0)
"""Length range (m) of a street block beside the path."""
# kind: probability, lateral distance range (m), height range (m); "open" blocks stay empty.
BLOCK_KINDS = {
    "building": (0.6, (6.0, 16.0), (6.0, 25.0)),
    "setback": (0.12, (16.0, 30.0), (8.0, 30.0)),
    "fence": (0.16, (4.5, 8.0), (1.0, 2.5)),
    "open": (0.12, (0.0, 0.0), (0.0, 0.0)),
}
FACADE_PIECE, FACADE_TOL, FOLD_MIN = 10.0, 0.15, 0.3
"""Longest facade piece (m); chord tolerance (m) of its polyline; an offset point is dropped
where the offset curve shrinks below FOLD_MIN of the path's speed (inner side of tight turns)."""
FOOT = 1.0
"""Facades and objects reach this far (m) below the ground, so none floats."""
OBJECT_GAP = (5.0, 30.0)
"""Range (m) of the distance along the path between consecutive objects on one side."""
# name: probability, (width, length, height) ranges (m), lateral clearance beyond CLEARANCE (m).
OBJECT_KINDS = {
    "car": (0.55, ((1.6, 1.9), (3.8, 4.8), (1.3, 1.7)), (0.3, 2.5)),
    "pole": (0.3, ((0.15, 0.35), (0.15, 0.35), (2.5, 7.0)), (0.5, 4.0)),
    "kiosk": (0.15, ((1.5, 4.0), (1.5, 5.0), (2.0, 4.0)), (3.0, 10.0)),
}
FACADE_GAIN, OBJECT_GAIN = ((0.7, 1.25), (-25.0, 25.0)), ((0.6, 1.3), (-30.0, 30.0))
"""Ranges of the brightness gain and offset drawn per facade block and per object."""
GROUND, FACADE, OBJECT = 0, 1, 2
"""Material indices."""
# mean grey, contrast of the 1/f noise, its spectral slope beta, contrast of per-texel grain.
MATERIAL_LOOKS = ((110.0, 34.0, 0.9, 10.0), (140.0, 32.0, 1.0, 8.0), (120.0, 45.0, 0.8, 0.0))
TEXTURE_SIZE = (2048, 2048, 1024)
"""Texture side (texels) of the ground, facade and object materials."""
TEXEL = (0.015, 0.025, 0.01)
"""Texel size (m) at mip level 0 of the ground, facade and object materials."""
SKY_SIZE = 1024
"""Texture side of a sky-box face (a face spans 90°, about 1400 pixels at KITTI's focal)."""
WINDOW_GRID, WINDOW_SHADE = 16, 0.45
"""Facade windows per texture period in each direction (a 3.2 m grid); panes keep this
fraction of the wall's brightness."""
# Sky grey: above the horizon 150 + 60·sqrt(sin elevation), below it 105 + 20·sin elevation;
# clouds of contrast 24 at the horizon to 40 at the zenith, spectral slope 0.9.
SKY_LOOK = {"above": (150.0, 60.0), "below": (105.0, 20.0), "clouds": (24.0, 16.0, 0.9)}
GROUND_NEIGHBOURS = 64
"""Stations averaged into the height of each ground-grid corner."""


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


def make_materials(rng: np.random.Generator) -> tuple[tuple[Material, ...], tuple[np.ndarray, ...]]:
    """The ground, facade and object textures (with mip levels) and the six sky-box faces.

    The sky is brighter above the horizon and a hazy, ground-like grey below it (what shows
    through gaps beyond the ground's edge), with clouds of 1/f noise: points at infinity.
    """
    f32 = np.float32
    textures = []
    for n, (mean, contrast, beta, grain) in zip(TEXTURE_SIZE, MATERIAL_LOOKS):
        tex = f32(mean) + f32(contrast) * pink_noise(rng, n, beta=beta)
        if len(textures) == FACADE:
            # Windows: darker panes on a grid that divides the period, so the texture still tiles.
            cell = n // WINDOW_GRID
            u = np.arange(n) % cell
            pane = ((u > 0.2 * cell) & (u < 0.7 * cell))[:, None] & ((u > 0.3 * cell) & (u < 0.75 * cell))[None, :]
            tex = np.where(pane, f32(WINDOW_SHADE) * tex, tex)
        if grain:
            tex += f32(grain) * rng.standard_normal((n, n), dtype=f32)
        textures.append(tex)
    materials = tuple(Material(mip_pyramid(_to_uint8(t)), texel=s) for t, s in zip(textures, TEXEL))
    a = (np.arange(SKY_SIZE, dtype=f32) + 0.5) / SKY_SIZE * 2 - 1
    grid = np.stack([*np.meshgrid(a, a, indexing="xy"), np.ones((SKY_SIZE, SKY_SIZE), f32)], -1)
    (hi_mean, hi_rise), (lo_mean, lo_rise), (c0, c1, beta) = SKY_LOOK["above"], SKY_LOOK["below"], SKY_LOOK["clouds"]
    faces = []
    for face in SKY_FACES:
        d = grid @ face.astype(f32)
        up = -d[..., 1] / np.sqrt((d * d).sum(-1))  # sine of the elevation
        base = np.where(up > 0, hi_mean + hi_rise * np.sqrt(np.abs(up)), lo_mean + lo_rise * up)
        faces.append(_to_uint8(base + (c0 + c1 * np.clip(up, 0, 1)) * pink_noise(rng, SKY_SIZE, beta=beta)))
    return materials, tuple(faces)


def _level_rotation(poses: np.ndarray) -> np.ndarray:
    """(3, 3) rotation L taking world to levelled coordinates, where the mean camera y is +y."""
    down = poses[:, :3, 1].mean(axis=0)
    down /= np.linalg.norm(down)
    axis, cos = np.cross(down, [0.0, 1.0, 0.0]), down[1]
    if cos < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + skew + skew @ skew / (1.0 + cos)  # Rodrigues: the shortest rotation


def _densify(points: np.ndarray, step: float) -> np.ndarray:
    """(m, 3) points along the polyline through ``points`` (n, 3), at most ``step`` apart."""
    seg = np.diff(points, axis=0)
    counts = np.maximum(np.ceil(np.linalg.norm(seg, axis=1) / step).astype(int), 1)
    t = np.concatenate([np.arange(c) / c for c in counts]) if len(seg) else np.zeros(0)
    start = np.repeat(np.arange(len(seg)), counts)
    return np.concatenate([points[start] + t[:, None] * seg[start], points[-1:]])


def _heading_of(rotation: np.ndarray) -> np.ndarray:
    """A camera's forward axis projected on the levelled horizontal plane, unit length."""
    fwd = rotation[:, 2] * [1.0, 0.0, 1.0]
    norm = np.linalg.norm(fwd)
    return fwd / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])


def _stations(level_poses: np.ndarray) -> dict[str, np.ndarray]:
    """Points every ``STATION_STEP`` m of horizontal arc length along a levelled path, which
    runs on ``PATH_EXTENSION`` m straight ahead of the last camera and behind the first, so that
    the end frames look down a street rather than into the void.

    Returns:
      pos (m, 3), tangent and right (m, 3) horizontal unit vectors, curvature (m,) 1/m
      (positive turning right), s (m,) arc length, ground (m,) ground height (levelled y).
    """
    pos = level_poses[:, :3, 3]
    moving = np.concatenate([[True], np.linalg.norm(np.diff(pos[:, [0, 2]], axis=0), axis=1) > 1e-6])
    head, tail = _heading_of(level_poses[0, :3, :3]), _heading_of(level_poses[-1, :3, :3])
    line = np.concatenate([pos[:1] - PATH_EXTENSION * head, pos[moving], pos[-1:] + PATH_EXTENSION * tail])
    s_line = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line[:, [0, 2]], axis=0), axis=1))])
    grid = np.arange(0.0, s_line[-1] + 1e-9, STATION_STEP)
    pts = np.stack([np.interp(grid, s_line, line[:, j]) for j in range(3)], axis=1)
    span = 3  # stations each side for a smooth tangent
    idx = np.arange(len(grid))
    chord = pts[np.minimum(idx + span, len(grid) - 1)] - pts[np.maximum(idx - span, 0)]
    chord[:, 1] = 0.0
    tangent = chord / np.linalg.norm(chord, axis=1, keepdims=True)
    heading = np.unwrap(np.arctan2(tangent[:, 0], tangent[:, 2]))
    curvature = np.gradient(heading, STATION_STEP)
    right = np.stack([tangent[:, 2], np.zeros(len(grid)), -tangent[:, 0]], axis=1)
    return {"pos": pts, "tangent": tangent, "right": right, "curvature": curvature, "s": grid, "ground": pts[:, 1] + CAMERA_HEIGHT}


def _ground(st: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Height-field cells (quads, or triangle pairs where not planar) within GROUND_RADIUS of the stations."""
    xz = st["pos"][:, [0, 2]]
    lo = np.floor((xz.min(axis=0) - GROUND_RADIUS) / GROUND_CELL).astype(int)
    hi = np.ceil((xz.max(axis=0) + GROUND_RADIUS) / GROUND_CELL).astype(int)
    ix, iz = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
    cells = np.stack([ix.ravel(), iz.ravel()], axis=1)
    dist, _ = cKDTree(xz).query((cells + 0.5) * GROUND_CELL)
    cells = cells[dist <= GROUND_RADIUS]
    corners = np.unique(np.concatenate([cells + d for d in ((0, 0), (1, 0), (1, 1), (0, 1))]), axis=0)
    k = min(GROUND_NEIGHBOURS, len(st["s"]))
    d, nearest = cKDTree(st["pos"][:, [0, 2]]).query(corners * GROUND_CELL, k=k)
    d, nearest = d.reshape(len(corners), k), nearest.reshape(len(corners), k)
    w = np.exp(-(d**2 - d[:, :1] ** 2) / (2 * GROUND_SMOOTH**2))
    height = {tuple(c): h for c, h in zip(corners.tolist(), (w * st["ground"][nearest]).sum(1) / w.sum(1))}
    polys = []
    for cx, cz in cells.tolist():
        v = [np.array([x * GROUND_CELL, height[(x, z)], z * GROUND_CELL]) for x, z in ((cx, cz), (cx + 1, cz), (cx + 1, cz + 1), (cx, cz + 1))]
        if abs(v[0][1] + v[2][1] - v[1][1] - v[3][1]) < PLANAR_TOL:
            polys.append(np.stack(v))
        else:
            polys += [np.stack([v[0], v[1], v[2], v[2]]), np.stack([v[0], v[2], v[3], v[3]])]
    return polys


def _chords(q: np.ndarray) -> list[tuple[int, int]]:
    """Greedy straight pieces (index pairs) of a polyline, within FACADE_TOL and FACADE_PIECE."""
    out, a = [], 0
    while a < len(q) - 1:
        b = a + 1
        while b + 1 < len(q):
            chord = q[b + 1] - q[a]
            length = np.linalg.norm(chord)
            off = q[a + 1 : b + 1] - q[a]
            dev = np.linalg.norm(off - np.outer(off @ chord / length**2, chord), axis=1).max()
            if length > FACADE_PIECE or dev > FACADE_TOL:
                break
            b += 1
        out.append((a, b))
        a = b
    return out


def _facades(rng: np.random.Generator, st: dict[str, np.ndarray]) -> tuple[list[np.ndarray], list[int], list[tuple[float, float]]]:
    """Vertical rectangles in blocks along both sides of the path: buildings, fences, openings.

    Returns:
      polygons (4, 3), their materials and their brightness gains.
    """
    kinds = list(BLOCK_KINDS)
    probs = np.array([BLOCK_KINDS[k][0] for k in kinds])
    polys, materials, gains = [], [], []
    for side in (-1.0, 1.0):
        s = 0.0
        while s < st["s"][-1]:
            length = rng.uniform(*BLOCK_LENGTH)
            kind = kinds[rng.choice(len(kinds), p=probs)]
            _, offsets, heights = BLOCK_KINDS[kind]
            offset, height = rng.uniform(*offsets), rng.uniform(*heights)
            gain = (rng.uniform(*FACADE_GAIN[0]), rng.uniform(*FACADE_GAIN[1]))
            if kind != "open":
                idx = np.flatnonzero((st["s"] >= s) & (st["s"] < s + length + STATION_STEP))
                ok = 1.0 - side * offset * st["curvature"][idx] >= FOLD_MIN
                q = st["pos"][idx] + side * offset * st["right"][idx]
                # Runs of consecutive unfolded stations.
                breaks = np.flatnonzero(np.diff(ok.astype(int)) != 0) + 1
                for run in np.split(np.arange(len(idx)), breaks):
                    if len(run) < 2 or not ok[run[0]]:
                        continue
                    for a, b in _chords(q[run][:, [0, 2]]):
                        qa, qb = q[run[a]], q[run[b]]
                        g = st["ground"][idx[run[a : b + 1]]]
                        bottom, top = g.max() + FOOT, g.min() - height
                        polys.append(np.array([[qa[0], bottom, qa[2]], [qb[0], bottom, qb[2]], [qb[0], top, qb[2]], [qa[0], top, qa[2]]]))
                        materials.append(OBJECT if kind == "fence" else FACADE)
                        gains.append(gain)
            s += length
    return polys, materials, gains


def _box(centre: np.ndarray, along: np.ndarray, across: np.ndarray, size: tuple[float, float, float], bottom: float) -> list[np.ndarray]:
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


def _objects(rng: np.random.Generator, st: dict[str, np.ndarray]) -> tuple[list[list[np.ndarray]], list[tuple[float, float]]]:
    """Boxes (cars, poles, kiosks) along both sides of the path, each a list of five faces."""
    kinds = list(OBJECT_KINDS)
    probs = np.array([OBJECT_KINDS[k][0] for k in kinds])
    boxes, gains = [], []
    for side in (-1.0, 1.0):
        s = rng.uniform(0.0, OBJECT_GAP[1])
        while s < st["s"][-1]:
            _, ranges, (off_lo, off_hi) = OBJECT_KINDS[kinds[rng.choice(len(kinds), p=probs)]]
            size = tuple(rng.uniform(*r) for r in ranges)
            i = int(np.searchsorted(st["s"], s))
            lateral = CLEARANCE + 0.5 * max(size[0], size[1]) + rng.uniform(off_lo, off_hi)
            centre = st["pos"][i] + side * lateral * st["right"][i]
            boxes.append(_box(centre, st["tangent"][i], st["right"][i], size, st["ground"][i] + FOOT * 0.3))
            gains.append((rng.uniform(*OBJECT_GAIN[0]), rng.uniform(*OBJECT_GAIN[1])))
            s += rng.uniform(*OBJECT_GAP)
    return boxes, gains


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
    offset = rng.uniform(0, 1, size=(len(TEXTURE_SIZE), 2))[material] * period[:, None]
    coord = np.einsum("pai,pi->pa", axes[:, :, :3], polys.mean(axis=1)) + offset
    axes[:, :, 3] = offset - period[:, None] * np.round(coord / period[:, None])
    return axes


def build_world(poses: np.ndarray, *, seed: int, clearance: float = CLEARANCE) -> World:
    """The street world around a whole camera path.

    Args:
      poses: (n, 4, 4) world-from-camera poses of the path the world is built around.
      seed: the random seed of the layout and the textures.
      clearance: facades and objects keep at least this distance (m) from every point of the
        path (the path densified to ``PATH_STEP``); the ground keeps ``GROUND_CLEARANCE``.

    Returns:
      The world, ready for :func:`vocal_jax.data.render.render`.

    >>> from vocal_jax.data.paths import car_path
    >>> w = build_world(car_path(20, seed=0), seed=0)
    >>> bool(len(w.vertices) > 0 and (w.material == GROUND).any())
    True
    """
    poses = check_poses(poses)
    rng = np.random.default_rng(seed)
    level = _level_rotation(poses)
    level_poses = poses.copy()
    level_poses[:, :3, :3] = level @ poses[:, :3, :3]
    level_poses[:, :3, 3] = poses[:, :3, 3] @ level.T
    path = _densify(level_poses[:, :3, 3], PATH_STEP)
    path_tree = cKDTree(path)
    st = _stations(level_poses)
    materials, sky = make_materials(rng)

    ground = _ground(st)
    facades, facade_material, facade_gain = _facades(rng, st)
    boxes, box_gain = _objects(rng, st)
    polys = ground + facades
    keep = np.concatenate([_clear(ground, path_tree, path, GROUND_CLEARANCE), _clear(facades, path_tree, path, clearance)])
    material = [GROUND] * len(ground) + facade_material
    gain = [(1.0, 0.0)] * len(ground) + facade_gain
    two_sided = [False] * len(ground) + [True] * len(facades)
    for faces, g in zip(boxes, box_gain):
        box_ok = _clear(faces, path_tree, path, clearance).all()
        polys += faces
        keep = np.concatenate([keep, np.full(len(faces), box_ok)])
        material += [OBJECT] * len(faces)
        gain += [g] * len(faces)
        two_sided += [False] * len(faces)
    vertices = np.stack(polys)[keep]
    material = np.array(material)[keep]
    axes = _tex_axes(rng, vertices, material)
    # Back to world coordinates: X_w = Lᵀ X_l, and a texture axis a_l · X_l = (a_l L) · X_w.
    axes[:, :, :3] = axes[:, :, :3] @ level
    return make_world(
        vertices @ level,
        axes,
        material,
        materials,
        sky,
        two_sided=np.array(two_sided)[keep],
        gain=np.array(gain)[keep],
        sky_rotation=level,
    )


def check_poses(poses: np.ndarray) -> np.ndarray:
    """The poses as (n, 4, 4) float64, checked to be finite rigid transforms.

    Raises:
      ValueError: naming the first bad pose and what is wrong with it.

    >>> check_poses([np.eye(4)]).shape
    (1, 4, 4)
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"poses must have shape (n, 4, 4) with n >= 1; got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError(f"pose {int(np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))[0])} has non-finite entries")
    err = np.abs(np.swapaxes(poses[:, :3, :3], 1, 2) @ poses[:, :3, :3] - np.eye(3)).max(axis=(1, 2))
    if err.max() > 1e-4:
        raise ValueError(f"pose {int(err.argmax())} has no rotation matrix (|RᵀR − I| = {err.max():.2g})")
    return poses
