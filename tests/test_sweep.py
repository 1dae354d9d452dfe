"""vocal_jax.sweep: the points of each study and the sweep table (the sweep end to end, with a
trained run: tests/test_evaluate.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vocal_jax import DOF_NAMES
from vocal_jax.sweep import sweep_points, write_sweep


def test_sweep_points_of_the_data_scale_study_are_sorted_nested_fractions():
    """Each fraction is one run, `fraction_<f>`, that overrides data.train_fraction only; the
    runs come out in increasing order, and a repeated value is one run (not two in one folder)."""
    points = sweep_points(["00", "01"], fractions=[1.0, 0.25, 0.5, 0.25])
    assert points == [
        (0.25, "fraction_0.25", ("data.train_fraction=0.25",)),
        (0.5, "fraction_0.5", ("data.train_fraction=0.5",)),
        (1.0, "fraction_1", ("data.train_fraction=1.0",)),
    ]


def test_sweep_points_of_the_variety_study_take_the_first_k_drives_at_the_pairs_of_the_smallest_k():
    """Run k trains on the first k training sequences, thinned to (smallest k)/k of their pairs,
    so that every run sees about as many pairs as the smallest and only the variety grows."""
    names = ["03", "00", "07", "01", "05", "02"]
    points = sweep_points(names, variety=[6, 2, 3, 2])
    assert points == [
        (2, "variety_2", ("data.train_sequences=03,00", "data.train_fraction=1.0")),
        (3, "variety_3", ("data.train_sequences=03,00,07", f"data.train_fraction={2 / 3}")),
        (6, "variety_6", ("data.train_sequences=03,00,07,01,05,02", f"data.train_fraction={2 / 6}")),
    ]
    # Applied to a config, the overrides are what the run trains on.
    from vocal_jax import config as config_lib

    for k, _, extra in points:
        cfg = config_lib.load_config("synthetic:runlocal")
        config_lib.apply_overrides(cfg, [f"data.train_sequences={','.join(names)}", *extra])
        assert list(cfg.data.train_sequences) == names[:k] and cfg.data.train_fraction == pytest.approx(2 / k, rel=1e-12)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({}, "give one of --fractions (the data-scale study), --variety (the variety study) or --seeds (the seed study); got none"),
        ({"fractions": [0.5], "variety": [1]}, "got 2: --fractions and --variety"),
        ({"seeds": [-1, 0]}, "--seeds must be whole numbers ≥ 0; got [-1, 0]"),
        ({"variety": [0, 1]}, "--variety counts must be between 1 and the config's 2 training sequences; got [0, 1]"),
        ({"variety": [3]}, "between 1 and the config's 2 training sequences; got [3]"),
    ],
)
def test_sweep_points_refuse_no_axis_two_axes_and_counts_beyond_the_training_sequences(kwargs, message):
    with pytest.raises(ValueError) as info:
        sweep_points(["00", "01"], **kwargs)
    assert message in str(info.value)


def _sweep_result(rs: dict[str, float], t_rel: float, out_of_family: float | None = None) -> dict:
    """An eval result as write_sweep reads it: two test sequences whose r_s of each DoF are
    ``rs[dof]`` ± 0.1, the overall drift, and optionally the out-of-family drift."""
    ranking = {name: {d: {"spearman": rs[d] + sign * 0.1, "kendall": 0.0} for d in rs} for name, sign in (("03", 1), ("04", -1))}
    res = {"ranking": ranking, "kitti": {"all": {"t_rel": t_rel, "r_rel": t_rel / 2, "segments": 10}}}
    if out_of_family is not None:
        res["by_world"] = {"out_of_family": {"vocal": {"t_rel": out_of_family}}}
    return res


def test_write_sweep_tabulates_the_mean_r_s_and_the_drift_of_each_run(tmp_path: Path) -> None:
    """The data-scale study's table (paper Fig. 6): one row per fraction, r_s the mean over the
    test sequences, and the drift; the variety study's adds its out-of-family column."""
    from vocal_jax import DOF_NAMES

    rs = {d: 0.1 * (k + 2) for k, d in enumerate(DOF_NAMES)}
    rows = [(0.5, _sweep_result(rs, 12.0)), (1.0, _sweep_result({d: v + 0.05 for d, v in rs.items()}, 8.0))]
    assert write_sweep(tmp_path / "a", rows) == tmp_path / "a" / "sweep.md"
    table = json.loads((tmp_path / "a" / "sweep.json").read_text())
    assert [r["fraction"] for r in table] == [0.5, 1.0] and [r["t_rel"] for r in table] == [12.0, 8.0]
    assert table[1]["spearman"] == pytest.approx({d: v + 0.05 for d, v in rs.items()}, abs=1e-12)
    assert table[0]["r_rel"] == 6.0 and "out_of_family_t_rel" not in table[0]
    text = (tmp_path / "a" / "sweep.md").read_text()
    assert text.startswith("# Data-scale study (paper Fig. 6)")
    assert "| fraction | r_s x |" in text and "| 0.5 | 0.200 |" in text and "| 1 | 0.250 |" in text and "out-of-family" not in text
    assert (tmp_path / "a" / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    write_sweep(tmp_path / "b", [(1, _sweep_result(rs, 9.0, 11.0)), (3, _sweep_result(rs, 7.0, 6.5))], axis="variety")
    table = json.loads((tmp_path / "b" / "sweep.json").read_text())
    assert [(r["variety"], r["out_of_family_t_rel"]) for r in table] == [(1, 11.0), (3, 6.5)]
    text = (tmp_path / "b" / "sweep.md").read_text()
    assert text.startswith("# Variety study") and "| variety |" in text and "out-of-family t_rel % |" in text


def test_sweep_points_of_the_seed_study_change_the_seed_only():
    """Run s is `seed_<s>` and overrides `seed` alone, so every run trains the same data and config."""
    assert sweep_points(["00", "01"], seeds=[2, 0, 2]) == [(0, "seed_0", ("seed=0",)), (2, "seed_2", ("seed=2",))]
    from vocal_jax import config as config_lib

    cfg = config_lib.load_config("synthetic:runlocal")
    before = cfg.to_dict()
    config_lib.apply_overrides(cfg, ["seed=2"])
    after = cfg.to_dict()
    assert after.pop("seed") == 2 and before.pop("seed") == 0 and after == before


def _clip(error: float, ratio: float) -> dict:
    return {"forward_error_pct": error, "speed_ratio": ratio, "path_ratio": ratio + 0.01, "heading_deg": 0.1, "pairs": 50}


def test_a_seed_study_with_clips_tabulates_their_per_pair_errors_and_the_spread_over_seeds(tmp_path: Path) -> None:
    """The clips' forward-speed error and speed ratio join each seed's row (the path ratio and
    heading too, in the JSON), and the seed study ends with each figure's mean and range."""
    rs = {d: 0.5 for d in DOF_NAMES}
    rows = [(0, _sweep_result(rs, 20.0)), (1, _sweep_result(rs, 24.0)), (2, _sweep_result(rs, 22.0))]
    clips = [{"01": _clip(e1, r1), "06": _clip(e6, r6), "all": _clip(0.0, 1.0)} for e1, r1, e6, r6 in
             ((25.8, 0.753, 7.2, 0.985), (19.8, 0.886, 13.9, 1.139), (24.3, 0.786, 7.0, 0.952))]
    write_sweep(tmp_path, rows, axis="seed", clips=clips)
    table = json.loads((tmp_path / "sweep.json").read_text())
    assert [r["seed"] for r in table] == [0, 1, 2] and set(table[0]["clips"]) == {"01", "06"}
    assert table[1]["clips"]["06"] == {"forward_error_pct": 13.9, "speed_ratio": 1.139, "path_ratio": 1.149, "heading_deg": 0.1}
    text = (tmp_path / "sweep.md").read_text()
    assert text.startswith("# Seed study") and "| seed |" in text and "| 01 forward-speed error % | 01 speed ratio |" in text
    assert "| 20.00 | 10.00 | 25.80 | 0.753 | 7.20 | 0.985 |" in text
    assert "Over the 3 seeds, mean (range): t_rel % 22.00 (range 20.00–24.00)" in text
    assert "01 speed ratio 0.808 (range 0.753–0.886)" in text and "06 forward-speed error % 9.37 (range 7.00–13.90)" in text
    assert (tmp_path / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
