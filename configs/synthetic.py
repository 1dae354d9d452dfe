"""The built-in default: VOCAL on rendered KITTI-layout sequences of five world families, on a CPU.

On first use it renders the nine drives below into the user cache folder
(``~/.cache/vocal-jax/<data.synthetic.name>/``, one process per drive), computes their Farneback
flow (docs/conventions.md §3, centre crop then resize to ``model.input_size``) and trains six
narrow ResNet-18 heads. It trains on three world families (street, downtown, suburb:
docs/conventions.md §10) and tests on two of them (05 street, 06 suburb) and on two families
it never saw (07 parking, 08 countryside); the report's "Drift by world family" compares them.
Everything downstream (labels, loss, checkpoints, evaluation) is the code path that real KITTI
takes.

Run::

    vocal-jax train --out runs/synthetic          # this config is the default
    vocal-jax eval runs/synthetic

Expected on our 2-core CPU: rendering + flow about 7 minutes on first use, training under 10
minutes; on the validation drive the mean |error| of z and of pitch is at most a fifth of that
of predicting the training mean (``runs/synthetic/metrics.jsonl``), and the out-of-family t_rel
is within 1.5× of the in-family t_rel. Seen (2026-12-15, benchmarks/RESULTS.md "Synthetic
worlds"): ``vocal-jax train`` 667 s in all (render + flow 390 s, 800 steps 274 s); validation
|error| ÷ the mean's at step 800: z 0.13, pitch 0.05; ``vocal-jax eval`` 81 s: t_rel / r_rel
in-family 26.8 % / 25.1 deg/100 m, out-of-family 10.3 % / 8.7 (0.39×), all four 18.2 % / 16.6,
against 45.0 / 36.9 for constant mean motion (classical VO with the ground-truth scale: 1.8 /
1.3); feature–DoF Spearman 0.95–0.98 for z, 0.83–0.99 for pitch. Most of the drift is made in
the sharpest intersection turns (over 0.03 rad/frame), which the four 40-second training drives
hardly hold: ``configs/synthetic_worlds.py`` trains on more.

``--config synthetic:runlocal``: a seconds-long smoke variant (tiny data and network).
"""

import ml_collections

from vocal_jax.config import base_config


# docs/conventions.md §10: train on three families, test on two of them and on two never seen.
WORLDS = ("00=street", "01=downtown", "02=suburb", "03=downtown", "04=street", "05=street", "06=suburb", "07=parking", "08=countryside")


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = base_config()
    c.data.update(
        train_sequences=("00", "01", "02", "03"),
        # 05, 06: families seen in training (street, suburb); 07, 08: families never seen.
        test_sequences=("05", "06", "07", "08"),
        # Its own held-out sequence, so checkpoint selection never sees the test drives.
        val_sequences=("04",),
        flow_mode="crop_resize",  # the centre 224 crop (docs/conventions.md §3), then resized to 64
        prepare_workers=2,
        loader_workers=0,
        # Half the pairs mirrored (docs/conventions.md §9): oncoming traffic drives only on the
        # left, the mirror shows it on both sides; seen: t_rel on the test drives 19.3 % with it,
        # 24.9 % without (the same run otherwise).
        mirror=0.5,
    )
    c.data.synthetic.update(enabled=True, name="synthetic-v2", frames=400, size="1241x376", seed=0, worlds=WORLDS)
    # Width 8 (64-d features): on a 2-core CPU a step of six width-16 heads costs ~2×, and the
    # narrow heads already meet the learning target (z, pitch |error| < 0.5 × the mean's).
    c.model.update(width=8, input_size=64, decoder=(64, 32))
    c.train.update(
        steps=800, batch_size=32, learning_rate=2e-3, warmup_steps=50, checkpoint_every=200,
        log_every=20, eval_every=100, keep_checkpoints=2, val_pairs=512, pca_fit_pairs=512,
    )
    if arg == "runlocal":
        c.data.synthetic.update(name="synthetic-runlocal", frames=40, size="621x188")
        c.data.synthetic.worlds = ("00=street", "01=suburb", "02=parking")
        c.data.update(train_sequences=("00", "01"), test_sequences=("02",), val_sequences=("02",), crop=112, prepare_workers=1)
        c.model.update(width=8, input_size=32, decoder=(16, 8))
        c.train.update(steps=6, batch_size=8, warmup_steps=1, checkpoint_every=3, log_every=1, eval_every=3, val_pairs=32, pca_fit_pairs=32)
        c.eval.batch_size = 8
    elif arg:
        raise ValueError(f"unknown variant {arg!r} (known: runlocal)")
    return c
