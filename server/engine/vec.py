"""The one 3-vector type of the code base: a plain tuple of floats (metres, m/s, N).

Hot loops use plain tuples and lists, not numpy, so every module spells a 3-vector the
same way: ``Vec3`` for annotations and ``ZERO3`` for the origin.
"""

from __future__ import annotations

__all__ = ["Vec3", "ZERO3", "vec3"]

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)


def vec3(v: "tuple[float, ...] | list[float]") -> Vec3:
    """``v``'s first three components as a :data:`Vec3` of Python floats."""
    return (float(v[0]), float(v[1]), float(v[2]))
