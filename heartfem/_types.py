"""Shape-annotated array aliases used in public signatures (jaxtyping)."""

from jaxtyping import Array, Float, Int

Points = Float[Array, "N 3"]
"""World or rest positions of N nodes, (N, 3)."""
Velocities = Float[Array, "N 3"]
Forces = Float[Array, "N 3"]
Tets = Int[Array, "E 4"]
Scalar = Float[Array, ""]

__all__ = ["Array", "Float", "Int", "Points", "Velocities", "Forces", "Tets", "Scalar"]
