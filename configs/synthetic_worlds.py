"""Generalisation across worlds: train on three world families, test on them and on two never seen.

The synthetic default (``configs/synthetic.py``) already holds out two families; this is its
larger sibling: twice the frames per drive, two drives per training family, drives whose
speeds follow KITTI's training sequences (``data.synthetic.drives = "kitti"``, never its test
sequences), three in-family and three out-of-family test drives, and 3,000 steps. Families
(docs/conventions.md §10): street, downtown and suburb in training; parking and countryside
only in the test.

Run::

    vocal-jax train --config synthetic_worlds --out runs/worlds
    vocal-jax eval runs/worlds            # report.md: "Drift by world family"

    # the variety study: 1, 2, 3 or 6 distinct training worlds at the pairs of one drive
    vocal-jax sweep --config synthetic_worlds --variety 1 2 3 6 --out runs/variety_sweep

Expected on a 2-core CPU, in about 30 minutes from an empty cache (train 26, eval 4): t_rel
16–18 % and r_rel 7–8.5 deg/100 m over the six test drives in the two runs measured (the
classical baseline with the true scale: 8 % / 5), in-family and out-of-family alike; on the real
residential clip of ``../shared/data/kitti-real`` a forward-speed error of 3–5 %, on the real
on-ramp about 50 % (its ``kitti`` drives take no ramps). Renderer 6's untrackable asphalt costs
drift here: at renderer 3 the same config reached 5.0 %. Each measured run, with its times, machine and commit, is in benchmarks/RESULTS.md
("Synthetic worlds", "Real clips").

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
    c.data.synthetic.update(name="synthetic-worlds-v1", frames=800, worlds=TRAIN + HELD_OUT, drives="kitti")
    c.train.update(steps=3000, warmup_steps=100, checkpoint_every=500, eval_every=250, val_pairs=768, pca_fit_pairs=1024)
    return c
