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

Expected on a 2-core CPU, in 23–28 minutes from an empty cache (train 20–25, eval 3): t_rel
7.1 % and r_rel 3.6 deg/100 m over the six test drives in the run measured on a Zen 5 EPYC,
in-family 7.7 % and out-of-family 6.4 % (8.5 % / 4.0, 9.8 and 7.0 on a Zen 3, whose rounding
trains another model; the classical baseline with the true scale: 8.1 % / 4.8); on the real
residential clip of ``../shared/data/kitti-real`` a forward-speed error of 4–5 % (path ratio
1.02–1.03), on the real on-ramp 25–27 %, read slow (its ``kitti`` drives take no ramps, so the
on-ramp's sharp turns are beyond anything it trained on). Each measured run, with its times,
machine and commit, is in benchmarks/RESULTS.md ("Synthetic worlds", "Real clips").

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
        # The window it was measured with: the centre 224 crop at full resolution (the default's
        # ``narrow`` variant; the default itself now cuts a 352 window at half resolution).
        crop=synthetic.NARROW_CROP,
        flow_scale=1,
        train_sequences=("00", "01", "02", "03", "04", "05"),
        val_sequences=("06",),
        test_sequences=("07", "08", "09", "10", "11", "12"),
    )
    c.data.synthetic.update(name="synthetic-worlds-v1", frames=800, worlds=TRAIN + HELD_OUT, drives="kitti")
    c.train.update(steps=3000, warmup_steps=100, checkpoint_every=500, eval_every=250, val_pairs=768, pca_fit_pairs=1024)
    return c
