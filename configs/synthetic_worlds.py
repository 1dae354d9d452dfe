"""Generalisation across worlds: train on three world families, test on them and on two never seen.

The synthetic default (``configs/synthetic.py``) already holds out two families; this is its
larger sibling: twice the frames per drive, two drives per training family, three in-family and
three out-of-family test drives, and 3,000 steps; the default's flow window (the centre 352
crop at half resolution) and drives (with their ramps: sharp curves at speed). Families
(docs/conventions.md §10): street, downtown and suburb in training; parking and countryside
only in the test.

Run::

    vocal-jax train --config synthetic_worlds --out runs/worlds
    vocal-jax eval runs/worlds            # report.md: "Drift by world family"

    # the variety study: 1, 2, 3 or 6 distinct training worlds at the pairs of one drive
    vocal-jax sweep --config synthetic_worlds --variety 1 2 3 6 --out runs/variety_sweep

Expected on a 2-core CPU (a Zen 5 AMD EPYC, seed 0): about 18 minutes from an empty cache for
the training command (rendering, flow, 3,000 steps; 9.9 of them the flow and the steps), 3.5 for
the eval; t_rel 5.08 % and r_rel 2.63 deg/100 m over the six test drives, in-family 5.13 % and
out-of-family 5.03 % (the classical baseline with the true scale: 9.30 % and 6.62 %); on the
real clips of ``../shared/data/kitti-real`` a forward-speed error of 3.8 % on the highway on-ramp
(path ratio 0.988, heading 0.119°) and 5.2 % on the residential street (path ratio 1.037,
heading 0.031°), both read a little fast, and 9 % slow seen from their mount (benchmarks/RESULTS.md,
"Real clips": "The larger sibling with the default's window and drives"). Until 2026-12-25 it cut
the paper's 224 window at full resolution and drove at KITTI's training speeds without ramps
(``data.synthetic.drives = "kitti"``); it then read the on-ramp 25–27 % slow. Each measured run, with its times, machine and commit, is in
benchmarks/RESULTS.md ("Synthetic worlds", "Real clips").

``--config synthetic_worlds:runlocal``: a seconds-long smoke variant.
"""

import ml_collections

from vocal_jax.configs import synthetic

TRAIN = ("00=street", "01=downtown", "02=suburb", "03=street", "04=downtown", "05=suburb")
HELD_OUT = ("06=downtown", "07=street", "08=downtown", "09=suburb", "10=parking", "11=countryside", "12=parking")


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = synthetic.get_config(arg)
    if arg == "runlocal":
        return c
    c.data.update(
        train_sequences=("00", "01", "02", "03", "04", "05"),
        val_sequences=("06",),
        test_sequences=("07", "08", "09", "10", "11", "12"),
    )
    c.data.synthetic.update(name="synthetic-worlds-v2", frames=800, worlds=TRAIN + HELD_OUT)
    c.train.update(steps=3000, warmup_steps=100, checkpoint_every=500, eval_every=250, val_pairs=768, pca_fit_pairs=1024)
    return c
