"""Scene geometry the ray caster understands: three primitive kinds, as flat numpy arrays.

Everything in a town is one of

* a *prism*: a rectangle of any yaw extruded from ``zmin`` to ``zmax`` (buildings, car bodies
  and cabins, the raised sidewalk slabs whose edges are the curbs);
* a *cylinder*: a vertical circle extruded the same way (poles, tree trunks);
* an *ellipsoid*: round in plan, its own vertical radius (tree crowns, bushes), porous: a ray
  passes through it with probability ``porosity``, as lasers do through foliage.

The ground is the plane z = 0. Arrays, not objects, because a sweep tests tens of thousands of
(ray column, primitive) pairs and numpy must see them all at once.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, fields
from typing import TypeVar

import numpy as np
import numpy.typing as npt

__all__ = ["Cylinders", "Ellipsoids", "Prisms", "Scene"]

F64 = npt.NDArray[np.float64]
P = TypeVar("P", bound="_Primitives")


def _empty(n: int = 0) -> F64:
    return np.zeros(n, dtype=np.float64)


@dataclass(frozen=True)
class _Primitives(ABC):
    """Common columns: plan centre, bounding radius in plan, vertical extent, reflectivity."""

    cx: F64
    cy: F64
    zmin: F64
    zmax: F64
    reflectivity: F64

    def __len__(self) -> int:
        return int(self.cx.shape[0])

    def take(self: P, index: npt.ArrayLike) -> P:
        """The primitives at ``index`` (an index array or a boolean mask), same kind."""
        idx = np.asarray(index)
        return type(self)(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @property
    @abstractmethod
    def radius(self) -> F64:
        """Radius of a vertical cylinder around the centre that holds the whole primitive."""

    @classmethod
    def concat(cls: type[P], parts: list[P]) -> P:
        if not parts:
            return cls(**{f.name: _empty() for f in fields(cls)})
        return cls(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        )


@dataclass(frozen=True)
class Prisms(_Primitives):
    """Rectangles ``2 hx`` x ``2 hy`` turned by ``yaw`` about their centre, extruded."""

    hx: F64
    hy: F64
    yaw: F64

    @property
    def radius(self) -> F64:
        return np.hypot(self.hx, self.hy)


@dataclass(frozen=True)
class Cylinders(_Primitives):
    """Vertical cylinders of radius ``r``."""

    r: F64

    @property
    def radius(self) -> F64:
        return self.r


@dataclass(frozen=True)
class Ellipsoids(_Primitives):
    """Ellipsoids of plan radius ``r`` filling ``zmin`` to ``zmax`` in height."""

    r: F64
    porosity: F64

    @property
    def radius(self) -> F64:
        return self.r


def prisms(rows: list[tuple[float, ...]]) -> Prisms:
    """Prisms from rows ``(cx, cy, zmin, zmax, reflectivity, hx, hy, yaw)``."""
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    return Prisms(*a.T)


def cylinders(rows: list[tuple[float, ...]]) -> Cylinders:
    """Cylinders from rows ``(cx, cy, zmin, zmax, reflectivity, r)``."""
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 6)
    return Cylinders(*a.T)


def ellipsoids(rows: list[tuple[float, ...]]) -> Ellipsoids:
    """Ellipsoids from rows ``(cx, cy, zmin, zmax, reflectivity, r, porosity)``."""
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    return Ellipsoids(*a.T)


@dataclass(frozen=True)
class Scene:
    """What one session's sensor sees: the town as it stood that day, plus the ground."""

    prisms: Prisms
    cylinders: Cylinders
    ellipsoids: Ellipsoids
    ground_reflectivity: float = 0.12

    def near(self, x: float, y: float, reach: float) -> Scene:
        """Only the primitives that can lie within ``reach`` metres (in plan) of (x, y)."""

        def keep(p: _Primitives) -> npt.NDArray[np.intp]:
            return np.flatnonzero(np.hypot(p.cx - x, p.cy - y) - p.radius < reach)

        return Scene(
            self.prisms.take(keep(self.prisms)),
            self.cylinders.take(keep(self.cylinders)),
            self.ellipsoids.take(keep(self.ellipsoids)),
            self.ground_reflectivity,
        )

    def __len__(self) -> int:
        return len(self.prisms) + len(self.cylinders) + len(self.ellipsoids)
