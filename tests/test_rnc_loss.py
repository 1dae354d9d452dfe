"""Tests of vocal_jax.rnc_loss against an independent loop oracle, hand-computed values,
invariances (hypothesis), finiteness at extremes, and the JAX transforms it must survive.

float64 checks run inside ``jax.enable_x64(True)`` blocks, so no global x64 state leaks into
other test modules of the same pytest process.
"""

from __future__ import annotations

import math
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vocal_jax.rnc_loss import rnc_loss, sup_rnc_loss

REPO = pathlib.Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- the oracle
def oracle(
    f: np.ndarray,
    y: np.ndarray,
    *,
    tau: float = 2.0,
    label_distance: str = "l1",
    feature_similarity: str = "l2",
    mask: np.ndarray | None = None,
) -> tuple[float, np.ndarray]:
    """docs/conventions.md §5 written as plain loops over i, j, k in float64: the loss and d loss / d f.

    The gradient is the hand-derived chain rule: with G_ik = ∂l/∂s_ik,
    ∂l/∂f_i = Σ_k (G_ik + G_ki) ∂s_ik/∂f_i, and ∂‖a − b‖/∂a = 0 where a = b.
    """
    f = np.asarray(f, np.float64)
    y = np.asarray(y, np.float64).reshape(len(f), -1)
    rows = [i for i in range(len(f)) if mask is None or mask[i]]
    m = len(rows)
    grad = np.zeros_like(f)
    if m < 2:
        return 0.0, grad

    def sim(i: int, k: int) -> float:
        if feature_similarity == "l2":
            return -math.sqrt(sum((f[i] - f[k]) ** 2)) / tau
        return float(f[i] @ f[k]) / (np.linalg.norm(f[i]) * np.linalg.norm(f[k])) / tau

    def dist(i: int, k: int) -> float:
        if label_distance == "l1":
            return float(sum(abs(y[i] - y[k])))
        return math.sqrt(sum((y[i] - y[k]) ** 2))

    s = {(i, k): sim(i, k) for i in rows for k in rows if i != k}
    d = {(i, k): dist(i, k) for i in rows for k in rows if i != k}
    g = {key: 0.0 for key in s}
    total = 0.0
    for i in rows:
        for j in rows:
            if j == i:
                continue
            den = [k for k in rows if k != i and d[i, k] >= d[i, j]]
            top = max(s[i, k] for k in den)
            z = sum(math.exp(s[i, k] - top) for k in den)
            total += top + math.log(z) - s[i, j]
            g[i, j] -= 1.0
            for k in den:
                g[i, k] += math.exp(s[i, k] - top) / z
    scale = 1.0 / (m * (m - 1))
    for (i, k), gik in g.items():
        both = (gik + g[k, i]) * scale
        if feature_similarity == "l2":
            diff = f[i] - f[k]
            norm = math.sqrt(sum(diff**2))
            if norm > 0:
                grad[i] += both * (-diff / (norm * tau))
        else:
            ni, nk = np.linalg.norm(f[i]), np.linalg.norm(f[k])
            cos = float(f[i] @ f[k]) / (ni * nk)
            grad[i] += both * (f[k] / (ni * nk) - cos * f[i] / ni**2) / tau
    return total * scale, grad


def random_case(seed: int, n: int = 14, d: int = 5, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Features with duplicated rows and labels in multiples of 1/4 (many exact ties)."""
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(n, d))
    f[1] = f[n // 2]
    f[n - 1] = f[2]
    y = np.round(rng.normal(size=(n, k)) * 2.0) / 4.0
    return f, (y[:, 0] if k == 1 else y)


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


CONFIGS = [
    dict(label_distance="l1", feature_similarity="l2", k=1),
    dict(label_distance="l1", feature_similarity="l2", k=3),
    dict(label_distance="l2", feature_similarity="l2", k=2),
    dict(label_distance="l1", feature_similarity="cosine", k=1),
]


# --------------------------------------------------------------------------- exactness
def test_golden_three_rows_by_hand() -> None:
    # f = 0, 1, 3 on a line, y = 0, 1, 2, τ = 2: s01 = −½, s02 = −3/2, s12 = −1.
    # Anchor 1 has a tie (d10 = d12 = 1), so both of its pairs share the denominator {0, 2}.
    # Pairs with a non-empty "others" set: (0,1): log(1+e^−1); (1,0): log(1+e^−½);
    # (1,2): log(1+e^½); (2,1): log(1+e^−½). The other two pairs contribute 0.
    expected = (math.log1p(math.exp(-1.0)) + 2 * math.log1p(math.exp(-0.5)) + math.log1p(math.exp(0.5))) / 6
    f = jnp.array([[0.0], [1.0], [3.0]])
    y = jnp.array([0.0, 1.0, 2.0])
    assert float(rnc_loss(f, y)) == pytest.approx(expected, rel=1e-6)
    # A strict rule (k with d_ik > d_ij, plus j) would give anchor 1 single-element sets.
    strict = (math.log1p(math.exp(-1.0)) + math.log1p(math.exp(-0.5))) / 6
    assert abs(float(rnc_loss(f, y)) - strict) > 0.1


def test_golden_four_rows_all_labels_tied_except_one() -> None:
    # y = 0, 0, 0, 1 and f = 0, 0, 2, 4 (1-D), τ = 1. Rows 0 and 1 coincide.
    # Anchor 0: d to 1, 2 is 0 (tie), to 3 is 1. Pairs (0,1), (0,2) share {1, 2, 3}:
    #   s01 = 0, s02 = −2, s03 = −4; Z = 1 + e^−2 + e^−4; terms log Z − 0 and log Z + 2; (0,3): 0.
    # Anchor 1 is the same as anchor 0. Anchor 2: s20 = s21 = −2, s23 = −2;
    #   pairs (2,0), (2,1) share {0, 1, 3}: log(3 e^−2) + 2 each; (2,3): 0.
    # Anchor 3: d30 = d31 = d32 = 1, all tied: s30 = s31 = −4, s32 = −2; Z = 2 e^−4 + e^−2;
    #   terms log Z + 4 (twice) and log Z + 2.
    z0 = math.log(1 + math.exp(-2) + math.exp(-4))
    z3 = math.log(2 * math.exp(-4) + math.exp(-2))
    total = 2 * (2 * z0 + 2) + 2 * math.log(3.0) + (3 * z3 + 10)
    f = jnp.array([[0.0], [0.0], [2.0], [4.0]])
    y = jnp.array([0.0, 0.0, 0.0, 1.0])
    assert float(rnc_loss(f, y, temperature=1.0)) == pytest.approx(total / 12, rel=1e-6)


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c['label_distance']}-{c['feature_similarity']}-k{c['k']}")
def test_matches_oracle_float64(config: dict) -> None:
    opts = dict(label_distance=config["label_distance"], feature_similarity=config["feature_similarity"])
    for seed in range(3):
        f, y = random_case(seed, k=config["k"])
        want, want_grad = oracle(f, y, **opts)
        with jax.enable_x64(True):
            loss, grad = jax.value_and_grad(lambda a: rnc_loss(a, jnp.asarray(y), **opts))(jnp.asarray(f))
            assert loss.dtype == jnp.float64
            assert rel_err(loss, want) < 1e-10
            assert rel_err(grad, want_grad) < 1e-8


@pytest.mark.parametrize("config", CONFIGS[::3], ids=lambda c: c["feature_similarity"])
def test_matches_oracle_float32(config: dict) -> None:
    opts = dict(label_distance=config["label_distance"], feature_similarity=config["feature_similarity"])
    f, y = random_case(5, n=24, d=8)
    want, want_grad = oracle(f, y, **opts)
    loss, grad = jax.value_and_grad(lambda a: rnc_loss(a, jnp.asarray(y, jnp.float32), **opts))(
        jnp.asarray(f, jnp.float32)
    )
    assert loss.dtype == jnp.float32
    assert rel_err(loss, want) < 1e-4
    assert rel_err(grad, want_grad) < 1e-4


def test_mask_matches_oracle_on_valid_rows_float64() -> None:
    f, y = random_case(11)
    mask = np.ones(len(f), bool)
    mask[[0, 5, 6]] = False
    want, want_grad = oracle(f, y, mask=mask)
    f_pad = f.copy()
    f_pad[~mask] = np.nan  # padding garbage must not leak into the loss or the gradient
    with jax.enable_x64(True):
        loss, grad = jax.value_and_grad(lambda a: rnc_loss(a, jnp.asarray(y), where=jnp.asarray(mask)))(
            jnp.asarray(f_pad)
        )
        assert rel_err(loss, want) < 1e-10
        assert rel_err(grad, want_grad) < 1e-8
        assert np.all(np.asarray(grad)[~mask] == 0.0)


def test_bf16_features_are_computed_in_float32() -> None:
    f, y = random_case(3, n=16, d=8)
    f16 = jnp.asarray(f, jnp.bfloat16)
    loss = rnc_loss(f16, jnp.asarray(y))
    assert loss.dtype == jnp.float32
    want, _ = oracle(np.asarray(f16.astype(jnp.float32)), y)
    assert rel_err(loss, want) < 1e-4
    grad = jax.grad(lambda a: rnc_loss(a, jnp.asarray(y)))(f16)
    assert grad.dtype == jnp.bfloat16 and bool(jnp.all(jnp.isfinite(grad.astype(jnp.float32))))


# --------------------------------------------------------------------------- finiteness
@pytest.mark.parametrize(
    "case",
    ["identical_features", "equal_labels", "huge_scale", "tiny_scale", "cosine_zero_rows"],
)
@pytest.mark.parametrize("temperature", [0.05, 2.0, 20.0])
def test_gradients_finite(case: str, temperature: float) -> None:
    f, y = random_case(7, n=16, d=8)
    similarity = "l2"
    if case == "identical_features":
        f = np.repeat(f[:1], len(f), axis=0)
    elif case == "equal_labels":
        y = np.zeros_like(y)
    elif case == "huge_scale":
        f = f * 1e30
    elif case == "tiny_scale":
        f = f * 1e-30
    else:
        f[:3] = 0.0
        similarity = "cosine"
    fn = lambda a: rnc_loss(a, jnp.asarray(y, jnp.float32), temperature=temperature, feature_similarity=similarity)
    loss, grad = jax.value_and_grad(fn)(jnp.asarray(f, jnp.float32))
    assert bool(jnp.isfinite(loss))
    assert bool(jnp.all(jnp.isfinite(grad)))


@pytest.mark.parametrize("similarity", ["l2", "cosine"])
@pytest.mark.parametrize("scale", [1e-4, 1e4])
def test_extreme_feature_scales_match_the_oracle(scale: float, similarity: str) -> None:
    """Values, not only finiteness: at feature norms ~1e-4 (every s_ij ≈ 0, the loss ≈ log of the
    denominator sizes) and ~1e4 (s_ij differences ~1e4, a one-hot softmax), the loss and its
    gradient equal the float64 loop oracle's, in float64 and in float32."""
    f, y = random_case(7, n=16, d=8)
    f = f * scale
    want, want_grad = oracle(f, y, feature_similarity=similarity)
    fn = lambda a, labels: rnc_loss(a, labels, feature_similarity=similarity)
    with jax.enable_x64(True):
        loss, grad = jax.value_and_grad(fn)(jnp.asarray(f), jnp.asarray(y))
        assert rel_err(loss, want) < 1e-10
        assert rel_err(grad, want_grad) < 1e-8
    loss, grad = jax.value_and_grad(fn)(jnp.asarray(f, jnp.float32), jnp.asarray(y, jnp.float32))
    assert loss.dtype == jnp.float32
    assert rel_err(loss, want) < 1e-5
    # At 1e4, s_ij ≈ 5e3 carries float32's absolute error ≈ 3e-4, which the softmax weights of
    # nearly tied pairs inherit (seen: 4.4e-4 relative; float64: 1e-12).
    assert rel_err(grad, want_grad) < (1e-4 if scale < 1 else 2e-3)


def test_identical_features_give_log_of_denominator_sizes() -> None:
    # All s equal: each pair's term is log |{k: d_ik ≥ d_ij}|, countable by hand.
    y = jnp.array([0.0, 1.0, 2.0])  # anchors 0 and 2: sizes 2, 1; anchor 1: tie, sizes 2, 2
    loss = rnc_loss(jnp.ones((3, 4)), y)
    assert float(loss) == pytest.approx((math.log(2) * 4) / 6, rel=1e-6)


@pytest.mark.parametrize("n_valid", [0, 1])
def test_fewer_than_two_valid_rows_is_zero_with_zero_gradient(n_valid: int) -> None:
    f, y = random_case(2, n=6, d=3)
    mask = jnp.arange(6) < n_valid
    loss, grad = jax.value_and_grad(lambda a: rnc_loss(a, jnp.asarray(y), where=mask))(jnp.asarray(f, jnp.float32))
    assert float(loss) == 0.0
    assert bool(jnp.all(grad == 0.0))
    single = jax.value_and_grad(lambda a: rnc_loss(a, jnp.zeros(1)))(jnp.ones((1, 3)))
    assert float(single[0]) == 0.0 and bool(jnp.all(single[1] == 0.0))


# --------------------------------------------------------------------------- properties
N_PROP, D_PROP = 12, 4
features_st = hnp.arrays(np.float32, (N_PROP, D_PROP), elements=st.floats(-3, 3, width=32))
labels_st = hnp.arrays(np.int32, (N_PROP,), elements=st.integers(-6, 6))  # quarters below: ties


@settings(max_examples=15, deadline=None)
@given(f=features_st, q=labels_st, seed=st.integers(0, 2**31 - 1))
def test_invariant_to_row_permutation(f: np.ndarray, q: np.ndarray, seed: int) -> None:
    y = q / 4.0
    perm = np.random.default_rng(seed).permutation(N_PROP)
    a = rnc_loss(jnp.asarray(f), jnp.asarray(y))
    b = rnc_loss(jnp.asarray(f[perm]), jnp.asarray(y[perm]))
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@settings(max_examples=15, deadline=None)
@given(
    f=features_st,
    q=labels_st,
    c=st.sampled_from([0.125, 0.5, 1.5, 3.0, 10.0]),
    t=st.integers(-100, 100),
)
def test_invariant_to_label_scale_and_shift(f: np.ndarray, q: np.ndarray, c: float, t: int) -> None:
    # Scales and shifts chosen so that c·y + t is exact in float32: ties survive exactly.
    y = q / 4.0
    a = rnc_loss(jnp.asarray(f), jnp.asarray(y, jnp.float32))
    b = rnc_loss(jnp.asarray(f), jnp.asarray(c * y + t, jnp.float32))
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


@settings(max_examples=15, deadline=None)
@given(f=features_st, q=labels_st, shift=hnp.arrays(np.float32, (D_PROP,), elements=st.floats(-50, 50, width=32)))
def test_invariant_to_feature_translation(f: np.ndarray, q: np.ndarray, shift: np.ndarray) -> None:
    y = jnp.asarray(q / 4.0, jnp.float32)
    a = rnc_loss(jnp.asarray(f), y)
    b = rnc_loss(jnp.asarray(f + shift), y)
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


@settings(max_examples=15, deadline=None)
@given(
    views=hnp.arrays(np.float32, (N_PROP // 2, 2, D_PROP), elements=st.floats(-3, 3, width=32)),
    q=hnp.arrays(np.int32, (N_PROP // 2,), elements=st.integers(-6, 6)),
    keep=hnp.arrays(np.bool_, (N_PROP // 2,)),
)
def test_views_layout_equals_flat_layout(views: np.ndarray, q: np.ndarray, keep: np.ndarray) -> None:
    y = q / 4.0
    flat = np.concatenate([views[:, 0], views[:, 1]])
    flat_y = np.concatenate([y, y])
    a = rnc_loss(jnp.asarray(views), jnp.asarray(y), where=jnp.asarray(keep))
    b = rnc_loss(jnp.asarray(flat), jnp.asarray(flat_y), where=jnp.asarray(np.concatenate([keep, keep])))
    np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------- transforms
def test_jit_traces_once_per_shape() -> None:
    traces = []

    def fn(f: jax.Array, y: jax.Array) -> jax.Array:
        traces.append(None)  # runs only while tracing
        return rnc_loss(f, y)

    jitted = jax.jit(fn)
    for seed in range(3):
        f, y = random_case(seed, n=10, d=4)
        got = jitted(jnp.asarray(f, jnp.float32), jnp.asarray(y, jnp.float32))
        assert rel_err(got, oracle(f, y)[0]) < 1e-4
    assert len(traces) == 1


def test_vmap_over_six_heads_matches_per_head() -> None:
    rng = np.random.default_rng(0)
    f = jnp.asarray(rng.normal(size=(6, 16, 8)), jnp.float32)
    y = jnp.asarray(np.round(rng.normal(size=(6, 16)) * 4) / 4, jnp.float32)
    p = jnp.asarray(rng.normal(size=(6, 16)), jnp.float32)
    batched = jax.jit(jax.vmap(jax.value_and_grad(sup_rnc_loss)))(f, p, y)
    for h in range(6):
        one = jax.value_and_grad(sup_rnc_loss)(f[h], p[h], y[h])
        np.testing.assert_allclose(batched[0][h], one[0], rtol=1e-6)
        np.testing.assert_allclose(batched[1][h], one[1], rtol=1e-5, atol=1e-8)


def test_inside_shard_map_on_gathered_features() -> None:
    mesh = jax.make_mesh((1,), ("data",))
    spec = jax.sharding.PartitionSpec("data")

    def step(f: jax.Array, y: jax.Array) -> jax.Array:
        f_all = jax.lax.all_gather(f, "data", tiled=True)
        y_all = jax.lax.all_gather(y, "data", tiled=True)
        # Every device computes the same loss; pmean makes it replicated for out_specs=P().
        return jax.lax.pmean(rnc_loss(f_all, y_all), "data")

    f, y = random_case(4, n=12, d=4)
    put = lambda x: jax.device_put(jnp.asarray(x, jnp.float32), jax.sharding.NamedSharding(mesh, spec))
    sharded = jax.jit(jax.shard_map(step, mesh=mesh, in_specs=(spec, spec), out_specs=jax.sharding.PartitionSpec()))
    got = jax.value_and_grad(lambda a: sharded(a, put(y)))(put(f))
    want = jax.value_and_grad(lambda a: rnc_loss(a, jnp.asarray(y, jnp.float32)))(jnp.asarray(f, jnp.float32))
    np.testing.assert_allclose(got[0], want[0], rtol=1e-6)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-5, atol=1e-8)


_TWO_DEVICE_SCRIPT = """
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import PartitionSpec as P
from vocal_jax.rnc_loss import sup_rnc_loss
assert len(jax.devices()) == 2
mesh = jax.make_mesh((2,), ("data",))
def heads(f, p, y):  # (6, n/2, d) per device: gather the batch, then vmap the six heads
    g = lambda x: jax.lax.all_gather(x, "data", axis=1, tiled=True)
    return jax.lax.pmean(jnp.sum(jax.vmap(sup_rnc_loss)(g(f), g(p), g(y))), "data")
rng = np.random.default_rng(0)
f = jnp.asarray(rng.normal(size=(6, 16, 8)), jnp.float32)
p = jnp.asarray(rng.normal(size=(6, 16)), jnp.float32)
y = jnp.asarray(np.round(rng.normal(size=(6, 16)) * 4) / 4, jnp.float32)
put = lambda x: jax.device_put(x, jax.sharding.NamedSharding(mesh, P(None, "data")))
sm = jax.shard_map(heads, mesh=mesh, in_specs=(P(None, "data"),) * 3, out_specs=P())
got = jax.jit(jax.value_and_grad(sm))(put(f), put(p), put(y))
want = jax.value_and_grad(lambda f: jnp.sum(jax.vmap(sup_rnc_loss)(f, p, y)))(f)
np.testing.assert_allclose(got[0], want[0], rtol=1e-6)
np.testing.assert_allclose(got[1], want[1], rtol=1e-5, atol=1e-8)
print("ok")
"""


def test_shard_map_on_two_host_devices() -> None:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, "-c", _TWO_DEVICE_SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok")


# --------------------------------------------------------------------------- SupRNC and errors
def test_sup_rnc_is_rnc_plus_weighted_l1_in_both_layouts() -> None:
    rng = np.random.default_rng(1)
    views = jnp.asarray(rng.normal(size=(5, 2, 4)), jnp.float32)
    y = jnp.asarray(np.round(rng.normal(size=(5,)) * 4) / 4, jnp.float32)
    pred = jnp.asarray(rng.normal(size=(5, 2)), jnp.float32)
    l1 = np.mean(np.abs(np.concatenate([pred[:, 0] - y, pred[:, 1] - y])))
    got = sup_rnc_loss(views, pred, y, weight=0.7)
    np.testing.assert_allclose(got, rnc_loss(views, y) + 0.7 * l1, rtol=1e-6)
    flat = sup_rnc_loss(jnp.concatenate([views[:, 0], views[:, 1]]), pred.T.reshape(-1), jnp.concatenate([y, y]), weight=0.7)
    np.testing.assert_allclose(got, flat, rtol=1e-6)
    grad = jax.grad(lambda p: sup_rnc_loss(views, p, y))(pred)  # λ · sign / n
    np.testing.assert_allclose(grad, 2.0 * np.sign(pred - y[:, None]) / 10, rtol=1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(features=np.zeros((4,)), labels=np.zeros(4)), "features must be"),
        (dict(features=np.zeros((4, 3, 2)), labels=np.zeros(4)), "features must be"),
        (dict(features=np.zeros((4, 3)), labels=np.zeros(5)), "labels"),
        (dict(features=np.zeros((3, 2, 3)), labels=np.zeros(6)), "labels"),
        (dict(features=np.zeros((4, 3)), labels=np.zeros(4), where=np.ones(3, bool)), "where"),
        (dict(features=np.zeros((4, 3)), labels=np.zeros(4), label_distance="l3"), "label_distance"),
        (dict(features=np.zeros((4, 3)), labels=np.zeros(4), feature_similarity="dot"), "feature_similarity"),
        (dict(features=np.zeros((4, 3)), labels=np.zeros(4), temperature=0.0), "temperature"),
    ],
)
def test_bad_input_raises_clear_error(kwargs: dict, message: str) -> None:
    kwargs = dict(kwargs)  # the parameter dict is shared between runs: do not pop from it
    with pytest.raises(ValueError, match=message):
        rnc_loss(kwargs.pop("features"), kwargs.pop("labels"), **kwargs)


def test_sup_rnc_bad_prediction_shape() -> None:
    with pytest.raises(ValueError, match="predictions"):
        sup_rnc_loss(np.zeros((4, 3)), np.zeros(5), np.zeros(4))


# --------------------------------------------------------------------------- benchmark smoke
def test_benchmark_main_runs_at_a_tiny_size(tmp_path: pathlib.Path) -> None:
    sys.path.insert(0, str(REPO))
    try:
        from benchmarks import rnc_loss as bench
    finally:
        sys.path.remove(str(REPO))
    out = tmp_path / "rnc.json"
    results = bench.main(["--sizes", "16", "--dim", "8", "--repeats", "1", "--no-torch", "--json", str(out)])
    assert out.exists()
    impls = {row["impl"] for row in results["rows"]}
    assert {"vocal_jax", "jax_loop"} <= impls
    assert all(row["fwd_bwd_s"] > 0 for row in results["rows"])
