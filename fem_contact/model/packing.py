"""Disk packings: the geometry of assemblies (issue 5 groundwork).

A :class:`Packing` is the centres and radii of a set of disks; :meth:`Packing.contacts`
gives the pairs that touch (gap within a tolerance: the pairs that become bonds), found with
a KD-tree, vectorised. Generators:

* :func:`square_lattice` - the paper's 1250-disk specimen is ``square_lattice(25, 50,
  5e-4)``: 49 contacts per column, 24 per row;
* :func:`hex_lattice` - rows offset by one radius, six neighbours inside;
* :func:`jitter` - seeded imperfection of the centres, radii reduced so that no pair
  overlaps (a perfect lattice has identical contacts in series; a real specimen localises);
* :func:`strength_scatter` - seeded multipliers of contact strength (mean 1).

Nothing here knows meshes or laws: an assembly builder will turn a packing into bodies and
contact interfaces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Packing:
    centres: np.ndarray  # (n, 2) [m]
    radii: np.ndarray  # (n,) [m]

    def __post_init__(self):
        c = np.asarray(self.centres, dtype=float)
        r = np.asarray(self.radii, dtype=float)
        if c.ndim != 2 or c.shape[1] != 2 or r.shape != (len(c),):
            raise ValueError("centres must be (n, 2) and radii (n,)")
        if np.any(r <= 0) or not np.all(np.isfinite(c)):
            raise ValueError("radii must be positive and centres finite")
        object.__setattr__(self, "centres", c)
        object.__setattr__(self, "radii", r)

    @property
    def n(self) -> int:
        return len(self.radii)

    def bbox(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the disks' outline."""
        c, r = self.centres, self.radii
        return (float((c[:, 0] - r).min()), float((c[:, 0] + r).max()),
                float((c[:, 1] - r).min()), float((c[:, 1] + r).max()))

    def gaps(self, pairs: np.ndarray) -> np.ndarray:
        """Gap |c_i - c_j| - r_i - r_j of each pair (negative: overlap)."""
        d = np.linalg.norm(self.centres[pairs[:, 0]] - self.centres[pairs[:, 1]], axis=1)
        return d - self.radii[pairs[:, 0]] - self.radii[pairs[:, 1]]

    def contacts(self, tol: float = 0.0) -> np.ndarray:
        """(m, 2) sorted pairs i < j whose gap is at most ``tol`` (a relative tolerance of
        1e-9 of the radius is added for round-off): the pairs touching at the start."""
        tree = cKDTree(self.centres)
        reach = 2.0 * float(self.radii.max()) + tol + 1e-9 * float(self.radii.max())
        pairs = tree.query_pairs(reach, output_type="ndarray")
        if len(pairs) == 0:
            return np.zeros((0, 2), dtype=np.int64)
        pairs = np.sort(pairs, axis=1)
        g = self.gaps(pairs)
        keep = g <= tol + 1e-9 * np.minimum(self.radii[pairs[:, 0]], self.radii[pairs[:, 1]])
        pairs = pairs[keep]
        return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))].astype(np.int64)


def square_lattice(nx: int, ny: int, radius: float, origin=(0.0, 0.0)) -> Packing:
    """``nx`` disks per row, ``ny`` rows, touching: the lower left disk's outline starts at
    ``origin``. Disk ``k = j * nx + i`` is in column ``i``, row ``j``."""
    if nx < 1 or ny < 1 or radius <= 0:
        raise ValueError("nx, ny >= 1 and radius > 0")
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    c = np.stack([origin[0] + radius * (2 * i.ravel() + 1),
                  origin[1] + radius * (2 * j.ravel() + 1)], axis=1)
    return Packing(c, np.full(nx * ny, float(radius)))


def hex_lattice(nx: int, ny: int, radius: float, origin=(0.0, 0.0)) -> Packing:
    """Hexagonal packing: ``ny`` rows of ``nx`` disks, odd rows shifted by one radius, rows
    ``sqrt(3) R`` apart; every inner disk touches six."""
    if nx < 1 or ny < 1 or radius <= 0:
        raise ValueError("nx, ny >= 1 and radius > 0")
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    x = origin[0] + radius * (2 * i + 1 + (j % 2))
    y = origin[1] + radius * (1 + np.sqrt(3.0) * j)
    return Packing(np.stack([x.ravel(), y.ravel()], axis=1), np.full(nx * ny, float(radius)))


def jitter(p: Packing, amplitude: float, seed: int) -> Packing:
    """Move each centre by a seeded random vector of length <= ``amplitude`` and shrink
    every radius by ``amplitude``, so that no pair that did not overlap comes to overlap
    (the centres approach by at most 2 amplitude, the radii sum falls by 2 amplitude).
    Touching pairs open by up to ``4 amplitude``: bond them with a contact tolerance of
    ``4 amplitude``."""
    if amplitude < 0 or amplitude >= p.radii.min():
        raise ValueError("0 <= amplitude < the smallest radius")
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0.0, 2 * np.pi, p.n)
    rad = amplitude * np.sqrt(rng.uniform(0.0, 1.0, p.n))
    d = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    return Packing(p.centres + d, p.radii - amplitude)


def strength_scatter(m: int, cov: float, seed: int) -> np.ndarray:
    """(m,) seeded lognormal multipliers of mean 1 and coefficient of variation ``cov``
    (always positive), e.g. for the strengths of m contacts."""
    if cov < 0:
        raise ValueError("cov must be >= 0")
    if cov == 0:
        return np.ones(m)
    s2 = np.log1p(cov**2)
    rng = np.random.default_rng(seed)
    return rng.lognormal(mean=-0.5 * s2, sigma=np.sqrt(s2), size=m)
