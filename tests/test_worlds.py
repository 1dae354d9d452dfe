"""Tests of vocal_jax.synth.worlds and of what each family changes in the worlds it builds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vocal_jax.synth import scene, dataset
from vocal_jax.synth.paths import car_path
from vocal_jax.synth.worlds import FAMILIES, family, parse_worlds


def test_parse_worlds_and_its_messages() -> None:
    assert parse_worlds(("01=suburb", "02=parking"), ("00", "01", "02")) == {"00": "street", "01": "suburb", "02": "parking"}
    with pytest.raises(ValueError, match="SEQUENCE=FAMILY"):
        parse_worlds(("suburb",), ())
    with pytest.raises(ValueError, match="unknown world family 'mars'"):
        parse_worlds(("00=mars",), ())
    with pytest.raises(ValueError, match="two world families"):
        parse_worlds(("00=street", "00=suburb"), ())


def test_families_differ_in_what_they_build() -> None:
    poses = car_path(150, seed=2)
    worlds = {name: scene.build_world(poses, seed=7, family=fam) for name, fam in FAMILIES.items()}
    for name, w in worlds.items():
        has_foliage = bool((w.material == scene.FOLIAGE).any())
        assert has_foliage == FAMILIES[name].uses_foliage, name
        used = FAMILIES[name].optional_materials
        assert len(w.materials) == scene.FOLIAGE + max((i + 1 for i, u in enumerate(used) if u), default=0), name
        for index, u in zip((scene.FOLIAGE, scene.PAVEMENT, scene.RAIL), used):
            assert bool((w.material == index).any()) == u, (name, index)

    def facade_height(w) -> float:
        facades = w.vertices[w.material == scene.FACADE]
        return float(np.median(facades[..., 1].max(axis=1) - facades[..., 1].min(axis=1)))

    # Downtown's towers are taller than the suburb's houses; parking rows hold more boxes.
    assert facade_height(worlds["downtown"]) > 2 * facade_height(worlds["suburb"])
    boxes = {n: int((w.material == scene.OBJECT).sum()) for n, w in worlds.items()}
    assert boxes["parking"] > 1.5 * boxes["street"]


def test_sun_shading_follows_lamberts_law() -> None:
    """Under a sun, every polygon's gain is its unlit gain times SUN_PEAK · (ambient + (1 −
    ambient) · max(0, n·s)): one factor for all flat ground, facades facing the sun up to
    SUN_PEAK and facades facing away down to SUN_PEAK · ambient."""
    poses = car_path(150, seed=2)
    fam = family("suburb")
    lit, plain = scene.build_world(poses, seed=3, family=fam), scene.build_world(poses, seed=3, family=dataclasses.replace(fam, sun=None))
    np.testing.assert_array_equal(lit.vertices, plain.vertices)
    factor = lit.gain[:, 0] / plain.gain[:, 0]
    lo, hi = scene.SUN_PEAK * fam.ambient, scene.SUN_PEAK
    assert factor.min() >= lo - 1e-6 and factor.max() <= hi + 1e-6
    ground = lit.material == scene.GROUND
    flat = ground & (np.abs(lit.plane[:, 1]) > 0.9999)
    assert np.ptp(factor[flat]) < 0.01 and factor[flat].min() > lo + 0.05  # a sun above the horizon lights the road
    facades = lit.material == scene.FACADE
    assert np.ptp(factor[facades]) > 0.3  # some face the sun, some face away


def test_each_family_renders_and_writes_its_name(tmp_path) -> None:
    dataset.synthesize(tmp_path, list(FAMILIES)[:3], frames=2, seed=0, size=(160, 48), progress=False,
                         worlds={n: n for n in list(FAMILIES)[:3]})
    for name in list(FAMILIES)[:3]:
        assert dataset.read_world(tmp_path, name)["family"] == name
    with pytest.raises(ValueError, match="unknown world family"):
        dataset.synthesize(tmp_path / "x", ["00"], frames=2, seed=0, worlds="mars", progress=False)
