"""The training augmentations, all in flow space (docs/conventions.md §9): what each does to a
window, and the per-row draws that pick them.

Each works on the cached window the network reads, after the flow, so none needs a frame or a
second Farneback run. The draws come per row of the GLOBAL batch from their own seeded stream
(:data:`AUGMENT_SEED_OFFSET`), each augmentation's after those of the ones before it: a resumed
run and any number of processes draw the same rows, and turning one more augmentation on leaves
the others' draws as they were.
Only the mirror and the speed factor change a row's label; the dropout and the road shortfall
imitate Farneback's failures on real frames, which leave the motion as it was.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from vocal_jax.geometry import mirror_6dof

Batch = dict[str, np.ndarray]

# The largest speed-scale augmentation factor (docs/conventions.md §9): beyond 2× the first-order
# picture (flow proportional to the motion) and Farneback's own behaviour at large displacements
# part ways. A bound, not a tuned value.
MAX_SPEED_SCALE = 2.0


# The flow dropout augmentation (docs/conventions.md §9): blobs from a smooth random field on a
# grid of this many cells a side (each blob about a sixth of the window across), covering up to
# this share of the window.
DROPOUT_GRID = 6
DROPOUT_MAX_AREA = 0.5


def drop_flow(flow: np.ndarray, field: np.ndarray, area: float) -> np.ndarray:
    """The window with its flow set to zero on the ``area`` share where a smooth field is highest.

    Zero is what Farneback returns where a real frame has no texture to track (a saturated sky,
    asphalt at speed: benchmarks/RESULTS.md, "Real gap"), whatever the true flow there.

    Args:
      flow: (H, W, 2) one window.
      field: (g, g) random values, resized bicubically to the window (smooth blobs).
      area: the share of the window dropped, in [0, 1).

    Returns:
      (H, W, 2) a copy, zero on ⌊area · H·W⌋ pixels or so (ties aside).

    >>> f = np.ones((4, 4, 2), np.float32)
    >>> float((drop_flow(f, np.arange(4.0).reshape(2, 2), 0.5) == 0).all(axis=-1).mean())
    0.5
    """
    out = np.array(flow, copy=True)
    if area <= 0.0:
        return out
    rows, cols = flow.shape[:2]
    smooth = cv2.resize(np.asarray(field, np.float32), (cols, rows), interpolation=cv2.INTER_CUBIC)
    out[smooth >= np.quantile(smooth, 1.0 - area)] = 0.0
    return out


# The road shortfall augmentation (docs/conventions.md §9): Farneback reads the real road's
# lowest rows short, never long, where it reads ours true. On the real on-ramp, turned to the
# renders' mount, both components fall short together from about 0.55 of the window's height,
# to a fifth at the bottom with two pyramid levels (benchmarks/RESULTS.md, "Real clips": "What the
# turned on-ramp's bottom rows read"; 0.56 with all three, "Every pyramid level"): the shortened
# band starts in this share of the window's height and falls linearly to a factor drawn from this
# range, which reaches that deep.
SHORTFALL_START = (0.5, 0.8)
SHORTFALL_FACTOR = (0.0, 0.6)


def shorten_road(flow: np.ndarray, start: float, factor: float) -> np.ndarray:
    """The window with its rows below ``start`` (a share of its height) shortened: multiplied by
    a factor falling linearly from 1 at that row to ``factor`` at the bottom row.

    Args:
      flow: (H, W, 2) one window.
      start: in [0, 1): the first shortened row, as a share of H.
      factor: the bottom row's factor (1: nothing changes).

    Returns:
      (H, W, 2) a copy.

    >>> f = np.ones((4, 1, 2), np.float32)
    >>> shorten_road(f, 0.5, 0.0)[:, 0, 0].tolist()
    [1.0, 1.0, 0.5, 0.0]
    """
    rows = flow.shape[0]
    first = int(np.ceil(start * rows))
    ramp = np.ones(rows, np.float32)
    if first < rows:
        ramp[first:] = np.linspace(1.0, factor, rows - first + 1, dtype=np.float32)[1:]
    return flow * ramp[:, None, None]


def mirror_flow(flow: np.ndarray) -> np.ndarray:
    """The flow of the left–right mirrored world: columns reversed, dx negated.

    For (..., H, W, 2) windows; exactly the flow a camera whose principal point is mirrored
    about the window's centre column sees of the mirrored scene, whose motion is
    :func:`vocal_jax.geometry.mirror_6dof` of the original (docs/conventions.md §9).

    >>> f = np.arange(1.0, 7.0).reshape(1, 3, 2)  # one row of three (dx, dy) vectors
    >>> mirror_flow(f)[0].tolist()
    [[-5.0, 6.0], [-3.0, 4.0], [-1.0, 2.0]]
    """
    out = np.array(flow[..., ::-1, :], copy=True)
    out[..., 0] = -out[..., 0]
    return out


# The augmentation draws get their own stream, apart from the shuffle's (same training seed).
AUGMENT_SEED_OFFSET = 7919
# Per global row: the pair's index, mirrored or not, the speed factor, the dropped share and its
# field, the shortfall's start and bottom factor (1: none).
Draws = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclasses.dataclass(frozen=True)
class Augmentations:
    """How often each augmentation is drawn (all off by default).

    Attributes:
      mirror: the probability of a pair shown left–right mirrored (:func:`mirror_flow`, its label
        by :func:`vocal_jax.geometry.mirror_6dof`).
      speed_scale: r ≥ 1: each row's flow and its label (all six numbers) multiplied by one
        factor drawn log-uniformly from [1/r, r], the first-order flow of the same scene under a
        faster or slower motion (at most :data:`MAX_SPEED_SCALE`; 1: off).
      flow_dropout: the probability of a row's flow set to zero on smooth blobs covering a share
        of the window drawn from [0, :data:`DROPOUT_MAX_AREA`], as Farneback leaves textureless
        regions (:func:`drop_flow`).
      road_shortfall: the probability of a row's lowest window rows read short, as Farneback
        reads a real road (:func:`shorten_road`): from a start row drawn in
        :data:`SHORTFALL_START` of the height down, by a factor falling to one drawn from
        :data:`SHORTFALL_FACTOR`.
    """

    mirror: float = 0.0
    speed_scale: float = 1.0
    flow_dropout: float = 0.0
    road_shortfall: float = 0.0

    def __post_init__(self) -> None:
        for name in ("mirror", "flow_dropout", "road_shortfall"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1]; got {getattr(self, name)}")
        if not 1.0 <= self.speed_scale <= MAX_SPEED_SCALE:
            raise ValueError(f"speed_scale must be in [1, {MAX_SPEED_SCALE}]; got {self.speed_scale}")

    @property
    def any(self) -> bool:
        """Whether any augmentation is on."""
        return self != Augmentations()

    def draw(self, indices: np.ndarray, rng: np.random.Generator) -> Draws:
        """The draws for one global batch of pairs ``indices`` (n,), in the order of :data:`Draws`."""
        n = len(indices)
        mirrored = rng.random(n) < self.mirror if self.mirror > 0.0 else np.zeros(n, bool)
        bound = np.log(self.speed_scale)
        scale = np.exp(rng.uniform(-bound, bound, n)) if self.speed_scale > 1.0 else np.ones(n)
        area, field = np.zeros(n), np.zeros((n, DROPOUT_GRID, DROPOUT_GRID))
        if self.flow_dropout > 0.0:
            area = np.where(rng.random(n) < self.flow_dropout, rng.uniform(0.0, DROPOUT_MAX_AREA, n), 0.0)
            field = rng.normal(size=(n, DROPOUT_GRID, DROPOUT_GRID))
        start, factor = np.ones(n), np.ones(n)
        if self.road_shortfall > 0.0:
            short = rng.random(n) < self.road_shortfall
            start = np.where(short, rng.uniform(*SHORTFALL_START, n), 1.0)
            factor = np.where(short, rng.uniform(*SHORTFALL_FACTOR, n), 1.0)
        return (indices, mirrored, scale.astype(np.float32), area.astype(np.float32), field.astype(np.float32),
                start.astype(np.float32), factor.astype(np.float32))


def apply(batch: Batch, draws: Draws) -> Batch:
    """``batch`` (its ``"flow"`` (n, H, W, 2) and ``"label"`` (n, 6) changed in place) augmented
    as ``draws`` say, rows in the order of ``draws``' indices; it gains each row's draws as
    ``"mirrored"``, ``"scale"``, ``"dropped"`` (share) and ``"shortfall"`` (bottom factor)."""
    _, mirrored, scale, area, field, start, factor = draws
    if mirrored.any():
        batch["flow"][mirrored] = mirror_flow(batch["flow"][mirrored])
        batch["label"][mirrored] = mirror_6dof(batch["label"][mirrored]).astype(batch["label"].dtype)
    batch["flow"] *= scale[:, None, None, None]
    batch["label"] *= scale[:, None]
    for row in np.flatnonzero(area > 0):
        batch["flow"][row] = drop_flow(batch["flow"][row], field[row], float(area[row]))
    for row in np.flatnonzero(factor < 1.0):
        batch["flow"][row] = shorten_road(batch["flow"][row], float(start[row]), float(factor[row]))
    batch["mirrored"], batch["scale"], batch["dropped"], batch["shortfall"] = mirrored, scale, area, factor
    return batch
