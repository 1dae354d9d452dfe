"""vocal-jax: VOCAL (Visual Odometry via ContrAstive Learning) in JAX/Flax.

The map of the package (each module, what it owns and what it imports) is
docs/architecture.md, kept true by tests/test_architecture.py; the conventions the modules
implement are docs/conventions.md.
"""

__version__ = "0.1.0"

DOF_NAMES: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw")
