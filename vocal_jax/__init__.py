"""vocal-jax: VOCAL (Visual Odometry via ContrAstive Learning) in JAX/Flax.

Modules, one concept each:

- ``vocal_jax.geometry``: the 6-DoF label convention (SPEC §2), SE(3) helpers.
- ``vocal_jax.data``: KITTI-layout I/O, the synthetic renderer, the flow cache, the grain pipeline.
- ``vocal_jax.flow``: Farneback flow, crop/resize, the on-device augmentation.
- ``vocal_jax.rnc_loss``: the Rank-N-Contrast and SupRNC losses.
- ``vocal_jax.models``: the stacked six-head ResNet-18 + MLP model.
- ``vocal_jax.train``: the data-parallel training step and loop.
- ``vocal_jax.metrics`` / ``vocal_jax.evaluate`` / ``vocal_jax.plots``: KITTI drift, rankings, figures.
- ``vocal_jax.cli``: the ``vocal-jax`` command.
"""

__version__ = "0.1.0"

DOF_NAMES: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw")
