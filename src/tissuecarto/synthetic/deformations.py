"""Known deformations of a synthetic movie's rest configuration.

Each is ``x = phi(X, s)`` with ``s`` in [0, 1] the normalized time and ``X`` in rest
coordinates (µm); at ``s = 0`` every deformation is the identity. :data:`PRESETS` names the
movies' deformation sequences.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PRESETS",
    "Bend",
    "Constriction",
    "Deformation",
    "Growth",
    "Rigid",
    "preset",
]


class Deformation:
    """A known deformation of the rest configuration; ``s`` in [0, 1] is the normalized time.

    At ``s = 0`` every deformation is the identity. Subclasses implement ``__call__``.
    """

    def __call__(self, points: np.ndarray, s: float) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError


def _rotation_matrix(axis: Sequence[float], angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


@dataclass(frozen=True)
class Rigid(Deformation):
    """Rotation by ``angle`` degrees about ``axis`` through the origin, then a translation
    (µm); both grow linearly with time and are reached at ``s = 1``."""

    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    angle: float = 30.0
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __call__(self, points, s):
        r = _rotation_matrix(self.axis, math.radians(self.angle) * s)
        return points @ r.T + s * np.asarray(self.translation, dtype=np.float64)


@dataclass(frozen=True)
class Growth(Deformation):
    """Anisotropic growth about the origin: coordinate ``i`` scaled by ``1 + (factor_i - 1) s``."""

    factors: tuple[float, float, float] = (1.2, 1.05, 1.05)

    def __call__(self, points, s):
        return points * (1.0 + (np.asarray(self.factors, dtype=np.float64) - 1.0) * s)


@dataclass(frozen=True)
class Constriction(Deformation):
    """A ring constriction around the x axis at ``x = position`` (µm) of Gaussian ``width``
    (µm): radial distance from the axis multiplied by ``1 - depth s exp(-(x-p)^2 / 2w^2)``."""

    position: float = 0.0
    width: float = 8.0
    depth: float = 0.3

    def __call__(self, points, s):
        x = points[:, 0]
        f = 1.0 - self.depth * s * np.exp(-0.5 * ((x - self.position) / self.width) ** 2)
        out = points.copy()
        out[:, 1:] *= f[:, None]
        return out


@dataclass(frozen=True)
class Bend(Deformation):
    """Bend the x axis into a circular arc in the x-z plane, of curvature ``curvature * s``
    (1/µm); lengths along the axis are preserved, the origin stays fixed."""

    curvature: float = 1.0 / 60.0

    def __call__(self, points, s):
        k = self.curvature * s
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        th = k * x
        # sin(th)/k and (1-cos th)/k written so that k -> 0 is exact
        sk = x * np.sinc(th / np.pi)
        ck = x * np.sin(th / 2) * np.sinc(th / (2 * np.pi))
        return np.column_stack([sk - z * np.sin(th), y, ck + z * np.cos(th)])


PRESETS: dict[str, tuple[Deformation, ...]] = {
    "static": (),
    "rigid": (Rigid(axis=(0.3, 0.2, 1.0), angle=35.0, translation=(8.0, -5.0, 3.0)),),
    # moderate: what frame-to-frame shrink-wrapping handles
    "moderate": (Growth((1.12, 1.06, 1.06)), Constriction(0.0, 9.0, 0.18),
                 Rigid(axis=(0.0, 0.0, 1.0), angle=6.0, translation=(3.0, 2.0, 0.0))),
    # large: beyond frame-to-frame fitting (a large turn, growth, a deep constriction)
    "large": (Growth((1.3, 1.3, 1.3)), Constriction(-10.0, 8.0, 0.4),
              Rigid(axis=(0.2, 1.0, 0.3), angle=120.0, translation=(15.0, -10.0, 8.0))),
    # large with bending: the material slides along the surface relative to any similarity
    "large_bend": (Growth((1.3, 1.3, 1.3)), Bend(1.0 / 90.0),
                   Rigid(axis=(0.2, 1.0, 0.3), angle=120.0, translation=(15.0, -10.0, 8.0))),
    # large and far from conformal: anisotropic growth and a deep constriction
    "large_anisotropic": (Growth((1.3, 1.1, 1.1)), Constriction(-10.0, 8.0, 0.5),
                          Bend(1.0 / 70.0),
                          Rigid(axis=(0.2, 1.0, 0.3), angle=50.0, translation=(6.0, -4.0, 5.0))),
}


def preset(name: str) -> tuple[Deformation, ...]:
    """The deformation sequence of a named preset (see :data:`PRESETS`)."""
    if name not in PRESETS:
        raise ValueError(f"unknown deformation preset {name!r}; choose from {sorted(PRESETS)}")
    return PRESETS[name]


def _compose(deformations: Sequence[Deformation], points: np.ndarray, s: float) -> np.ndarray:
    out = np.asarray(points, dtype=np.float64)
    for d in deformations:
        out = d(out, s)
    return out
