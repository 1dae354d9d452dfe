"""World families: the procedural axes along which the synthetic worlds differ.

A :class:`Family` says what a world of its kind is made of: the kinds of street blocks beside
the path (buildings, setbacks, fences, hedges, openings) and their odds, the objects along it
(parked cars, poles, kiosks, trees) and their spacing, the look of each material (mean grey,
contrast and spectral slope of its 1/f noise: the texture family), whether facades have
windows, the lines painted on the road, the sky, the light (a sun whose direction shades each
surface by Lambert's law, or none), the other traffic (a car ahead that keeps a varying gap,
oncoming cars in the left lane) and the camera (exposure changes, vignetting, noise, shutter
time, lens distortion). Every world is a
function of its family and its seed.

``street`` is the original world: urban blocks, uniform light, no traffic, an ideal camera. The
others change layout, textures, light, traffic and camera together, so that a model trained on
some families can be tested on families it never saw (``configs/synthetic_worlds.py``,
docs/conventions.md §10). Every family's asphalt is as untrackable fine grain and its sky as
bright and flat as real KITTI's, and most roads carry markings; ``highway`` lays its asphalt as a
pavement between grass verges (the ground), with guard rails beyond them; ``textured`` is ``street`` (its
markings too) with the ground and sky textured everywhere, as all worlds were before renderer 4,
for the tests that check geometry on well-posed pixels.
"""

from __future__ import annotations

import dataclasses

from vocal_jax.synth.camera import CameraEffects

Range = tuple[float, float]


@dataclasses.dataclass(frozen=True)
class Block:
    """A kind of street block beside the path: its odds, lateral distance and height ranges (m).

    ``material`` is ``"facade"``, ``"object"`` (fences), ``"foliage"`` (hedges) or ``None`` for
    an opening, which stays empty. A ``ragged`` block's top is not one line: it is cut in pieces
    of 2–4 m, each ``height × (1 ± ragged)`` tall, as tree crowns stand against the sky.
    """

    kind: str
    probability: float
    offset: Range
    height: Range
    material: str | None
    ragged: float = 0.0


@dataclasses.dataclass(frozen=True)
class Thing:
    """A kind of object along the path: odds, (width, length, height) ranges (m), and the
    lateral clearance (m) beyond the path's clearance. A ``tree`` is a trunk under a crown of
    foliage whose width and length are the crown's."""

    kind: str
    probability: float
    size: tuple[Range, Range, Range]
    lateral: Range


@dataclasses.dataclass(frozen=True)
class Marking:
    """A line painted on the road (or a kerb's light stone): its ``lateral`` offset (m, positive
    to the right of the camera's lane centre), ``width`` (m), mean ``grey`` and, for a dashed
    line, the ``dash`` and gap lengths (m); ``None``: a solid line."""

    lateral: float
    width: float = 0.12
    grey: float = 200.0
    dash: Range | None = None


@dataclasses.dataclass(frozen=True)
class Look:
    """A material's texture: mean grey, contrast of its 1/f noise, spectral slope, per-texel grain."""

    mean: float
    contrast: float
    beta: float
    grain: float


@dataclasses.dataclass(frozen=True)
class Pavement:
    """Asphalt of its own look across ``lateral`` (m, as a :class:`Marking`'s), for families whose
    ground beyond the road is another (verges: the family's ground look is then the verges')."""

    lateral: Range
    look: Look


@dataclasses.dataclass(frozen=True)
class Hatch:
    """Hatched paint beside the lane, as at a motorway's merges: ``stripe``-wide (m) bars slanted
    ``angle`` degrees to the road, ``gap`` m apart along it, across the ``band`` (m, lateral, as a
    :class:`Marking`'s), in stretches of ``length`` m, ``spacing`` m apart (start to start)."""

    band: Range
    stripe: float = 0.5
    gap: float = 2.5
    angle: float = 35.0
    length: Range = (30.0, 90.0)
    spacing: Range = (90.0, 200.0)


@dataclasses.dataclass(frozen=True)
class Barrier:
    """A guard rail: a continuous low band along the road, beyond ``right`` and ``left`` (lateral
    ranges, m; ``None``: none on that side), ``height`` m tall, its metal ribbed along its length
    (no detail along the road, so its flow along itself is not observable, as on a real rail)."""

    right: Range | None = (3.4, 4.6)
    left: Range | None = (5.5, 7.5)
    height: Range = (0.7, 0.8)


@dataclasses.dataclass(frozen=True)
class Sky:
    """The sky box's grey: ``above`` the horizon ``mean + rise·sqrt(sin elevation)``, ``below`` it
    ``mean + rise·sin elevation``; ``clouds`` of 1/f noise (contrast at the horizon, its rise to
    the zenith, spectral slope)."""

    above: tuple[float, float]
    below: tuple[float, float]
    clouds: tuple[float, float, float]


REAL_SKY = Sky(above=(235.0, 40.0), below=(105.0, 20.0), clouds=(5.0, 4.0, 0.9))
"""Bright and nearly flat: real KITTI skies are 80–88 % saturated and all but textureless
(benchmarks/RESULTS.md, "Real gap"); a textured sky gave Farneback a rotation-only flow that a
real sky never gives."""
TEXTURED_SKY = Sky(above=(150.0, 60.0), below=(105.0, 20.0), clouds=(24.0, 16.0, 0.9))
"""Clouds of contrast 24–40, where flow and corners are well posed (the ``textured`` family)."""


@dataclasses.dataclass(frozen=True)
class Traffic:
    """Other vehicles, which move on their own (the motion that flow-based VO must ignore).

    Attributes:
      lead: probability that a car drives ahead in the camera's lane.
      lead_gap: range (m) of its distance ahead of the camera (it varies smoothly).
      oncoming: oncoming cars per 100 m of path, in the lane to the left.
      speed: range (m/s) of an oncoming car's speed.
    """

    lead: float = 0.0
    lead_gap: Range = (10.0, 35.0)
    oncoming: float = 0.0
    speed: Range = (6.0, 14.0)


@dataclasses.dataclass(frozen=True)
class Family:
    """What the worlds of one family are made of (see the module docstring)."""

    name: str
    blocks: tuple[Block, ...]
    things: tuple[Thing, ...]
    looks: tuple[Look, Look, Look, Look]  # ground, facade, object, foliage
    block_length: Range = (15.0, 60.0)
    object_gap: Range = (5.0, 30.0)
    windows: bool = True
    sun: Range | None = None  # sun elevation range (degrees); None: uniform light
    ambient: float = 0.45  # share of the light that is not direct sunlight
    traffic: Traffic = Traffic()
    camera: CameraEffects = CameraEffects()
    sky: Sky = REAL_SKY
    markings: tuple[Marking, ...] = ()
    pavement: Pavement | None = None  # None: one ground everywhere
    hatch: Hatch | None = None
    barrier: Barrier | None = None

    @property
    def uses_foliage(self) -> bool:
        return any(b.material == "foliage" for b in self.blocks) or any(t.kind == "tree" for t in self.things)

    @property
    def optional_materials(self) -> tuple[bool, bool, bool]:
        """Whether its worlds use foliage, a pavement of its own and a guard rail."""
        return (self.uses_foliage, self.pavement is not None, self.barrier is not None)


CAR = ((1.6, 1.9), (3.8, 4.8), (1.3, 1.7))
POLE = ((0.15, 0.35), (0.15, 0.35), (2.5, 7.0))
KIOSK = ((1.5, 4.0), (1.5, 5.0), (2.0, 4.0))
TREE = ((2.0, 5.0), (2.0, 5.0), (4.0, 9.0))
FOLIAGE = Look(95.0, 50.0, 0.6, 14.0)
"""Leaves: darker, more contrast, flatter spectrum (more fine detail) than masonry."""
# A camera like a car's: a few per cent of exposure change per frame, some falloff and noise,
# KITTI-like barrel distortion (rectified away, leaving its resampling); a short shutter (no
# blur worth its renders) except at dusk in the countryside.
CAR_CAMERA = CameraEffects(exposure=0.03, vignette=0.25, noise=1.5, distortion=(-0.25, 0.08))
LANE_OFFSET = 3.2
"""Lateral distance (m) from the camera's lane centre to the oncoming lane's, to the left."""
# On real KITTI frames Farneback fails on the bare asphalt and tracks the lane markings (the ends
# of dashes carry the forward motion; a solid line along the road shows only its sideways flow),
# so roads carry them: the centre line lies halfway to the oncoming lane; German dashes are 3 m
# with 6 m gaps in towns, 6 m with 12 outside.
TOWN_DASHES = Marking(-LANE_OFFSET / 2, dash=(3.0, 6.0))
RURAL_DASHES = Marking(-LANE_OFFSET / 2, dash=(6.0, 12.0))
RIGHT_EDGE = Marking(1.75, width=0.15)

# Every ground look is fine grain with a sixth of the 1/f contrast it had: on real KITTI asphalt
# in front of the car the median gradient is 2.2–3.1 grey levels a pixel and Farneback returns
# 5 % of the road's flow at the on-ramp's speed; on our roads the gradient was 6.3–8.8 and
# Farneback tracked them (renderer 4, a third of the contrast: still 0.4–0.9 of the flow).
# What Farneback tracks on a real road is its markings, kerbs and edges, not the asphalt
# (benchmarks/RESULTS.md, "Real gap").
FAMILIES: dict[str, Family] = {
    "street": Family(
        "street",
        blocks=(
            Block("building", 0.6, (6.0, 16.0), (6.0, 25.0), "facade"),
            Block("setback", 0.12, (16.0, 30.0), (8.0, 30.0), "facade"),
            Block("fence", 0.16, (4.5, 8.0), (1.0, 2.5), "object"),
            Block("open", 0.12, (0.0, 0.0), (0.0, 0.0), None),
        ),
        things=(Thing("car", 0.55, CAR, (0.3, 2.5)), Thing("pole", 0.3, POLE, (0.5, 4.0)), Thing("kiosk", 0.15, KIOSK, (3.0, 10.0))),
        looks=(Look(110.0, 6.0, 0.9, 16.0), Look(140.0, 32.0, 1.0, 8.0), Look(120.0, 45.0, 0.8, 0.0), FOLIAGE),
        markings=(TOWN_DASHES, Marking(LANE_OFFSET / 2, dash=(3.0, 6.0))),  # one way, three lanes
    ),
    "downtown": Family(
        "downtown",
        blocks=(
            Block("building", 0.8, (5.5, 10.0), (15.0, 45.0), "facade"),
            Block("setback", 0.1, (12.0, 20.0), (20.0, 50.0), "facade"),
            Block("open", 0.1, (0.0, 0.0), (0.0, 0.0), None),
        ),
        things=(Thing("car", 0.6, CAR, (0.3, 1.5)), Thing("pole", 0.3, POLE, (0.5, 2.0)), Thing("kiosk", 0.1, KIOSK, (2.0, 6.0))),
        looks=(Look(95.0, 5.0, 1.0, 16.0), Look(125.0, 40.0, 1.1, 6.0), Look(110.0, 50.0, 0.8, 0.0), FOLIAGE),
        block_length=(20.0, 80.0),
        object_gap=(4.0, 15.0),
        sun=(15.0, 40.0),
        ambient=0.6,
        traffic=Traffic(lead=0.7, oncoming=1.5),
        camera=CAR_CAMERA,
        markings=(TOWN_DASHES, RIGHT_EDGE),
    ),
    "suburb": Family(
        "suburb",
        blocks=(
            Block("house", 0.45, (9.0, 20.0), (4.0, 8.0), "facade"),
            Block("hedge", 0.25, (4.5, 7.0), (1.0, 2.5), "foliage"),
            Block("fence", 0.15, (4.5, 8.0), (0.8, 1.8), "object"),
            Block("open", 0.15, (0.0, 0.0), (0.0, 0.0), None),
        ),
        things=(Thing("car", 0.4, CAR, (0.3, 3.0)), Thing("tree", 0.45, TREE, (1.0, 6.0)), Thing("pole", 0.15, POLE, (0.5, 4.0))),
        looks=(Look(115.0, 5.5, 0.9, 18.0), Look(160.0, 26.0, 1.0, 6.0), Look(125.0, 40.0, 0.8, 0.0), FOLIAGE),
        block_length=(10.0, 30.0),
        object_gap=(6.0, 25.0),
        sun=(25.0, 60.0),
        traffic=Traffic(lead=0.3, oncoming=0.8),
        camera=CAR_CAMERA,
        markings=(Marking(2.4, width=0.3, grey=170.0),),  # no paint: the kerb's light stone
    ),
    "parking": Family(
        "parking",
        blocks=(
            Block("hall", 0.5, (18.0, 35.0), (5.0, 12.0), "facade"),
            Block("fence", 0.3, (12.0, 20.0), (1.5, 3.0), "object"),
            Block("open", 0.2, (0.0, 0.0), (0.0, 0.0), None),
        ),
        things=(Thing("car", 0.85, CAR, (0.2, 1.0)), Thing("pole", 0.15, POLE, (0.5, 3.0))),
        looks=(Look(100.0, 4.5, 1.1, 20.0), Look(150.0, 22.0, 0.9, 6.0), Look(130.0, 55.0, 0.7, 0.0), FOLIAGE),
        block_length=(30.0, 90.0),
        object_gap=(5.0, 8.0),
        windows=False,
        sun=(35.0, 70.0),
        ambient=0.4,
        traffic=Traffic(lead=0.2, oncoming=0.4),
        camera=CAR_CAMERA,
    ),
    "countryside": Family(
        "countryside",
        blocks=(
            Block("treeline", 0.35, (15.0, 45.0), (6.0, 15.0), "foliage"),
            Block("hedge", 0.2, (4.5, 9.0), (1.0, 3.0), "foliage"),
            Block("barn", 0.1, (20.0, 40.0), (4.0, 9.0), "facade"),
            Block("open", 0.35, (0.0, 0.0), (0.0, 0.0), None),
        ),
        things=(Thing("tree", 0.6, TREE, (1.0, 10.0)), Thing("pole", 0.4, POLE, (0.5, 2.0))),
        looks=(Look(105.0, 6.5, 0.8, 22.0), Look(135.0, 30.0, 1.0, 8.0), Look(115.0, 40.0, 0.8, 0.0), FOLIAGE),
        block_length=(30.0, 120.0),
        object_gap=(8.0, 40.0),
        windows=False,
        sun=(5.0, 25.0),
        ambient=0.5,
        traffic=Traffic(lead=0.3, oncoming=0.5, speed=(10.0, 20.0)),
        camera=dataclasses.replace(CAR_CAMERA, exposure=0.05, noise=2.5, shutter=0.01),
        markings=(RURAL_DASHES, RIGHT_EDGE, Marking(-4.8, width=0.15)),
    ),
    # An open road out of town, as the real on-ramp (KITTI 01): grass verges beyond the asphalt,
    # guard rails, dark treelines tens of metres off, low brush, hatched paint at merges, traffic
    # at speed. Its trees have the look that Farneback follows as on real trees, the darker, smoother
    # foliage measured in benchmarks/RESULTS.md ("Where in the window the on-ramp's heading error is").
    "highway": Family(
        "highway",
        blocks=(
            Block("treeline", 0.45, (10.0, 35.0), (8.0, 18.0), "foliage", ragged=0.15),
            Block("brush", 0.3, (5.0, 9.0), (1.0, 2.5), "foliage", ragged=0.25),
            Block("open", 0.25, (0.0, 0.0), (0.0, 0.0), None),
        ),
        things=(Thing("tree", 0.35, TREE, (2.0, 12.0)), Thing("pole", 0.65, ((0.1, 0.15), (0.1, 0.15), (0.9, 1.2)), (0.3, 1.0))),
        looks=(Look(78.0, 14.0, 1.0, 7.0), Look(135.0, 30.0, 1.0, 8.0), Look(150.0, 30.0, 0.8, 0.0), Look(80.0, 25.0, 1.2, 3.0)),
        block_length=(40.0, 150.0),
        object_gap=(20.0, 60.0),
        windows=False,
        sun=(20.0, 55.0),
        ambient=0.45,
        traffic=Traffic(lead=0.3, oncoming=0.6, speed=(15.0, 25.0)),
        camera=CAR_CAMERA,
        markings=(Marking(-LANE_OFFSET / 2, dash=(6.0, 12.0)), Marking(2.0, width=0.25), Marking(-LANE_OFFSET - 1.9, width=0.25)),
        pavement=Pavement((-LANE_OFFSET - 2.3, 2.6), Look(105.0, 6.0, 0.8, 20.0)),
        hatch=Hatch(band=(-LANE_OFFSET - 1.7, -0.3)),
        barrier=Barrier(),
    ),
}
"""The built-in families, by name."""
# The street world as it was before renderer 4, with its markings: ground and sky textured
# everywhere, so flow and corners are well posed on every pixel. For tests of the geometry (flow
# against depth and pose, the classical baseline) and for upper bounds, not for training a model
# meant for real frames.
FAMILIES["textured"] = dataclasses.replace(
    FAMILIES["street"], name="textured", looks=(Look(110.0, 34.0, 0.9, 10.0), *FAMILIES["street"].looks[1:]), sky=TEXTURED_SKY
)


def family(name: str) -> Family:
    """The built-in family ``name``.

    Raises:
      ValueError: naming the known families.

    >>> family("suburb").uses_foliage, family("street").sun
    (True, None)
    """
    try:
        return FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown world family {name!r} (known: {', '.join(FAMILIES)})") from None


def parse_worlds(entries: "tuple[str, ...] | list[str]", sequences: "tuple[str, ...] | list[str]") -> dict[str, str]:
    """The family of each sequence, from ``"NN=family"`` entries (unlisted sequences: ``street``).

    Raises:
      ValueError: an entry that is not ``NN=family``, a family that does not exist, or a
        sequence named twice.

    >>> parse_worlds(["01=suburb"], ["00", "01"])
    {'00': 'street', '01': 'suburb'}
    """
    out = {name: "street" for name in sequences}
    seen: set[str] = set()
    for entry in entries:
        name, sep, fam = str(entry).partition("=")
        if not sep or not name or not fam:
            raise ValueError(f"a world entry is SEQUENCE=FAMILY, e.g. '05=suburb'; got {entry!r}")
        if name in seen:
            raise ValueError(f"sequence {name} is given two world families")
        family(fam)
        seen.add(name)
        out[name] = fam
    return out
