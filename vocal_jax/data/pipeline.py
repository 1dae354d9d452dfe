"""The grain input pipeline over the flow cache (the only module that imports grain).

Training batches are built as GLOBAL batches first: one seeded shuffle of all training pairs
per epoch, cut into global batches of ``batch_size``; JAX process ``p`` of ``P`` then reads
rows ``[p·B/P, (p+1)·B/P)`` of every global batch. So the shards are disjoint, together
cover every global batch, and a run on P processes sees exactly the batches of a run on one
process: multi-host training is the same computation, not merely a similar one.

Batches are dicts of fixed-shape numpy arrays::

    {"flow": (B, S, S, 2) float32, "label": (B, 6) float32, "index": (B,) int64}

``index`` numbers the pairs of the concatenated training sequences (for tests and logging).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Iterator
from typing import Any

import grain
import numpy as np

from vocal_jax.data.cache import load_sequence
from vocal_jax.data.augmentations import AUGMENT_SEED_OFFSET, Augmentations, Batch, Draws, apply

# The nested subsets of the data-scale study are drawn with this fixed seed, independent of
# the training seed, so that fraction 0.4 contains fraction 0.2 in every experiment.
FRACTION_SEED = 20260
# Below this a DoF's spread is treated as zero (tiny data sets) rather than divided by.
LABEL_STD_FLOOR = 1e-6


def nested_subset(n: int, fraction: float, *, seed: int = FRACTION_SEED) -> np.ndarray:
    """Sorted indices of the first ⌈fraction·n⌉ items of a fixed permutation of range(n).

    Subsets for increasing fractions are nested: ``nested_subset(n, 0.2) ⊂ nested_subset(n, 0.4)``.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"train_fraction must be in (0, 1]; got {fraction}")
    order = np.random.default_rng(seed).permutation(n)
    return np.sort(order[: math.ceil(fraction * n)])


def spread_indices(n: int, k: int) -> np.ndarray:
    """k distinct indices evenly spread over range(n), in order (all of them when k >= n).

    >>> spread_indices(10, 4)
    array([0, 3, 6, 9])
    """
    return np.arange(n) if k >= n else np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))


@dataclasses.dataclass
class PairReader:
    """Reads rows of the concatenated sequences' caches; picklable for grain's worker processes.

    Attributes:
      cache_dir: the flow cache folder.
      sequences: names of the sequences, concatenated in this order.
    """

    cache_dir: str
    sequences: tuple[str, ...]

    def __post_init__(self) -> None:
        # Opened here, once, not lazily in __call__: grain calls readers from several threads,
        # and np.load's header parsing (ast.literal_eval) is not thread-safe in CPython 3.11
        # ("AST constructor recursion depth mismatch").
        self._arrays = [load_sequence(self.cache_dir, s) for s in self.sequences]
        self.lengths = np.array([len(labels) for _, labels in self._arrays])
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def labels(self) -> np.ndarray:
        """(n, 6) float64: the labels of every pair, in order."""
        return np.concatenate([labels for _, labels in self._arrays])

    def __getstate__(self) -> dict[str, Any]:
        # Memory maps are reopened in each worker rather than pickled.
        return {"cache_dir": self.cache_dir, "sequences": self.sequences}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.cache_dir, self.sequences = state["cache_dir"], state["sequences"]
        self.__post_init__()

    def __call__(self, indices: np.ndarray) -> Batch:
        indices = np.asarray(indices, dtype=np.int64)
        seq = np.searchsorted(self.offsets, indices, side="right") - 1
        local = indices - self.offsets[seq]
        flow = np.empty((len(indices), *self._arrays[0][0].shape[1:]), np.float32)
        label = np.empty((len(indices), 6), np.float32)
        for row, (s, k) in enumerate(zip(seq, local)):
            flows, labels = self._arrays[s]
            flow[row] = flows[k]
            label[row] = labels[k]
        return {"flow": flow, "label": label, "index": indices}


def _local_rows(batch: np.ndarray, process_index: int, process_count: int) -> np.ndarray:
    local = len(batch) // process_count
    return batch[process_index * local : (process_index + 1) * local]


@dataclasses.dataclass(frozen=True)
class LabelScale:
    """The per-DoF standardisation of the labels (docs/conventions.md §5).

    The heads learn ``(label − mean) / std`` with the training split's statistics; their
    outputs go back to metres and radians with the same numbers.

    Attributes:
      mean: (6,) the training pairs' mean label.
      std: (6,) their standard deviation (at least :data:`LABEL_STD_FLOOR`).

    >>> scale = LabelScale(np.zeros(6), np.full(6, 2.0))
    >>> scale.to_metric(scale.standardize(np.ones((1, 6))).T).tolist()
    [[1.0, 1.0, 1.0, 1.0, 1.0, 1.0]]
    """

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, reader: PairReader, fraction: float = 1.0) -> LabelScale:
        """The statistics of the training pairs the loader reads (the nested subset of ``fraction``);
        a DoF that never varies (possible on tiny data) gets the floor, not a zero std."""
        labels = reader.labels
        labels = labels[nested_subset(len(labels), fraction)]
        return cls(labels.mean(axis=0), np.maximum(labels.std(axis=0), LABEL_STD_FLOOR))

    def standardize(self, labels: np.ndarray) -> np.ndarray:
        """(n, 6) metres and radians → (n, 6) float32 in the units the heads learn."""
        return ((np.asarray(labels, np.float64) - self.mean) / self.std).astype(np.float32)

    def to_metric(self, predictions: np.ndarray) -> np.ndarray:
        """(6, n) standardised head outputs → (n, 6) float64 metres and radians."""
        return np.asarray(predictions, np.float64).T * self.std + self.mean


def train_dataset(
    reader: PairReader,
    *,
    batch_size: int,
    seed: int,
    fraction: float = 1.0,
    num_epochs: int | None = None,
    process_index: int = 0,
    process_count: int = 1,
    mirror: float = 0.0,
    speed_scale: float = 1.0,
    flow_dropout: float = 0.0,
    road_shortfall: float = 0.0,
) -> grain.MapDataset:
    """Shuffled training batches as a random-access grain ``MapDataset``.

    Args:
      reader: the training sequences' cache.
      batch_size: the GLOBAL batch size (divisible by ``process_count``).
      seed: shuffle seed; each epoch gets its own permutation.
      fraction: the nested data-scale subset (1.0: all pairs).
      num_epochs: None repeats forever; otherwise the final partial batch is dropped.
      process_index: this JAX process.
      process_count: the number of JAX processes.
      mirror, speed_scale, flow_dropout, road_shortfall: the training augmentations
        (:class:`vocal_jax.data.augmentations.Augmentations`, docs/conventions.md §9), all off by
        default. Drawn per row of the GLOBAL batch, seeded by the batch's index, so resumed runs
        and any number of processes draw the same rows.

    Returns:
      A MapDataset whose item k is the process's share of global batch k.
    """
    if batch_size % process_count:
        raise ValueError(f"batch size {batch_size} is not divisible by the {process_count} processes")
    subset = nested_subset(len(reader), fraction)
    if len(subset) < batch_size:
        raise ValueError(f"{len(subset)} training pairs (fraction {fraction}) cannot fill one batch of {batch_size}")
    augment = Augmentations(mirror=mirror, speed_scale=speed_scale, flow_dropout=flow_dropout, road_shortfall=road_shortfall)
    batches = grain.MapDataset.source(subset).shuffle(seed=seed).repeat(num_epochs).batch(batch_size, drop_remainder=True)
    local = functools.partial(_local_rows, process_index=process_index, process_count=process_count)
    if not augment.any:
        return batches.map(local).map(reader)
    return (
        batches.random_map(augment.draw, seed=seed + AUGMENT_SEED_OFFSET)
        .map(functools.partial(_local_draws, process_index=process_index, process_count=process_count))
        .map(functools.partial(_read_augmented, reader=reader))
    )


def _local_draws(item: Draws, *, process_index: int, process_count: int) -> Draws:
    return tuple(_local_rows(a, process_index, process_count) for a in item)  # type: ignore[return-value]


def _read_augmented(item: Draws, *, reader: PairReader) -> Batch:
    return apply(reader(item[0]), item)


def train_iterator(dataset: grain.MapDataset, *, workers: int = 0, buffer: int = 4) -> grain.DatasetIterator:
    """An iterator over ``dataset`` with ``workers`` prefetching processes (0: in this process).

    Its ``get_state()`` / ``set_state()`` (a small JSON-able dict) save and restore the position,
    so a resumed run continues with exactly the next batch.
    """
    ds = dataset.to_iter_dataset()
    if workers > 0:
        ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=buffer))
    return iter(ds)


def fixed_batches(reader: PairReader, indices: np.ndarray, *, batch_size: int) -> Iterator[tuple[Batch, int]]:
    """Given pairs (indices into the reader's concatenated sequences) in order, in fixed-shape batches.

    Yields:
      ``(batch, valid)``: ``batch_size`` rows of which the first ``valid`` are real; the last
      batch is padded by repeating its final row, so every batch has the same shape (one trace).
    """
    indices = np.asarray(indices, dtype=np.int64)
    for start in range(0, len(indices), batch_size):
        idx = indices[start : start + batch_size]
        valid = len(idx)
        yield reader(np.concatenate([idx, np.full(batch_size - valid, idx[-1])])), valid


def eval_batches(cache_dir: str | os.PathLike, name: str, *, batch_size: int) -> Iterator[tuple[Batch, int]]:
    """Every pair of one sequence in order, in fixed-shape batches (the last one padded)."""
    reader = PairReader(str(cache_dir), (name,))
    yield from fixed_batches(reader, np.arange(len(reader)), batch_size=batch_size)
