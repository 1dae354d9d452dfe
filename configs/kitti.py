"""VOCAL on KITTI odometry, the paper's setting (WACV 2026, Sec. 4; SPEC §1–§5).

Train on 00, 02, 08, 09; test on 03–07 and 10; Farneback flow, centre crop 224×224; six
ResNet-18 (width 64) + MLP (512 → 256 → 128 → 1) heads; SupRNC with τ = 2, λ = 2; noise σ 0.05.

Run (after ``bin/prepare_kitti.sh``; one GPU or many, all local devices are used)::

    vocal-jax train --config kitti --set data.root=/data/kitti --out runs/kitti
    vocal-jax eval runs/kitti

Expected: the paper reports t_rel / r_rel of 4.60/1.99 (03), 5.18/1.51 (04), 5.45/2.51 (05),
5.11/6.06 (06), 12.13/4.79 (07), 7.72/7.61 (10), and Spearman r_s of z 0.45–0.92, pitch
0.38–0.99 (SPEC §7). The paper gives neither batch size, schedule nor epochs: the values
below are this project's choice, not yet reproduced on real KITTI here.

``--config kitti:runlocal`` is a tiny variant (few steps, small network) that checks the whole
path on a real KITTI root in minutes on a CPU.
"""

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.data = ml_collections.ConfigDict(
        dict(
            root="",
            cache="",
            train_sequences=("00", "02", "08", "09"),
            test_sequences=("03", "04", "05", "06", "07", "10"),
            # No validation split in the paper: checkpoint selection on a test sequence is
            # flagged in the report; point this at held-out data if you have it.
            val_sequences=("05",),
            train_fraction=1.0,
            flow_mode="crop",
            crop=224,
            prepare_workers=max(1, min(8, __import__("os").cpu_count() or 1)),
            loader_workers=4,
            synthetic=ml_collections.ConfigDict(dict(enabled=False, name="", frames=0, size="1241x376", seed=0)),
        )
    )
    c.model = ml_collections.ConfigDict(dict(width=64, input_size=224, decoder=(256, 128), dtype="float32", bn_momentum=0.9))
    c.loss = ml_collections.ConfigDict(dict(temperature=2.0, weight=2.0, augment_sigma=0.05))
    c.train = ml_collections.ConfigDict(
        dict(
            steps=30_000,
            batch_size=64,
            learning_rate=1e-3,
            warmup_steps=1_000,
            weight_decay=1e-4,
            grad_clip=1.0,
            checkpoint_every=1_000,
            log_every=50,
            eval_every=2_000,
            keep_checkpoints=3,
            val_pairs=1_024,
            pca_fit_pairs=2_048,
        )
    )
    c.eval = ml_collections.ConfigDict(dict(batch_size=64))
    if arg == "runlocal":
        c.model.width, c.model.input_size, c.data.flow_mode, c.data.crop = 16, 64, "crop_resize", 224
        c.model.decoder = (64, 32)
        c.train.update(steps=20, batch_size=8, warmup_steps=2, checkpoint_every=10, log_every=5, eval_every=10, val_pairs=64, pca_fit_pairs=64)
        c.eval.batch_size = 8
        c.data.loader_workers = 0
    elif arg:
        raise ValueError(f"unknown variant {arg!r} (known: runlocal)")
    return c
