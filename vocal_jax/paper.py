"""The paper's values, defined once (docs/conventions.md).

Every default that comes from the VOCAL paper lives here, free of JAX so that any module (the
flow workers, the config, the CLI) can read it cheaply: the loss (§5), the flow window and
its noise view (§3), the network's width and depth (§4) and the KITTI split (§1). The library's
defaults (:func:`vocal_jax.rnc_loss.rnc_loss`, :class:`vocal_jax.flow.FlowWindow`, …) and
the config's (:func:`vocal_jax.config.base_config`) are read from these names.
"""

from __future__ import annotations

TEMPERATURE = 2.0
"""τ of the Rank-N-Contrast term."""

L1_WEIGHT = 2.0
"""λ, the weight of the L1 regression term of SupRNC."""

AUGMENT_SIGMA = 0.05
"""σ of the Gaussian noise that makes the second contrastive view, in network units."""

CROP_SIZE = 224
"""Side of the centre window of the flow, and of the network input, in pixels."""

WIDTH = 64
"""Channels of ResNet-18's first stage (features: 8 · WIDTH = 512)."""

STAGE_SIZES = (2, 2, 2, 2)
"""Basic blocks per stage of the encoder: ResNet-18."""

DECODER = (256, 128)
"""Hidden layers of the MLP decoder (512 → 256 → 128 → 1)."""

TRAIN_SEQUENCES = ("00", "02", "08", "09")
"""KITTI training sequences (after DeepVO)."""

TEST_SEQUENCES = ("03", "04", "05", "06", "07", "10")
"""KITTI test sequences."""
