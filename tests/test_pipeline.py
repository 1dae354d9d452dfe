"""The grain pipeline: determinism, epochs, process shards, nested fractions, resumable state."""

import numpy as np
import pytest

from vocal_jax.data import cache, pipeline
from vocal_jax.flow import FlowWindow

SMALL = FlowWindow("crop_resize", crop=96, size=16)
N_PAIRS = 8 + 12  # toy sequences 00 and 01


@pytest.fixture
def cache_dir(toy_root, tmp_path):
    out = tmp_path / "cache"
    cache.prepare(toy_root, out, ["00", "01"], window=SMALL, progress=False)
    return out


def _indices(ds, n):
    return [ds[k]["index"].tolist() for k in range(n)]


def test_batches_are_fixed_shape_numpy(cache_dir):
    ds = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=0)
    b = ds[0]
    assert b["flow"].shape == (4, 16, 16, 2) and b["flow"].dtype == np.float32
    assert b["label"].shape == (4, 6) and b["label"].dtype == np.float32
    flows, labels = cache.load_sequence(cache_dir, "01")
    row = int(np.argmax(b["index"]))
    if b["index"][row] >= 8:  # a pair of sequence 01
        k = b["index"][row] - 8
        np.testing.assert_array_equal(b["flow"][row], flows[k].astype(np.float32))
        np.testing.assert_allclose(b["label"][row], labels[k], rtol=1e-6)


def test_seeded_and_reshuffled_per_epoch(cache_dir):
    a = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=3)
    b = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=3)
    c = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=4)
    assert _indices(a, 10) == _indices(b, 10) != _indices(c, 10)
    epoch0 = sum(_indices(a, 5), [])
    epoch1 = sum(_indices(a, 10)[5:], [])
    assert sorted(epoch0) == sorted(epoch1) == list(range(N_PAIRS))
    assert epoch0 != epoch1


def test_finite_epochs_drop_the_remainder(cache_dir):
    ds = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=6, seed=0, num_epochs=1)
    assert len(ds) == N_PAIRS // 6
    assert all(len(ds[k]["index"]) == 6 for k in range(len(ds)))


def test_process_shards_are_disjoint_and_cover_the_global_batch(cache_dir):
    whole = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=1)
    shards = [pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=1, process_index=p, process_count=2) for p in range(2)]
    for k in range(10):
        parts = [s[k]["index"].tolist() for s in shards]
        assert len(parts[0]) == len(parts[1]) == 2
        assert not set(parts[0]) & set(parts[1])
        assert parts[0] + parts[1] == whole[k]["index"].tolist()
    with pytest.raises(ValueError, match="not divisible by the 3 processes"):
        pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=1, process_count=3)


def test_nested_fractions(cache_dir):
    subsets = [set(pipeline.nested_subset(1000, f).tolist()) for f in (0.2, 0.4, 0.6, 0.8, 1.0)]
    assert [len(s) for s in subsets] == [200, 400, 600, 800, 1000]
    assert all(a < b for a, b in zip(subsets, subsets[1:]))
    ds = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=2, seed=0, fraction=0.5)
    seen = set(sum(_indices(ds, 10), []))
    assert seen == set(pipeline.nested_subset(N_PAIRS, 0.5).tolist())
    with pytest.raises(ValueError, match=r"train_fraction must be in \(0, 1\]"):
        pipeline.nested_subset(10, 0.0)
    with pytest.raises(ValueError, match="cannot fill one batch"):
        pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=16, seed=0, fraction=0.5)


@pytest.mark.parametrize("workers", [0, 2])
def test_iterator_state_round_trip(cache_dir, workers):
    ds = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=2)
    it = pipeline.train_iterator(ds, workers=workers)
    first = [next(it)["index"].tolist() for _ in range(3)]
    state = it.get_state()
    rest = [next(it)["index"].tolist() for _ in range(4)]
    assert first + rest == _indices(ds, 7)
    again = pipeline.train_iterator(ds, workers=workers)
    again.set_state(state)
    assert [next(again)["index"].tolist() for _ in range(4)] == rest
    for i in (it, again):
        if hasattr(i, "close"):
            i.close()


def test_eval_batches_cover_the_sequence_in_order(cache_dir):
    batches = list(pipeline.eval_batches(cache_dir, "01", batch_size=5))
    assert [v for _, v in batches] == [5, 5, 2]
    order = np.concatenate([b["index"][:v] for b, v in batches])
    np.testing.assert_array_equal(order, np.arange(12))
    assert all(b["flow"].shape == (5, 16, 16, 2) for b, _ in batches)


def test_mirrored_rows_carry_the_mirrored_flow_and_label(cache_dir):
    """mirror=p: the same global batches, each row mirrored with probability p (flow by
    augmentations.mirror_flow, label by geometry.mirror_6dof), drawn per global row: resumable and the
    same on any number of processes."""
    from vocal_jax.data.augmentations import mirror_flow
    from vocal_jax.geometry import mirror_6dof

    plain = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=1)
    mirrored = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=1, mirror=0.5)
    again = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=1, mirror=0.5)
    drawn = []
    for k in range(20):
        a, b = plain[k], mirrored[k]
        np.testing.assert_array_equal(a["index"], b["index"])
        m = b["mirrored"]
        np.testing.assert_array_equal(m, again[k]["mirrored"])
        np.testing.assert_array_equal(b["flow"][~m], a["flow"][~m])
        np.testing.assert_array_equal(b["flow"][m], mirror_flow(a["flow"][m]))
        np.testing.assert_allclose(b["label"][m], mirror_6dof(a["label"][m]), rtol=1e-6)
        np.testing.assert_array_equal(b["label"][~m], a["label"][~m])
        drawn.append(m)
    share = np.concatenate(drawn).mean()
    assert 0.3 < share < 0.7, share
    halves = [pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=1, mirror=0.5, process_index=p, process_count=2) for p in (0, 1)]
    for k in range(5):
        np.testing.assert_array_equal(np.concatenate([h[k]["mirrored"] for h in halves]), mirrored[k]["mirrored"])
        np.testing.assert_array_equal(np.concatenate([h[k]["flow"] for h in halves]), mirrored[k]["flow"])
    assert "mirrored" not in plain[0]
    with pytest.raises(ValueError, match="probability"):
        pipeline.train_dataset(pipeline.PairReader(str(cache_dir), ("00", "01")), batch_size=4, seed=1, mirror=1.5)


def test_speed_scaled_rows_carry_one_factor_on_flow_and_label(cache_dir):
    """speed_scale=r: each row's flow and label × one factor in [1/r, r], drawn per global row
    after the mirror (which rows are mirrored does not change); resumable and the same on any
    number of processes."""
    reader = pipeline.PairReader(str(cache_dir), ("00", "01"))
    plain = pipeline.train_dataset(reader, batch_size=4, seed=1)
    mirrored = pipeline.train_dataset(reader, batch_size=4, seed=1, mirror=0.5)
    both = pipeline.train_dataset(reader, batch_size=4, seed=1, mirror=0.5, speed_scale=1.3)
    scaled = pipeline.train_dataset(reader, batch_size=4, seed=1, speed_scale=1.3)
    factors = []
    for k in range(20):
        a, m, b, c = plain[k], mirrored[k], both[k], scaled[k]
        np.testing.assert_array_equal(b["index"], a["index"])
        np.testing.assert_array_equal(b["mirrored"], m["mirrored"])
        f = b["scale"]
        np.testing.assert_allclose(b["flow"], m["flow"] * f[:, None, None, None], rtol=1e-6)
        np.testing.assert_allclose(b["label"], m["label"] * f[:, None], rtol=1e-6)
        assert not c["mirrored"].any()
        np.testing.assert_allclose(c["flow"], a["flow"] * c["scale"][:, None, None, None], rtol=1e-6)
        factors.append(f)
    factors = np.concatenate(factors)
    assert factors.min() >= 1 / 1.3 - 1e-6 and factors.max() <= 1.3 + 1e-6
    assert factors.min() < 0.85 and factors.max() > 1.15 and abs(np.median(np.log(factors))) < 0.1
    halves = [pipeline.train_dataset(reader, batch_size=4, seed=1, mirror=0.5, speed_scale=1.3, process_index=p, process_count=2) for p in (0, 1)]
    for k in range(5):
        np.testing.assert_array_equal(np.concatenate([h[k]["scale"] for h in halves]), both[k]["scale"])
        np.testing.assert_array_equal(np.concatenate([h[k]["flow"] for h in halves]), both[k]["flow"])
    for bad in (0.9, 2.5):
        with pytest.raises(ValueError, match="speed_scale"):
            pipeline.train_dataset(reader, batch_size=4, seed=1, speed_scale=bad)


def test_dropped_rows_keep_their_label_and_the_other_draws(cache_dir):
    """flow_dropout=p: a share p of the rows has its flow zeroed on blobs (augmentations.drop_flow), its
    label unchanged; drawn after the mirror and the speed factor, which stay as they were."""
    from vocal_jax.data.augmentations import DROPOUT_MAX_AREA

    reader = pipeline.PairReader(str(cache_dir), ("00", "01"))
    before = pipeline.train_dataset(reader, batch_size=4, seed=1, mirror=0.5, speed_scale=1.3)
    after = pipeline.train_dataset(reader, batch_size=4, seed=1, mirror=0.5, speed_scale=1.3, flow_dropout=0.5)
    shares = []
    for k in range(20):
        a, b = before[k], after[k]
        for key in ("index", "mirrored", "scale", "label"):
            np.testing.assert_array_equal(b[key], a[key])
        kept = b["dropped"] == 0
        np.testing.assert_array_equal(b["flow"][kept], a["flow"][kept])
        zero = (b["flow"] == 0).all(axis=-1).mean(axis=(1, 2))
        np.testing.assert_allclose(zero[~kept], b["dropped"][~kept], atol=0.02)
        shares.append(~kept)
    assert 0.3 < np.concatenate(shares).mean() < 0.7
    assert 0 < after[0]["dropped"].max() <= DROPOUT_MAX_AREA
    with pytest.raises(ValueError, match="flow_dropout"):
        pipeline.train_dataset(reader, batch_size=4, seed=1, flow_dropout=1.5)


def test_shortened_rows_keep_their_label_and_the_other_draws(cache_dir):
    """road_shortfall=p: a share p of the rows has its lowest window rows shortened
    (augmentations.shorten_road), its label unchanged; drawn after the mirror, the speed factor and the
    dropout, which stay as they were."""
    from vocal_jax.data.augmentations import SHORTFALL_FACTOR, SHORTFALL_START

    reader = pipeline.PairReader(str(cache_dir), ("00", "01"))
    before = pipeline.train_dataset(reader, batch_size=4, seed=1, mirror=0.5, speed_scale=1.3, flow_dropout=0.3)
    after = pipeline.train_dataset(reader, batch_size=4, seed=1, mirror=0.5, speed_scale=1.3, flow_dropout=0.3, road_shortfall=0.5)
    shares = []
    for k in range(20):
        a, b = before[k], after[k]
        for key in ("index", "mirrored", "scale", "dropped", "label"):
            np.testing.assert_array_equal(b[key], a[key])
        kept = b["shortfall"] == 1.0
        np.testing.assert_array_equal(b["flow"][kept], a["flow"][kept])
        rows = a["flow"].shape[1]
        top = int(np.ceil(SHORTFALL_START[0] * rows))
        np.testing.assert_array_equal(b["flow"][:, :top], a["flow"][:, :top])  # never above the band
        assert np.all(np.abs(b["flow"]) <= np.abs(a["flow"]) + 1e-6)
        assert np.all((b["shortfall"][~kept] >= SHORTFALL_FACTOR[0]) & (b["shortfall"][~kept] < SHORTFALL_FACTOR[1]))
        shares.append(~kept)
    assert 0.3 < np.concatenate(shares).mean() < 0.7
    with pytest.raises(ValueError, match="road_shortfall"):
        pipeline.train_dataset(reader, batch_size=4, seed=1, road_shortfall=-0.1)


def test_label_scale_by_hand():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(6, 5)).astype(np.float32)
    mean, std = rng.normal(size=6), rng.uniform(0.1, 2.0, size=6)
    scale = pipeline.LabelScale(mean, std)
    got = scale.to_metric(p)
    assert got.shape == (5, 6) and got.dtype == np.float64
    for i in range(5):
        for h in range(6):
            assert got[i, h] == pytest.approx(float(p[h, i]) * std[h] + mean[h], rel=1e-12, abs=1e-15)
    back = scale.standardize(got)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, p.T, rtol=1e-6, atol=1e-6)


def test_label_scale_fits_the_nested_subset_with_a_floor(cache_dir):
    reader = pipeline.PairReader(str(cache_dir), ("00", "01"))
    scale = pipeline.LabelScale.fit(reader, 0.5)
    chosen = reader.labels[pipeline.nested_subset(len(reader), 0.5)]
    np.testing.assert_allclose(scale.mean, chosen.mean(axis=0))
    np.testing.assert_allclose(scale.std, np.maximum(chosen.std(axis=0), pipeline.LABEL_STD_FLOOR))
    assert scale.std.min() >= pipeline.LABEL_STD_FLOOR
