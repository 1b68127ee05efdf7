"""Disk packings: the geometry of assemblies (issue 5 groundwork).

A :class:`Packing` is the centres and radii of a set of disks; :meth:`Packing.contacts`
gives the pairs that touch (gap within a tolerance: the pairs that become bonds), found with
a KD-tree, vectorised. Generators:

* :func:`square_lattice` - the paper's 1250-disk specimen is ``square_lattice(25, 50,
  5e-4)``: 49 contacts per column, 24 per row;
* :func:`hex_lattice` - rows offset by one radius, six neighbours inside;
* :func:`jitter` - seeded imperfection of the centres, radii reduced so that no pair
  overlaps (a perfect lattice has identical contacts in series; a real specimen localises);
* :func:`random_packing` - a seeded random polydisperse packing of a rectangle, radii
  from discrete size classes, neighbours exactly touching (sequential deposition);
* :func:`strength_scatter` - seeded multipliers of contact strength (mean 1).

Nothing here knows meshes or laws: an assembly builder will turn a packing into bodies and
contact interfaces.
"""

from __future__ import annotations

import heapq
import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Packing:
    centres: np.ndarray  # (n, 2) [m]
    radii: np.ndarray  # (n,) [m]
    #: (n,) size class of each disk (index into the generator's ``radii``), or None: the
    #: classes are the distinct radii (see :meth:`size_classes`)
    classes: np.ndarray | None = None

    def __post_init__(self):
        c = np.asarray(self.centres, dtype=float)
        r = np.asarray(self.radii, dtype=float)
        if c.ndim != 2 or c.shape[1] != 2 or r.shape != (len(c),):
            raise ValueError("centres must be (n, 2) and radii (n,)")
        if np.any(r <= 0) or not np.all(np.isfinite(c)):
            raise ValueError("radii must be positive and centres finite")
        object.__setattr__(self, "centres", c)
        object.__setattr__(self, "radii", r)
        if self.classes is not None:
            k = np.asarray(self.classes, dtype=np.int64)
            if k.shape != r.shape or (len(k) and k.min() < 0):
                raise ValueError("classes must be (n,) non-negative integers")
            object.__setattr__(self, "classes", k)

    def size_classes(self) -> tuple[np.ndarray, np.ndarray]:
        """(class radii (K,), class of each disk (n,)): the given classes, else one class
        per distinct radius (ascending)."""
        if self.classes is None:
            rk, k = np.unique(self.radii, return_inverse=True)
            return rk, k.astype(np.int64)
        K = int(self.classes.max()) + 1 if self.n else 0
        rk = np.zeros(K)
        rk[self.classes] = self.radii
        return rk, self.classes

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


# ---------------------------------------------------------------------- random packings
def class_sequence(fractions, n: int, seed: int, block: int = 20) -> np.ndarray:
    """(n,) seeded size classes with the number fractions ``fractions``: consecutive
    blocks of ``block`` disks, each holding ``fractions * block`` of every class (largest
    remainder, the remainders' extra disks drawn in turn), shuffled within the block. Every
    prefix is then within one block of the fractions, unlike independent draws."""
    f = np.asarray(fractions, dtype=float)
    f = f / f.sum()
    rng = np.random.default_rng(seed)
    n_blocks = -(-n // block)
    base = np.floor(f * block).astype(np.int64)
    rem = f * block - base
    out = []
    debt = np.zeros(len(f))
    for _ in range(n_blocks):  # set-up: a handful of blocks per hundred disks
        counts = base.copy()
        extra = block - int(counts.sum())
        debt += rem
        if extra:
            take = np.argsort(-debt, kind="stable")[:extra]
            counts[take] += 1
            debt[take] -= 1.0
        seq = np.repeat(np.arange(len(f)), counts)
        out.append(rng.permutation(seq))
    return np.concatenate(out)[:n] if out else np.zeros(0, dtype=np.int64)


class _Grid:
    """Uniform grid of cell size ``2 r_max`` over the rectangle: disk indices per cell in a
    fixed-capacity table (the neighbours of a point are the disks of the 3 x 3 or 5 x 5
    cells about it; no Python loop over disks)."""

    def __init__(self, x0, y0, width, height, rmax, rmin):
        self.s = 2.0 * rmax
        self.x0, self.y0 = x0, y0
        self.nx = max(1, int(np.ceil(width / self.s)))
        self.ny = max(1, int(np.ceil(height / self.s)))
        cap = int(np.ceil((self.s + 2 * rmin) ** 2 / (np.pi * rmin**2))) + 2
        self.cells = -np.ones((self.nx, self.ny, cap), dtype=np.int64)
        self.count = np.zeros((self.nx, self.ny), dtype=np.int64)

    def cell(self, x, y):
        i = min(max(int((x - self.x0) // self.s), 0), self.nx - 1)
        j = min(max(int((y - self.y0) // self.s), 0), self.ny - 1)
        return i, j

    def add(self, k, x, y):
        i, j = self.cell(x, y)
        self.cells[i, j, self.count[i, j]] = k
        self.count[i, j] += 1

    def near(self, x, y, reach: int) -> np.ndarray:
        i, j = self.cell(x, y)
        b = self.cells[max(i - reach, 0):i + reach + 1, max(j - reach, 0):j + reach + 1]
        b = b.ravel()
        return b[b >= 0]


def random_packing(width: float, height: float, radii, fractions=None, *, seed: int = 0,
                   origin=(0.0, 0.0)) -> Packing:
    """A seeded random packing of disks of discrete sizes filling a ``width`` x ``height``
    rectangle (lower-left corner ``origin``): every pair of neighbours *exactly touching*.

    ``radii`` (K,): the size classes; ``fractions`` (K,): their number fractions (default
    equal; normalised). The returned :class:`Packing` carries each disk's class
    (``classes``) so that a template disk is meshed (and condensed) once per class.

    Algorithm: sequential deposition, lowest position first. The disks come in a seeded
    order of classes (:func:`class_sequence`); each goes to the lowest position (centre
    height, then x) at which it touches two objects - two disks, a disk and a support
    (the floor, the left or the right side), or the floor and a side - without overlapping
    anything or leaving the rectangle (whose top is a bound, not a support). The
    candidate positions of every class are kept in one heap per class: each placed disk
    adds the positions where a disk of each class touches it and one of its neighbours
    (circle intersections, vectorised over the neighbours of a uniform grid) or it and a
    side; positions covered by later disks are dropped when they come up (a position never
    becomes free again). When a class has no position left it is skipped; the packing ends
    when no class fits. O(n log n): each disk adds O(K) x (its neighbours) candidates.

    What it produces: a dense bottom row resting on the floor (``y = origin y``, each
    disk touching the floor and its neighbour); layers grown upward, small disks filling
    the pockets of the big ones; many disks touching the left and right sides. Every disk
    touches at least two disks or supports when placed (gaps ~1e-14 R), no pair overlaps
    (gap >= -1e-10 R), and the disk-disk contacts form one connected network (the largest
    is kept: a corner disk could be alone; measured: nothing dropped). Deposition ends
    when nothing fits under the top, so the top is rough: the highest disk's top lies
    less than ``2 r_min`` below it (else a disk of the smallest class would still fit on
    it), the others' lower. With one class the
    rule gives the hexagonal packing (no randomness): the randomness is the seeded order
    of the classes. The last disks fill gaps, so the fractions drift toward the small
    classes (about 1 %).

    Measured (``radii = [0.3, 0.4, 0.5] mm``, equal fractions, seed 1, an idle core):
    20 x 40 mm: 1246 disks in 1.2 s, area fraction 0.812, mean coordination (2 x disk-disk
    contacts within 1e-9 R / n) 3.87, 25 on the floor, 26 and 29 on the side walls, the
    highest top 0.07 r_min below the rectangle's; 40 x 80 mm: 5030 disks in 5.3 s, 0.821,
    3.93 (docs/assemblies.md has the table).
    """
    rk = np.asarray(radii, dtype=float).reshape(-1)
    K = len(rk)
    if K == 0 or np.any(~np.isfinite(rk)) or np.any(rk <= 0):
        raise ValueError("radii must be positive numbers")
    if len(np.unique(rk)) != K:
        raise ValueError("radii must be distinct size classes")
    f = np.full(K, 1.0 / K) if fractions is None else np.asarray(fractions, float).reshape(-1)
    if f.shape != (K,) or np.any(~np.isfinite(f)) or np.any(f < 0) or f.sum() <= 0:
        raise ValueError("fractions must be one non-negative number per radius, not all 0")
    rmax = float(rk[f > 0].max())
    rmin = float(rk[f > 0].min())
    W, H = float(width), float(height)
    if not (W >= 2 * rmax and H >= 2 * rmax):
        raise ValueError("the rectangle must be at least one largest disk wide and high")
    x0, y0 = float(origin[0]), float(origin[1])
    x1, y1 = x0 + W, y0 + H
    n_cap = int(np.ceil(W * H / (np.pi * rmin**2))) + 8  # more than can fit
    seq = class_sequence(f, n_cap, seed)
    C = np.empty((n_cap, 2))
    R = np.empty(n_cap)
    cls = np.empty(n_cap, dtype=np.int64)
    grid = _Grid(x0, y0, W, H, rmax, rmin)
    eps_in = 1e-12 * rmax  # round-off of a position exactly at a side
    ovl = 1e-10  # relative overlap tolerated: round-off of touching pairs
    heaps: list[list] = [[] for _ in range(K)]
    live = f > 0
    for k in np.nonzero(live)[0]:  # the two bottom corners (the top is a bound only)
        r = rk[k]
        for cx, cy in ((x0 + r, y0 + r), (x1 - r, y0 + r)):
            heapq.heappush(heaps[k], (cy, cx))

    def free(k, cx, cy):
        nb = grid.near(cx, cy, 1)
        if not len(nb):
            return True
        d = np.hypot(C[nb, 0] - cx, C[nb, 1] - cy)
        return bool(np.all(d >= (R[nb] + rk[k]) * (1.0 - ovl)))

    n = 0
    s = 0
    while live.any() and n < n_cap:
        k = int(seq[s % n_cap])
        s += 1
        if not live[k]:
            continue
        h = heaps[k]
        pos = None
        while h:
            cy, cx = heapq.heappop(h)
            if free(k, cx, cy):
                pos = (cx, cy)
                break
        if pos is None:
            live[k] = False
            continue
        C[n] = pos
        R[n] = rk[k]
        cls[n] = k
        grid.add(n, *pos)
        _add_candidates(n, C, R, rk, live, heaps, grid, (x0, y0, x1, y1), eps_in, ovl)
        n += 1
    # the bond network must be one piece: keep the largest connected set of touching disks
    # (measured: nothing is dropped, docs/assemblies.md; a corner disk could be alone)
    p = Packing(C[:n], R[:n], cls[:n])
    pairs = p.contacts(1e-9 * rmin)
    A = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    n_comp, comp = connected_components(A, directed=False)
    if n_comp > 1:
        keep = comp == np.argmax(np.bincount(comp))
        log.info("random packing: %d disks outside the largest touching network dropped",
                 int(n - keep.sum()))
        C, R, cls = C[:n][keep], R[:n][keep], cls[:n][keep]
        n = len(R)
    if n < 2:
        raise ValueError("the rectangle holds fewer than two disks")
    log.info("random packing: %d disks in %.3g x %.3g (classes %s: %s), area fraction %.3f",
             n, W, H, np.array2string(rk, precision=3),
             np.bincount(cls[:n], minlength=K).tolist(),
             float(np.pi * np.sum(R[:n] ** 2) / (W * H)))
    return Packing(C[:n].copy(), R[:n].copy(), cls[:n].copy())


def _add_candidates(a, C, R, rk, live, heaps, grid, rect, eps_in, ovl):
    """Push the positions where a disk of each live class touches the new disk ``a`` and
    one of its neighbours, or ``a`` and a side, and overlaps nothing (vectorised)."""
    x0, y0, x1, y1 = rect
    ca, ra = C[a], R[a]
    nb = grid.near(ca[0], ca[1], 2)
    nb = nb[nb != a]
    ks = np.nonzero(live)[0]
    r = rk[ks][:, None]  # (K', 1)
    pts = []
    # disk a and a neighbour b: the circles of radii ra + r and rb + r about them
    if len(nb):
        e = C[nb] - ca
        d = np.hypot(e[:, 0], e[:, 1])[None, :]
        A, B = ra + r, R[nb][None, :] + r
        ok = (d <= A + B) & (d >= np.abs(A - B)) & (d > 0)
        dd = np.where(ok, d, 1.0)
        along = (A**2 - B**2 + dd**2) / (2 * dd)
        hh = np.sqrt(np.clip(A**2 - along**2, 0.0, None))
        u = e[None, :, :] / dd[..., None]
        base = ca + along[..., None] * u
        perp = np.stack([-u[..., 1], u[..., 0]], axis=-1)
        for sgn in (1.0, -1.0):
            p = base + sgn * hh[..., None] * perp
            pts.append((np.broadcast_to(ks[:, None], ok.shape)[ok], p[ok]))
    # disk a and a side (floor, left, right wall; the top is a bound, not a support)
    for side in (0, 2, 3):
        if side == 0:  # floor: y fixed, x from the circle
            cy = y0 + r[:, 0]
            q = (ra + r[:, 0]) ** 2 - (cy - ca[1]) ** 2
            ok = q >= 0
            sq = np.sqrt(np.where(ok, q, 0.0))
            for sgn in (1.0, -1.0):
                p = np.stack([ca[0] + sgn * sq, cy], axis=1)
                pts.append((ks[ok], p[ok]))
        else:  # left / right wall
            cx = np.where(side == 2, x0 + r[:, 0], x1 - r[:, 0])
            q = (ra + r[:, 0]) ** 2 - (cx - ca[0]) ** 2
            ok = q >= 0
            sq = np.sqrt(np.where(ok, q, 0.0))
            for sgn in (1.0, -1.0):
                p = np.stack([cx, ca[1] + sgn * sq], axis=1)
                pts.append((ks[ok], p[ok]))
    kk = np.concatenate([t[0] for t in pts])
    P = np.concatenate([t[1] for t in pts]).reshape(-1, 2)
    if not len(kk):
        return
    rr = rk[kk]
    inside = ((P[:, 0] >= x0 + rr - eps_in) & (P[:, 0] <= x1 - rr + eps_in)
              & (P[:, 1] >= y0 + rr - eps_in) & (P[:, 1] <= y1 - rr + eps_in))
    kk, P, rr = kk[inside], P[inside], rr[inside]
    # no overlap with the disks near a (a candidate is within ra + r of a; the disks it
    # can overlap are within ra + 2 r + rmax <= 4 rmax: the 5 x 5 cells about a)
    near = np.append(nb, a)
    if len(P) and len(near):
        dx = P[:, None, :] - C[near][None, :, :]
        dist = np.hypot(dx[..., 0], dx[..., 1])
        ok = np.all(dist >= (R[near][None, :] + rr[:, None]) * (1.0 - ovl), axis=1)
        kk, P = kk[ok], P[ok]
    for k, (px, py) in zip(kk.tolist(), P.tolist(), strict=True):
        heapq.heappush(heaps[k], (py, px))
