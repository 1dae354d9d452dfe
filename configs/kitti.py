"""VOCAL on KITTI odometry, the paper's setting (WACV 2026, Sec. 4; docs/conventions.md §1–§5).

Train on 00, 02, 08, 09; test on 03–07 and 10; Farneback flow, centre crop 224×224; six
ResNet-18 (width 64) + MLP (512 → 256 → 128 → 1) heads; SupRNC with τ = 2, λ = 2; noise σ 0.05.
These are the values of :func:`vocal_jax.config.base_config`, which this config keeps.

Run (after ``bin/prepare_kitti.sh``; one GPU or many, all local devices are used)::

    vocal-jax train --config kitti --set data.root=/data/kitti --out runs/kitti
    vocal-jax eval runs/kitti

Expected: the paper reports t_rel / r_rel of 4.60/1.99 (03), 5.18/1.51 (04), 5.45/2.51 (05),
5.11/6.06 (06), 12.13/4.79 (07), 7.72/7.61 (10), and Spearman r_s of z 0.45–0.92, pitch
0.38–0.99 (the paper's Tables 1 and 2). The paper gives neither batch size, schedule nor epochs: the values of
the base config are this project's choice, not yet reproduced on real KITTI here. The paper
has no validation split either: the "best" checkpoint is chosen on sequence 05, a test
sequence, and the report says so; point ``data.val_sequences`` at held-out data if you have it.

``--config kitti:runlocal`` is a tiny variant (20 steps, a narrow network on 64×64 input) that
checks the whole path on a real KITTI root in minutes on a CPU.
"""

import ml_collections

from vocal_jax.config import base_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = base_config()
    if arg == "runlocal":
        c.data.update(flow_mode="crop_resize", crop=224, loader_workers=0)
        c.model.update(width=16, input_size=64, decoder=(64, 32))
        c.train.update(steps=20, batch_size=8, warmup_steps=2, checkpoint_every=10, log_every=5, eval_every=10, val_pairs=64, pca_fit_pairs=64)
        c.eval.batch_size = 8
    elif arg:
        raise ValueError(f"unknown variant {arg!r} (known: runlocal)")
    return c
