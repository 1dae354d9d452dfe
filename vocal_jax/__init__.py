"""vocal-jax: VOCAL (Visual Odometry via ContrAstive Learning) in JAX/Flax.

Modules, one concept each (the map, with what each may import: docs/architecture.md;
the conventions they implement: docs/conventions.md):

- ``vocal_jax.paper``: the paper's values (τ, λ, σ, the 224 window, width, split), once.
- ``vocal_jax.geometry``: the 6-DoF label convention, SE(3) helpers.
- ``vocal_jax.flow``: Farneback flow, the crop/resize window, the on-device noise view.
- ``vocal_jax.data``: ``kitti`` (KITTI-layout I/O and validation, ``NN@K`` frame skips),
  ``paths`` (drives, random or KITTI-like), ``road`` (the levelled path and its stations),
  ``worlds`` (world families), ``scene`` and ``render`` (a family's world and its rasteriser),
  ``traffic`` (cars that move on their own), ``camera`` (exposure, vignetting, noise, shutter,
  lens), ``synthetic`` (``vocal-jax synth``), ``cache`` (the flow cache), ``pipeline`` (the grain
  input pipeline, label statistics, the mirror augmentation), ``frames`` (footage: KITTI
  sequences, image folders, videos, and their streamed flow).
- ``vocal_jax.rnc_loss``: the Rank-N-Contrast and SupRNC losses.
- ``vocal_jax.lowering``: backend kernels (the CPU lowering, head strategy, XLA options).
- ``vocal_jax.models``: the stacked six-head ResNet-18 + MLP model.
- ``vocal_jax.state``: the train state, the optimizer, the model a config describes.
- ``vocal_jax.parallel``: the device mesh, global batches, multi-host.
- ``vocal_jax.train``: the pure, jit-compiled, data-parallel training step.
- ``vocal_jax.loop``: the training run (``train_and_evaluate``).
- ``vocal_jax.inference``: prediction on all devices.
- ``vocal_jax.workdir``: the run folder: config, checkpoints, metric log.
- ``vocal_jax.metrics``: KITTI drift, ATE/RPE, feature rankings.
- ``vocal_jax.baselines``: classical VO and constant motion.
- ``vocal_jax.predict``: the one prediction path and ``vocal-jax predict`` (KITTI/TUM/CSV).
- ``vocal_jax.evaluate``: ``vocal-jax eval``: predict, score, report.
- ``vocal_jax.report`` / ``vocal_jax.plots``: metrics.json and report.md; the figures.
- ``vocal_jax.progress``: progress bars for terminals and logs.
- ``vocal_jax.config``: configs as code, overrides, validation.
- ``vocal_jax.cli``: the ``vocal-jax`` command.
"""

__version__ = "0.1.0"

DOF_NAMES: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw")
