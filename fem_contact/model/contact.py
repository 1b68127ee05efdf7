"""Contact interfaces: slave nodes against master segments, with search, history and assembly.

A :class:`ContactInterface` is one pass of node-to-segment contact: slave nodes (with their
tributary weights) against a chain of straight master segments, all given as indices into
the scene's *contact node table* (reference coordinates ``X`` (N, 2) and global DOFs
``dofs`` (N, 2)). A rigid platen appears in that table as two nodes that share the
platen's two DOFs, so scatter-adding a pair's forces onto them gives the platen's
resultant, and its tangent the rigid-translation chain rule, with no special case.

Search (each evaluation): a KD-tree over the current master segment midpoints gives the
``k`` nearest segments of each slave node; the pair is the candidate whose projection lies
on the segment (within ``xi_tol``) with the smallest ``|g|``. Only pairs with
``-search_distance < g < search_distance`` are evaluated; the cost grows with the number of
nearby pairs, not with all slave x segment pairs.

History: the law state per slave node, and the last converged contact point (segment and
``xi``), from which the slip of the current step is measured (DESIGN 1.1). If the node moved
onto a neighbouring segment, the old point is re-expressed in the new segment's parameter
(using reference lengths); trial values are committed only by :meth:`commit`.

Variants (``algorithm``):

* ``one_pass``: slave forces at the slave node, reactions on the master segment by the
  segment's linear shape functions at the projection (the classical NTS; variationally
  consistent, fails the contact patch test for non-matching meshes);
* ``two_pass``: the scene builds two one-pass interfaces, each side slave in turn, each with
  weight 1/2;
* ``modified``: the slave node's tributary area is split along the master surface into the
  pieces that fall on each master segment (projected once per step); each piece is a pair
  of its own, weighted by the piece's length, with the slave node's gap. Master nodes then
  receive the consistent nodal forces of a uniform pressure, which is what the classical
  variant misses (Zavarise & De Lorenzis, IJNME 79, 2009, in spirit). See docs/contact.md.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from fem_contact.kernels import elastoplastic_jit, nts
from fem_contact.kernels.laws import ContactLaw, LawResult, TiedPenalty

log = logging.getLogger(__name__)


@dataclass
class ContactEvaluation:
    """What one evaluation of an interface produced (for assembly and output)."""

    rows: np.ndarray  # residual scatter: global DOF indices (m*6,)
    res: np.ndarray  # residual values (m*6,)
    K_rows: np.ndarray | None
    K_cols: np.ndarray | None
    K_vals: np.ndarray | None
    pair_slave: np.ndarray  # (m,) slave index (into the interface's slave list) of each pair
    pair_seg: np.ndarray  # (m,) master segment of each pair
    law: LawResult | None  # law output per pair
    kin: nts.Kinematics | None
    failed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    # evaluate(..., linear_apart=True): the pairs whose tangent values K_vals holds (36
    # each, in order), the others answering with their linear values ``K_lin`` (the
    # bonds' constant tangent D = diag(E_n, E_t), (bonds * 36,), the same object while
    # the bonds hold); None: K_vals holds every pair's
    K_pairs: np.ndarray | None = None
    K_lin: np.ndarray | None = None
    # evaluate(..., residual_out=R): the residual vectors were also added into R
    scattered: bool = False


_NO_RC = np.zeros(0)  # the compiled passes' residual target when they do not scatter


class _PairState(Mapping):
    """The trial history of the pairs, ``trial[k][pairs]`` gathered when asked for (the
    fused evaluation of the bonds writes the interface's trial arrays directly)."""

    def __init__(self, trial, pairs):
        self._trial, self._pairs = trial, pairs

    def __getitem__(self, k):
        return self._trial[k][self._pairs]

    def __iter__(self):
        return iter(self._trial)

    def __len__(self):
        return len(self._trial)


#: the most segments per contact group for which every segment of a slave node's group is a
#: candidate of its search (no tree; an assembly's groups hold a handful)
GROUP_CANDIDATES_MAX = 16


@dataclass(frozen=True)
class _TiedPairs:
    """The bonded slave nodes of an interface and their constant pair data."""

    idx: np.ndarray  # (B,) slave indices of the bonded nodes (intact or broken)
    seg: np.ndarray  # (B,) their bond segments
    pdofs: np.ndarray  # (B, 6) pair DOFs [slave, segment start, segment end]
    dg: np.ndarray  # (B, 6) d g / d pdofs in the bond frame (constant)
    ds: np.ndarray  # (B, 6) d s / d pdofs
    free: np.ndarray  # slave indices of the unbonded nodes (they search)
    # (B * 36,) the bonds' tangent values when the law answers D = diag(E_n, E_t) (its
    # linear_moduli), or None: constant, the same formula as element_vectors'
    lin: np.ndarray | None = None
    # (B,) / (B, 2) the bonds' constant kinematics (g_0, xi_0, frame, reference length),
    # weights, and their Kinematics.fixed (all True): no gathers per evaluation
    g0: np.ndarray | None = None
    xi0: np.ndarray | None = None
    normal: np.ndarray | None = None
    tangent: np.ndarray | None = None
    length: np.ndarray | None = None
    weights: np.ndarray | None = None
    fixed: np.ndarray | None = None
    # idx is every slave node in order (0, 1, ..., S-1): its flags are the interface's
    every_slave: bool = False


def _group_table(slave_group, seg_group):
    """(n_groups, k) segments of each contact group, -1 padded, or None when a group has
    more than GROUP_CANDIDATES_MAX segments."""
    if len(seg_group) == 0:
        return None
    n_groups = int(max(slave_group.max(initial=0), seg_group.max())) + 1
    counts = np.bincount(seg_group, minlength=n_groups)
    if counts.max() > GROUP_CANDIDATES_MAX:
        return None
    order = np.argsort(seg_group, kind="stable")
    start = np.cumsum(counts) - counts
    table = -np.ones((n_groups, int(counts.max())), dtype=np.int64)
    table[seg_group[order], np.arange(len(order)) - start[seg_group[order]]] = order
    return table


# an unbonded node is skipped while its gap at the step start exceeds this multiple of the
# largest displacement component change of any contact node since (2 sqrt 2 ~ 2.83 bounds
# the relative motion of two points)
APART_MARGIN = 4.0


class ContactInterface:
    """One pass of node-to-segment contact (see the module docstring).

    Parameters
    ----------
    name: label for messages and output.
    X, dofs: the scene's contact node table, (N, 2) reference coordinates and (N, 2) DOFs.
    slaves: (S,) node indices; weights: (S,) tributary areas [m^2] (pass weight included).
    segments: (M, 2) node index pairs, oriented so the outward normal is on the right.
    law: the contact law; algorithm: "one_pass" or "modified".
    """

    def __init__(
        self,
        name: str,
        X: np.ndarray,
        dofs: np.ndarray,
        slaves: np.ndarray,
        weights: np.ndarray,
        segments: np.ndarray,
        law: ContactLaw,
        *,
        algorithm: str = "one_pass",
        search_distance: float | None = None,
        xi_tol: float = 1e-3,
        k_nearest: int = 6,
        slave_neighbours: np.ndarray | None = None,
        slave_group: np.ndarray | None = None,
        seg_group: np.ndarray | None = None,
    ):
        if algorithm not in ("one_pass", "modified"):
            raise ValueError(f"unknown contact algorithm {algorithm!r}")
        self.name = name
        self.X = X
        self.dofs = dofs
        self.slaves = np.asarray(slaves, dtype=np.int64)
        self.weights = np.asarray(weights, dtype=float)
        self.segments = np.asarray(segments, dtype=np.int64)
        self.law = law
        self.algorithm = algorithm
        self.xi_tol = xi_tol
        seg_len = np.linalg.norm(X[self.segments[:, 1]] - X[self.segments[:, 0]], axis=1)
        if np.any(seg_len <= 0):
            raise ValueError(f"contact {name}: master segment of zero length")
        self.seg_len0 = seg_len
        if search_distance:
            self.search_distance = float(search_distance)
        elif len(self.segments) > 1:  # the master's longest segment
            self.search_distance = float(seg_len.max())
        else:  # a platen: the slave surface's longest facet (not the platen's length)
            nb = slave_neighbours
            Xs = X[self.slaves]
            if nb is not None and np.any(nb[:, 1] >= 0):
                has = nb[:, 1] >= 0
                self.search_distance = float(
                    np.linalg.norm(Xs[nb[has, 1]] - Xs[has], axis=1).max())
            else:
                self.search_distance = float(seg_len.max())
        self.k = int(min(k_nearest, len(self.segments)))
        # contact groups (assemblies): a slave node only sees master segments of its own
        # group (one group per pair of grains), so one interface batches many pairs
        S0 = len(self.slaves)
        self.slave_group = (np.zeros(S0, dtype=np.int64) if slave_group is None
                            else np.asarray(slave_group, dtype=np.int64))
        self.seg_group = (np.zeros(len(self.segments), dtype=np.int64) if seg_group is None
                          else np.asarray(seg_group, dtype=np.int64))
        if self.slave_group.shape != (S0,) or self.seg_group.shape != (len(self.segments),):
            raise ValueError(f"contact {name}: slave_group (S,) and seg_group (M,) expected")
        self.grouped = bool(np.any(self.slave_group) or np.any(self.seg_group))
        if self.grouped:
            ext = float(np.ptp(X, axis=0).max()) if len(X) else 1.0
            self._group_sep = 100.0 * (ext + self.search_distance)
        # candidate segments per contact group (n_groups, k), -1 padded, where the groups
        # are small (an assembly's pairs of grains, a platen); else None: a KD-tree search
        self._group_segments = _group_table(self.slave_group, self.seg_group)
        self.bond_id = None  # (S,) bond of each slave node (assemblies), else found by search
        self.bond_frame = None  # (S, 2) given bond normals (assemblies), else from the mesh
        # master chains: order, arc coordinates (reference), closed loops
        keyed = self.segments
        if self.grouped:  # segments of different groups never chain (nor share nodes)
            keyed = self.segments + self.seg_group[:, None] * (int(self.segments.max()) + 1)
        (self.chain_order, self.chain_id, self.chain_closed) = _order_chains(keyed)
        self.n_chains = int(self.chain_id.max()) + 1
        self.arc0 = self._arc_starts(seg_len)
        self.chain_period = self.chain_period_cur.copy()
        S = len(self.slaves)
        self.g0 = np.zeros(S)
        self.bonded = np.zeros(S, dtype=bool)
        # bond frames (set_bonds): master point xi_0, normal, tangent, slip offset, gradients
        self.bond_xi0 = np.zeros(S)
        self.bond_n = np.zeros((S, 2))
        self.bond_t = np.zeros((S, 2))
        self.bond_s0 = np.zeros(S)
        self._bond_dg = np.zeros((S, 6))
        self._bond_ds = np.zeros((S, 6))
        self.state = law.initial_state(S, self.bonded)
        self.seg_c = -np.ones(S, dtype=np.int64)  # committed contact segment
        self.xi_c = np.zeros(S)  # committed projection on it
        # for the modified variant: neighbouring slave nodes (S, 2): previous, next (or -1)
        self.slave_neighbours = slave_neighbours
        self.seg_bond = -np.ones(S, dtype=np.int64)
        self._pieces = None
        # trial values of the last evaluation (committed by commit())
        self._trial_state = None
        self._trial_seg = None
        self._trial_xi = None
        self._k_pattern = None  # (pair DOFs, K_rows, K_cols) of the last tangent
        self._tied = None  # _TiedPairs of the bonds (made by evaluate; set_bonds resets it)
        # (U at the step start, gap there per unbonded slave (-inf: not found)) (begin_step)
        self._apart = None
        self.skipped = 0  # unbonded slave nodes the last evaluation did not search
        self.last: ContactEvaluation | None = None
        # the last evaluation's kinematics and law output when it made no tangent (for
        # tangent_of_last), "empty" when it had no pairs
        self._last_st = None
        self._last_flags = np.zeros(S, dtype=np.uint8)  # per slave, previous evaluation
        self.changes = 0  # slave nodes whose state flags changed since the last evaluation
        self.freeze_breakage = False  # see evaluate(); set by the stepper against cycling
        self.broke_in_step = np.zeros(len(self.slaves), dtype=bool)
        # |sigma_n| per slave of the committed evaluation (commit), kept in checkpoints: a
        # path control reads the last evaluation's (``last``), which a resumed run has not
        self.step_sigma_n = np.zeros(S)

    # ------------------------------------------------------------------ bonds
    def _reference_projection(self):
        """(seg, xi, g, Xseg) of every slave node in the reference configuration.

        Closest segment by distance (projection clipped): a node above a convex master
        vertex projects onto neither neighbouring segment (the NTS dead zone) and would
        otherwise have no reference gap (measured: 2.5 % of a bond's area lost at 2.5 um).
        """
        U0 = np.zeros(int(self.dofs.max()) + 1)
        Xseg = self._seg_coords(U0)
        seg, xi, _, _ = self._closest(self.X[self.slaves], U0, clip=True)
        _, g = nts.project(self.X[self.slaves], Xseg[seg, 0], Xseg[seg, 1])
        return seg, xi, g, Xseg

    def initial_gaps(self):
        """Gap of every slave node in the reference configuration."""
        return self._reference_projection()[2]

    def set_bonds(self, bonded):
        """Bond the slave nodes in ``bonded`` (S,) bool: their initial gap becomes the
        stress-free reference ``g_0`` and the law's history starts bonded (DESIGN 1.5)."""
        seg, xi, g, Xseg = self._reference_projection()
        bonded = np.asarray(bonded, dtype=bool)
        self.bonded = bonded
        # an intact bond ties the node to a master location: it keeps this segment (its
        # extended line, if the node drifts past an end) instead of searching; on a curved
        # master a node with a finite initial gap would otherwise jump between segments
        # (or into the dead zone at a convex vertex), and its gap with it
        self.seg_bond = np.where(bonded, seg, -1)
        self.seg_c = np.where(bonded, seg, self.seg_c)
        self.xi_c = np.where(bonded, xi, self.xi_c)
        # bond frame: each bond measures its gap and slip along one fixed frame, the
        # area-weighted mean of the reference master normals over the bond (for a symmetric
        # bond, the line between the grains' centres; not the tilt of whichever segment lies
        # under the centre node), and ties the slave node to a fixed master material point
        # (xi_0). Per-node normals on a curved interface would couple the (large) shear slip
        # into normal strain at the bond's edges (l_t/G >> l_n/E_n for the paper's law).
        d = Xseg[:, 1] - Xseg[:, 0]
        t_seg = d / np.linalg.norm(d, axis=1)[:, None]
        n_seg = np.stack([t_seg[:, 1], -t_seg[:, 0]], axis=1)
        self.bond_xi0 = np.where(bonded, xi, 0.0)
        self.bond_n = np.zeros((len(bonded), 2))
        self.bond_t = np.zeros((len(bonded), 2))
        if bonded.any() and getattr(self, "bond_frame", None) is not None:
            # the bond normals are given (assemblies: the line between the grains' centres,
            # a platen's normal); the mean of the master's segment normals over a bond is
            # off that line by the mesh's asymmetry (measured: 0.44 deg on the macro
            # specimen's horizontal bonds, which made rigid disks rotate under axial load)
            ib = np.nonzero(bonded)[0]
            nbv = np.asarray(self.bond_frame, dtype=float)[ib]
            nbv = nbv / np.linalg.norm(nbv, axis=1)[:, None]
            self.bond_n[ib] = nbv
            self.bond_t[ib] = np.stack([-nbv[:, 1], nbv[:, 0]], axis=1)
            xm = (1 - xi[ib, None]) * Xseg[seg[ib], 0] + xi[ib, None] * Xseg[seg[ib], 1]
            rel = self.X[self.slaves][ib] - xm
            g = g.copy()
            g[ib] = np.einsum("ij,ij->i", rel, self.bond_n[ib])
        elif bonded.any():
            ib = np.nonzero(bonded)[0]
            if self.bond_id is not None:  # assemblies: each node's bond is given
                which = np.unique(self.bond_id[ib], return_inverse=True)[1].reshape(-1)
                n_bonds = int(which.max()) + 1
            else:
                centres = self.bond_centres if getattr(self, "bond_centres", None) \
                    is not None else self.X[self.slaves][ib[np.argmin(g[ib])]][None]
                _, which = cKDTree(centres).query(self.X[self.slaves][ib], k=1)
                n_bonds = len(centres)
            nsum = np.zeros((n_bonds, 2))
            np.add.at(nsum, which, self.weights[ib, None] * n_seg[seg[ib]])
            nb = nsum / np.linalg.norm(nsum, axis=1)[:, None]
            self.bond_n[ib] = nb[which]
            self.bond_t[ib] = np.stack([-nb[which, 1], nb[which, 0]], axis=1)
            # reference gap and slip in the bond frame: the stress-free state
            xm = (1 - xi[ib, None]) * Xseg[seg[ib], 0] + xi[ib, None] * Xseg[seg[ib], 1]
            rel = self.X[self.slaves][ib] - xm
            g = g.copy()
            g[ib] = np.einsum("ij,ij->i", rel, self.bond_n[ib])
        self.bond_s0 = np.zeros(len(bonded))
        if bonded.any():
            self.bond_s0[ib] = np.einsum("ij,ij->i", rel, self.bond_t[ib])
        self.g0 = np.where(bonded, g, 0.0)
        # the bond frames' gradients d g / d [x_s, x_1, x_2] and d s / d [...], constant
        # (linear frames): per slave node, gathered at each evaluation (zero where unbonded)
        coef = np.stack([np.ones_like(self.bond_xi0), -(1 - self.bond_xi0), -self.bond_xi0],
                        axis=1)
        self._bond_dg = (coef[:, :, None] * self.bond_n[:, None, :]).reshape(-1, 6)
        self._bond_ds = (coef[:, :, None] * self.bond_t[:, None, :]).reshape(-1, 6)
        self.state = self.law.initial_state(len(self.slaves), bonded)
        self._tied = None
        self._apart = None
        log.info("contact %s: %d of %d slave nodes bonded", self.name, int(bonded.sum()),
                 len(bonded))
        return bonded

    # ------------------------------------------------------------------ geometry
    def _current(self, U, idx):
        return self.X[idx] + U[self.dofs[idx]]

    def _seg_coords(self, U):
        return self._current(U, self.segments.reshape(-1)).reshape(-1, 2, 2)

    def _closest(self, xs, U, *, clip: bool = False, group=None):
        """Closest master segment of each point xs (n, 2) at displacement U:
        (seg, xi, g, found).

        ``clip=False``: among the candidate segments, those whose projection lies on the
        segment (within xi_tol), smallest |g|. ``clip=True``: smallest distance to the
        segment (projection clipped), always found among the candidates. ``group`` (n,):
        the points' contact groups (default: the slave nodes'); only segments of the same
        group are candidates. Candidates: every segment of the point's group when no group
        has more than ``GROUP_CANDIDATES_MAX`` (an assembly: a few per pair of grains; no
        tree), else the ``k`` nearest segment midpoints (a KD-tree over the current
        midpoints, the group as a third coordinate, far apart).
        """
        if group is None:
            group = self.slave_group
        n = len(xs)
        if self._group_segments is not None:
            cand = self._group_segments[group]  # (n, k), -1 padded
            present = cand >= 0
            cand = np.where(present, cand, 0)
            k = cand.shape[1]
            c = cand.reshape(-1)
            ends = self._current(U, self.segments[c].reshape(-1)).reshape(-1, 2, 2)
            x1, x2 = ends[:, 0], ends[:, 1]
        else:
            seg_x = self._seg_coords(U)
            mid = 0.5 * (seg_x[:, 0] + seg_x[:, 1])
            if self.grouped:
                sep = self._group_sep
                tree = cKDTree(np.column_stack([mid, sep * self.seg_group]))
                _, cand = tree.query(np.column_stack([xs, sep * group]), k=self.k)
            else:
                _, cand = cKDTree(mid).query(xs, k=self.k)
            cand = np.asarray(cand).reshape(n, self.k)
            k = self.k
            present = (self.seg_group[cand] == group[:, None]) if self.grouped else True
            c = cand.reshape(-1)
            x1, x2 = seg_x[c, 0], seg_x[c, 1]
        xi, g = nts.project(np.repeat(xs, k, axis=0), x1, x2)
        xi = xi.reshape(n, k)
        g = g.reshape(n, k)
        if clip:
            xc = np.clip(xi, 0.0, 1.0)
            pts = (x1 + xc.reshape(-1, 1) * (x2 - x1)).reshape(n, k, 2)
            score = np.linalg.norm(pts - xs[:, None, :], axis=2)
            xi = xc
        else:
            score = np.where((xi >= -self.xi_tol) & (xi <= 1.0 + self.xi_tol), np.abs(g), np.inf)
        score = np.where(present, score, np.inf)
        j = np.argmin(score, axis=1)
        rows = np.arange(n)
        return cand[rows, j], xi[rows, j], g[rows, j], np.isfinite(score[rows, j])

    def _xi_ref_pairs(self, slave_idx, seg):
        """Committed contact point of the slaves, in the parameter of segment ``seg``.

        The committed point's arc coordinate along the master chain (reference lengths) is
        re-expressed on the new segment; a node without history gets its step-start point.
        """
        seg_c = self.seg_c[slave_idx]
        xi_c = self.xi_c[slave_idx]
        arc = self.arc0[np.maximum(seg_c, 0)] + xi_c * self.seg_len0[np.maximum(seg_c, 0)]
        diff = arc - self.arc0[seg]
        closed = self.chain_period[seg] > 0
        P = np.where(closed, self.chain_period[seg], 1.0)
        diff = np.where(closed, (diff + 0.5 * P) % P - 0.5 * P, diff)
        return np.where(seg_c >= 0, diff / self.seg_len0[seg], np.nan)

    # ------------------------------------------------------------------ stepping
    def begin_step(self, U):
        """Call with the converged displacement before each step.

        Gives nodes without contact history their reference point, and (``modified``)
        splits the slave areas onto the master segments for this step.
        """
        self.broke_in_step = np.zeros(len(self.slaves), dtype=bool)
        # one-pass: only the nodes without history search; the area split needs them all
        idx = (np.arange(len(self.slaves)) if self.algorithm == "modified"
               else np.flatnonzero(self.seg_c < 0))
        if len(idx) or self.algorithm == "modified":  # (a bonded assembly: none to search)
            seg, xi, g, found = self._closest(self._current(U, self.slaves[idx]), U,
                                              group=self.slave_group[idx])
            new = (self.seg_c[idx] < 0) & found
            self.seg_c[idx[new]] = seg[new]
            self.xi_c[idx[new]] = xi[new]
        if self.algorithm == "modified":
            self._pieces = self._split_areas(U, self._seg_coords(U), seg, xi, found)
        self._apart = None
        if self.algorithm == "one_pass" and getattr(self.law, "apart_is_open", False):
            free = self._tied_pairs().free
            if len(free):
                _, _, g, ok = self._closest(self._current(U, self.slaves[free]), U,
                                            group=self.slave_group[free])
                self._apart = (np.array(U, dtype=float, copy=True), np.where(ok, g, -np.inf))

    def commit(self):
        """Accept the trial history of the last evaluation (after global convergence); its
        normal stresses are kept (``step_sigma_n``)."""
        sig = np.zeros(len(self.slaves))
        ev = self.last
        if ev is not None and ev.law is not None and len(ev.pair_slave):
            sig[ev.pair_slave] = np.abs(ev.law.sigma_n)
        self.step_sigma_n = sig
        if self._trial_state is None:
            return
        self.state = self._trial_state
        self.seg_c = self._trial_seg
        self.xi_c = self._trial_xi

    def state_dict(self) -> dict:
        """The committed history after a converged step, as copies: what the next steps
        depend on beyond the set-up (which ``__init__`` and ``set_bonds`` rebuild): the law
        state per slave node, the committed contact point (``seg_c``, ``xi_c``), the state
        flags of the last evaluation (``changes`` of the next evaluation is counted against
        them) and the committed evaluation's normal stresses (a path control's, after a
        resume). ``_pieces`` and ``broke_in_step`` are made by :meth:`begin_step`, the trial
        values by :meth:`evaluate`; neither is needed at a step boundary."""
        return {"name": self.name,
                "state_keys": list(self.state),
                "state": {k: np.array(v, copy=True) for k, v in self.state.items()},
                "seg_c": self.seg_c.copy(), "xi_c": self.xi_c.copy(),
                "last_flags": self._last_flags.copy(),
                "step_sigma_n": self.step_sigma_n.copy()}

    def load_state_dict(self, d) -> None:
        """Restore :meth:`state_dict` (a checkpoint) into an interface built the same way.
        Raises ``ValueError`` if the interface does not match (name, number of slaves,
        history fields)."""
        S = len(self.slaves)
        if d["name"] != self.name:
            raise ValueError(f"contact {self.name!r}: the saved state is of {d['name']!r}")
        keys = list(d["state_keys"])
        if set(keys) - set(self.state) - {"eps_t_p"} or set(self.state) - set(keys):
            raise ValueError(f"contact {self.name!r}: saved history fields {keys} do not "
                             f"match the law's {list(self.state)}")
        arrays = [d["seg_c"], d["xi_c"], d["last_flags"], *(d["state"][k] for k in keys)]
        if any(np.shape(a) != (S,) for a in arrays):
            raise ValueError(f"contact {self.name!r}: saved state is not of {S} slave nodes")
        self.state = {k: np.array(d["state"][k], copy=True) for k in keys}
        self.seg_c = np.array(d["seg_c"], dtype=np.int64, copy=True)
        self.xi_c = np.array(d["xi_c"], dtype=float, copy=True)
        self._last_flags = np.array(d["last_flags"], dtype=np.uint8, copy=True)
        sig = d.get("step_sigma_n")  # not in checkpoints of before 2026-12-17
        if sig is not None and np.shape(sig) != (S,):
            raise ValueError(f"contact {self.name!r}: saved state is not of {S} slave nodes")
        self.step_sigma_n = np.zeros(S) if sig is None else np.array(sig, float, copy=True)
        self._trial_state = self._trial_seg = self._trial_xi = None
        self._apart = None
        self._pieces = None
        self.last = None
        self._last_st = None
        self.changes = 0
        self.freeze_breakage = False
        self.broke_in_step = np.zeros(S, dtype=bool)

    def setup_arrays(self) -> dict:
        """The discrete set-up the history refers to (slave nodes, master segments, which
        nodes are bonded to which segment), for a fingerprint: a checkpoint is only valid
        for an interface built the same way. (Weights, gaps and bond frames follow from
        these and the coordinates.)"""
        return {"slaves": self.slaves, "segments": self.segments, "bonded": self.bonded,
                "seg_bond": self.seg_bond}

    def _split_areas(self, U, seg_x, seg, xi, found):
        """Pieces (slave, segment, weight, xi_centroid) of the slave areas on the master.

        Each slave node's tributary region (from the midpoint of its previous slave facet to
        the midpoint of its next one) is projected onto the master chain; its weight is
        split in proportion to the length falling on each master segment.
        """
        S = len(self.slaves)
        xs = self._current(U, self.slaves)
        nb = self.slave_neighbours
        if nb is None:
            nb = -np.ones((S, 2), dtype=np.int64)
        xp = np.where((nb[:, 0] >= 0)[:, None], 0.5 * (xs + xs[np.maximum(nb[:, 0], 0)]), xs)
        xn = np.where((nb[:, 1] >= 0)[:, None], 0.5 * (xs + xs[np.maximum(nb[:, 1], 0)]), xs)
        L = np.linalg.norm(seg_x[:, 1] - seg_x[:, 0], axis=1)
        # arc coordinate along the master chains at the step start (current lengths)
        arc_start = self._arc_starts(L)
        ends = np.concatenate([xp, xn])
        es, exi, _, _ = self._closest(ends, U, clip=True,
                                      group=np.concatenate([self.slave_group] * 2))
        a_end = arc_start[es] + exi * L[es]
        a, b = a_end[:S], a_end[S:]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        # closed chains: an interval that straddles the wrap point is taken the short way
        per = self.chain_period_cur
        P = per[es[:S]]
        wrap = (P > 0) & (hi - lo > 0.5 * np.where(P > 0, P, np.inf))
        lo, hi = np.where(wrap, hi, lo), np.where(wrap, lo + P, hi)
        # candidate segments: all of each chain, expanded by searchsorted on the starts
        starts = arc_start
        ends_ = arc_start + L
        order = np.argsort(starts)
        s_sorted = starts[order]
        pieces = []
        for shift in (0.0, 1.0):  # second pass catches the wrapped part of closed chains
            offs = shift * per[order]
            valid = (shift == 0.0) | (per[order] > 0)
            ss = s_sorted + offs
            i0 = np.searchsorted(ss, lo, side="right") - 1
            i1 = np.searchsorted(ss, hi, side="left")
            i0 = np.clip(i0, 0, len(ss) - 1)
            i1 = np.clip(i1, 0, len(ss))
            cnt = np.maximum(i1 - i0, 0)
            sl = np.repeat(np.arange(S), cnt)
            pos = np.repeat(i0, cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
            k = order[pos]
            ok = valid[pos]
            s0 = starts[k] + offs[pos]
            e0 = ends_[k] + offs[pos]
            ov_lo = np.maximum(lo[sl], s0)
            ov_hi = np.minimum(hi[sl], e0)
            length = ov_hi - ov_lo
            keep = ok & (length > 1e-12 * L[k])
            pieces.append(
                (sl[keep], k[keep], length[keep],
                 (0.5 * (ov_lo + ov_hi)[keep] - s0[keep]) / L[k][keep])
            )
        p_sl = np.concatenate([p[0] for p in pieces])
        p_k = np.concatenate([p[1] for p in pieces])
        p_len = np.concatenate([p[2] for p in pieces])
        p_xic = np.concatenate([p[3] for p in pieces])
        tot = np.bincount(p_sl, weights=p_len, minlength=S)
        # nodes whose region has no extent on the master: one piece at their projection
        lone = np.nonzero((tot <= 0) & found)[0]
        p_sl = np.concatenate([p_sl, lone])
        p_k = np.concatenate([p_k, seg[lone]])
        p_w = np.concatenate(
            [self.weights[p_sl[: len(p_len)]] * p_len / tot[p_sl[: len(p_len)]], self.weights[lone]]
        )
        p_xic = np.concatenate([p_xic, np.clip(xi[lone], 0.0, 1.0)])
        return p_sl, p_k, p_w, p_xic

    def _arc_starts(self, L):
        """Arc coordinate of each segment's start along its chain, for lengths L (M,).

        Chains are laid end to end with a gap between them so that intervals on different
        chains never overlap. Sets ``chain_period_cur`` (chain length for closed chains, 0
        for open ones, per segment).
        """
        Lo = L[self.chain_order]
        cid = self.chain_id[self.chain_order]
        excl = np.cumsum(Lo) - Lo
        first = np.searchsorted(cid, np.arange(self.n_chains))
        length = np.bincount(self.chain_id, weights=L, minlength=self.n_chains)
        gap = 10.0 * L.sum()
        offset = np.concatenate([[0.0], np.cumsum(length + gap)[:-1]])
        arc = np.empty(len(L))
        arc[self.chain_order] = excl - excl[first][cid] + offset[cid]
        self.chain_period_cur = np.where(
            self.chain_closed[self.chain_id], length[self.chain_id], 0.0)
        return arc

    # ------------------------------------------------------------------ evaluation
    def _tied_pairs(self) -> _TiedPairs:
        """The bonded slave nodes (intact or broken bonds) and their constant pair data,
        made once per set of bonds (:meth:`set_bonds`)."""
        tp = self._tied
        if tp is None:
            idx = np.flatnonzero(self.bonded)
            seg = self.seg_bond[idx]
            pdofs = np.concatenate([self.dofs[self.slaves[idx]], self.dofs[self.segments[seg, 0]],
                                    self.dofs[self.segments[seg, 1]]], axis=1)
            dg, ds = self._bond_dg[idx], self._bond_ds[idx]
            lin = None
            moduli = self.law.linear_moduli()
            if moduli is not None and len(idx):
                B = len(idx)
                D = np.zeros((B, 2, 2))
                D[:, 0, 0], D[:, 1, 1] = moduli
                z = np.zeros(B)
                z66 = np.zeros((0, 6, 6))  # fixed frames: no Hessians
                kin = nts.Kinematics(z, z, z, self.bond_n[idx], self.bond_t[idx],
                                     self.seg_len0[seg], dg, ds, z66, z66,
                                     fixed=np.ones(B, dtype=bool))
                lin = nts.element_vectors(kin, z, z, D, self.weights[idx], self.law.l_n,
                                          self.law.l_t)[1].reshape(-1)
            tp = self._tied = _TiedPairs(
                idx, seg, pdofs, dg, ds, np.flatnonzero(~self.bonded), lin,
                self.g0[idx], self.bond_xi0[idx], self.bond_n[idx], self.bond_t[idx],
                self.seg_len0[seg], self.weights[idx], np.ones(len(idx), dtype=bool),
                bool(len(idx) == len(self.slaves)
                     and np.array_equal(idx, np.arange(len(self.slaves)))))
        return tp

    def evaluate(self, U, *, tangent: bool = True, linear_apart: bool = False,
                 residual_out: np.ndarray | None = None) -> ContactEvaluation:
        """Residual and tangent contributions at global displacement U (trial history kept).

        Bonded nodes, intact or broken, stay on their bond segment and frame (a broken bond
        is a matching crack whose faces keep the bond's frame: small sliding; sliding beyond
        the bond's extent after a break is not modelled): their gap and slip are linear in
        the pair's DOFs, ``g - g_0 = dg . u`` and ``s = ds . u`` with the constant gradients
        of :meth:`set_bonds`, so they need neither a search nor a projection (measured on the
        1250-disk specimen: 15042 of its 15750 slave nodes). Only the others search. The
        pairs are the bonded nodes first, then the unbonded nodes found in contact.

        ``linear_apart``: the tangent values of the bonds whose law answers its linear
        tangent (``D = diag(E_n, E_t)`` exactly: the bulk of a bonded assembly) are not
        formed; ``K_pairs`` names the pairs whose values ``K_vals`` holds and ``K_lin`` has
        the others' (constant): the scene keeps them in the tangent's constant part.

        ``residual_out`` (U's length): where the bonds are evaluated in one compiled pass,
        their residual vectors are also added into it there (``scattered``), pair after
        pair, instead of by the caller's ``np.bincount(rows, res)``.
        """
        tp = self._tied_pairs()
        law = self.law
        # the unbonded nodes: search, projection kinematics
        trial_seg = self.seg_c.copy()
        trial_xi = self.xi_c.copy()
        free = tp.free
        f_sl = free[:0]
        self.skipped = 0
        if len(free) and self._apart is not None and self._apart[0].shape == U.shape:
            # an unbonded node open at the step start by more than any relative motion of
            # two contact nodes since (2 sqrt 2 max |dU_i|, with a margin) is still open:
            # it carries nothing, so it is not searched, and not a pair (measured on the
            # 1250-disk specimen: 708 nodes 27 um apart, motions of ~1e-10 m per step)
            U0, g0 = self._apart
            reach = APART_MARGIN * (
                float(elastoplastic_jit.max_abs_diff(U, U0)) if elastoplastic_jit.AVAILABLE
                else float(np.abs(U - U0).max(initial=0.0)))
            near_start = ~(g0 > reach)
            self.skipped = len(free) - int(np.count_nonzero(near_start))
            free = free[near_start]
        if len(free):
            sf, xif, gf, ff = self._closest(self._current(U, self.slaves[free]), U,
                                            group=self.slave_group[free])
            trial_seg[free[ff]] = sf[ff]
            trial_xi[free[ff]] = xif[ff]
            near = ff & (np.abs(gf) < self.search_distance)
            f_sl, f_seg, f_xi = free[near], sf[near], xif[near]
        compiled = None if len(f_sl) else self._fused(law)
        # trial history: every slave node starts "open"; pairs in contact overwrite it
        if compiled is not None and not len(tp.free):
            # a compiled pass writes every history field but ``bonded`` (which it only
            # reads) at every pair's slave node, here all of them: no copy of the history
            # to overwrite (~40 us of the 1250-disk specimen's 0.8 ms)
            trial = {k: (v.copy() if k == "bonded" else np.empty_like(v))
                     for k, v in self.state.items()}
        else:
            trial = {k: v.copy() for k, v in self.state.items()}
            trial["eps_t_p"] = trial["eps_t"].copy()
        self._trial_seg = trial_seg
        self._trial_xi = trial_xi
        self._trial_state = trial

        nt = len(tp.idx)
        p_sl = np.concatenate([tp.idx, f_sl]) if len(f_sl) else tp.idx
        m = len(p_sl)
        if m == 0:
            ev = ContactEvaluation(np.zeros(0, np.int64), np.zeros(0), None, None, None,
                                   p_sl, p_sl, None, None)
            flags = np.zeros(len(self.slaves), dtype=np.uint8)
            self.changes = int(np.count_nonzero(flags != self._last_flags))
            self._last_flags = flags
            self.last = ev
            self._last_st = "empty"
            return ev
        # the bonds: linear kinematics in their fixed frames, gd = g - g_0 and sd the slip
        # in the bond frame from the stress-free state; with the compiled pass (bonds only,
        # the paper's law compiled) formed in it, with the law and the residual vectors
        fused = None
        if compiled is not None:
            fused = compiled(tp, U, trial, residual_out)
            gd, sd = fused[2], fused[3]
        else:
            u6 = U[tp.pdofs]
            gd = elastoplastic_jit.dot_rows(tp.dg, u6)
            sd = elastoplastic_jit.dot_rows(tp.ds, u6)
        if len(f_sl):
            nodes_f = self.slaves[f_sl]
            n1 = self.segments[f_seg, 0]
            n2 = self.segments[f_seg, 1]
            xi_ref = self._xi_ref_pairs(f_sl, f_seg)
            xi_ref = np.where(np.isnan(xi_ref), f_xi, xi_ref)
            # r = x_s - x_1 and d = x_2 - x_1 as (reference difference) + (displacement
            # difference): forming x = X + u first would cancel digits (a gap of 1e-9 m on
            # coordinates of 1 m, times a penalty of 1e14 Pa/m, is a pressure error of
            # 0.01 Pa)
            r = (self.X[nodes_f] - self.X[n1]) + (U[self.dofs[nodes_f]] - U[self.dofs[n1]])
            d = (self.X[n2] - self.X[n1]) + (U[self.dofs[n2]] - U[self.dofs[n1]])
            kf = nts.kinematics(r, np.zeros_like(r), d, xi_ref, second=tangent)
            f_pdofs = np.concatenate([self.dofs[nodes_f], self.dofs[n1], self.dofs[n2]],
                                     axis=1)
        else:  # (no unbonded pairs: the bonds' kinematics below, without Hessians)
            f_seg = f_sl
        # the bonds' frames are fixed: no Hessians (Kinematics.fixed); their "length" is the
        # reference one (only rotating frames use it)
        if len(f_sl):
            p_seg = np.concatenate([tp.seg, f_seg])
            fixed = np.zeros(m, dtype=bool)
            fixed[:nt] = True
            kin = nts.Kinematics(
                np.concatenate([tp.g0 + gd, kf.g]), np.concatenate([tp.xi0, kf.xi]),
                np.concatenate([sd, kf.s]), np.concatenate([tp.normal, kf.normal]),
                np.concatenate([tp.tangent, kf.tangent]),
                np.concatenate([tp.length, kf.length]),
                np.concatenate([tp.dg, kf.dg]), np.concatenate([tp.ds, kf.ds]), kf.d2g,
                kf.d2s, fixed=fixed)
            eps_n = np.concatenate([-gd, -(kf.g - self.g0[f_sl])]) / law.l_n
            weights = self.weights[p_sl]
        else:  # bonds only (an intact assembly's contacts): their arrays as they are
            p_seg = tp.seg
            z66 = np.zeros((0, 6, 6)) if tangent else None
            kin = nts.Kinematics(tp.g0 + gd, tp.xi0, sd, tp.normal, tp.tangent, tp.length,
                                 tp.dg, tp.ds, z66, z66, fixed=tp.fixed)
            eps_n = -gd / law.l_n if fused is None else None
            weights = tp.weights
        res_fused = lin_fused = None
        if fused is not None:
            out, res_fused, _, _, lin_fused = fused
        else:
            old = {k: v[p_sl] for k, v in self.state.items()}
            if self.freeze_breakage and "broken" in old and self.broke_in_step[p_sl].any():
                # remedy for active-set cycling: a bond that broke in an earlier iteration
                # of this attempt stays broken (breakage is irreversible within the step)
                old["broken"] = np.where(self.broke_in_step[p_sl], 1.0, old["broken"])
            # bonds: the strains from the stress-free state (no round-off of g_0 + gd -
            # g_0); kf.s is the slip of this step (an increment), sd the bond's total slip
            eps_t = (np.concatenate([sd / law.l_t, old["eps_t"][nt:] + kf.s / law.l_t])
                     if len(f_sl) else sd / law.l_t)
            out = law.update(eps_n, eps_t, old, area=weights)
            for k, v in out.state.items():
                trial[k][p_sl] = v
            if self.freeze_breakage and "broken" in out.state:
                self.broke_in_step[p_sl] |= np.asarray(out.state["broken"]) > 0
        if p_sl is tp.idx and tp.every_slave:  # the bonds are every slave node, in order
            flags = out.flags.copy()
        else:
            flags = np.zeros(len(self.slaves), dtype=np.uint8)
            flags[p_sl] = out.flags
        self.changes = int(np.count_nonzero(flags != self._last_flags))
        self._last_flags = flags
        pdofs = np.concatenate([tp.pdofs, f_pdofs]) if len(f_sl) else tp.pdofs

        K_pairs = K_lin = None
        self._last_st = None
        if self.algorithm == "one_pass" or self._pieces is None:
            apart = linear_apart and tangent and tp.lin is not None
            Ke = None
            if res_fused is not None and not (tangent and not apart):
                res = res_fused  # the same expression, evaluated in the pass
            else:
                res, Ke = nts.element_vectors(kin, out.sigma_n, out.tau, out.D, weights,
                                              law.l_n, law.l_t, tangent=tangent and not apart)
            st = (kin, out, weights, lin_fused, pdofs, nt, m)
            if tangent:
                K_rows, K_cols, K_vals, K_pairs, K_lin = self._tangent_values(st, apart, Ke)
            else:
                self._last_st = st  # for tangent_of_last
            rows = pdofs.reshape(-1)
            vals = res.reshape(-1)
        else:
            rows, vals, K_rows, K_cols, K_vals = self._assemble_pieces(
                p_sl, pdofs, kin, out, tangent)
        if not tangent:
            K_rows = K_cols = K_vals = None
        ev = ContactEvaluation(rows, vals, K_rows, K_cols, K_vals, p_sl, p_seg, out, kin,
                               out.failed, K_pairs, K_lin,
                               fused is not None and residual_out is not None)
        self.last = ev
        return ev

    def _tangent_values(self, st, apart, Ke=None):
        """``(K_rows, K_cols, K_vals, K_pairs, K_lin)`` of an evaluation from its
        kinematics and law output ``st`` (``apart``: the bonds answering their linear
        tangent are not formed, see :meth:`evaluate`; ``Ke``: every pair's, when made
        already)."""
        kin, out, weights, lin_fused, pdofs, nt, m = st
        law, tp = self.law, self._tied_pairs()
        K_pairs = K_lin = None
        if apart:
            D = out.D
            if lin_fused is not None:  # the same comparisons, made in the pass
                K_pairs = np.flatnonzero(~lin_fused)
            else:
                E, G = law.linear_moduli()
                lin_ok = np.zeros(m, dtype=bool)
                lin_ok[:nt] = ((D[:nt, 0, 0] == E) & (D[:nt, 1, 1] == G)
                               & (D[:nt, 0, 1] == 0.0) & (D[:nt, 1, 0] == 0.0))
                K_pairs = np.flatnonzero(~lin_ok)
            K_lin = tp.lin
            a = K_pairs
            if (len(a) and elastoplastic_jit.ENABLED and elastoplastic_jit.AVAILABLE
                    and kin.fixed is not None and bool(kin.fixed[a].all())
                    and np.ndim(law.l_n) == 0 and np.ndim(law.l_t) == 0):
                # bonds only (fixed frames): compiled, the same expressions
                Ke = elastoplastic_jit.fixed_frame_tangents(
                    a, kin.dg, kin.ds, D, np.asarray(weights, dtype=float), float(law.l_n),
                    float(law.l_t))
            elif not len(a):  # every pair linear
                Ke = np.zeros((0, 6, 6))
            else:  # the free pairs (after the bonds) are all in K_pairs: their Hessians too
                kin_a = nts.Kinematics(
                    kin.g[a], kin.xi[a], kin.s[a], kin.normal[a], kin.tangent[a],
                    kin.length[a], kin.dg[a], kin.ds[a], kin.d2g, kin.d2s,
                    fixed=kin.fixed[a])
                Ke = nts.element_vectors(kin_a, out.sigma_n[a], out.tau[a], D[a],
                                         weights[a], law.l_n, law.l_t)[1]
        elif Ke is None:
            Ke = nts.element_vectors(kin, out.sigma_n, out.tau, out.D, weights, law.l_n,
                                     law.l_t)[1]
        # the same pairs on the same segments: the same index arrays (the scene then
        # reuses its tangent's pattern, Scene.TangentPattern)
        kp = self._k_pattern
        if kp is not None and (kp[0] is pdofs or np.array_equal(kp[0], pdofs)):
            K_rows, K_cols = kp[1], kp[2]
        else:
            K_rows = np.repeat(pdofs, 6, axis=1).reshape(-1)
            K_cols = np.tile(pdofs, (1, 6)).reshape(-1)
            self._k_pattern = (pdofs, K_rows, K_cols)
        return K_rows, K_cols, Ke.reshape(-1), K_pairs, K_lin

    def tangent_of_last(self, *, linear_apart: bool = False):
        """The tangent of the last evaluation, made without the tangent
        (``evaluate(U, tangent=False)``), as ``evaluate(U, tangent=True)`` would have
        given it (the same functions on the same numbers: the same bits), without
        evaluating the law again: :attr:`last` then holds it too. ``None`` where it cannot:
        the last evaluation had its tangent or was not one-pass, or a pair in contact
        outside the bonds needs the Hessians it did not make."""
        st = self._last_st
        if st is None:
            return None
        if isinstance(st, str):  # no pairs: no tangent entries
            return self.last
        kin = st[0]
        if kin.d2g is None:
            if kin.fixed is None or not kin.fixed.all():
                return None
            z66 = np.zeros((0, 6, 6))  # bonds only: fixed frames, no Hessians
            kin = dataclasses.replace(kin, d2g=z66, d2s=z66)
            st = (kin,) + st[1:]
        apart = linear_apart and self._tied_pairs().lin is not None
        K_rows, K_cols, K_vals, K_pairs, K_lin = self._tangent_values(st, apart)
        self._last_st = None
        self.last = dataclasses.replace(self.last, K_rows=K_rows, K_cols=K_cols,
                                        K_vals=K_vals, K_pairs=K_pairs, K_lin=K_lin)
        return self.last

    def _fused(self, law):
        """The compiled pass that evaluates the bonds at once, or None: :meth:`_bonds_fused`
        for the paper's law compiled (``ElastoPlastic`` with quadratic hardening and a
        constant G), :meth:`_tied_fused` for glue (``TiedPenalty``); numba available, the
        law on its own history fields, one-pass residuals."""
        if not (elastoplastic_jit.ENABLED and elastoplastic_jit.AVAILABLE
                and (self.algorithm == "one_pass" or self._pieces is None)
                and set(self.state) == set(law.state_fields)):
            return None
        if getattr(law, "_jit_params", None) is not None:
            return self._bonds_fused
        return self._tied_fused if type(law) is TiedPenalty else None

    def _bonds_fused(self, tp, U, trial, rc=None):
        """The bonds' kinematics, law and residual vectors in one pass
        (:func:`~fem_contact.kernels.elastoplastic_jit.bonds`): the same numbers as the
        gather of their DOFs' displacements, their gap and slip changes
        (:func:`~fem_contact.kernels.elastoplastic_jit.dot_rows`), ``law.update`` on the
        gathered history, the scatter of its trial history and ``nts.element_vectors``'
        residual (the same expressions), without the arrays in between (measured on the
        1250-disk rigid specimen: ~1.2 ms of a residual's 2.3 ms for the law and the
        residual; the gather and the gap were another ~0.4 ms). Returns ``(LawResult, res
        (m, 6), gd, sd, lin)``, ``lin``: the pairs whose ``D`` is the law's linear one."""
        law, st, idx = self.law, self.state, tp.idx
        broken0 = st["broken"]
        if self.freeze_breakage and self.broke_in_step[idx].any():
            # remedy for active-set cycling: a bond that broke in an earlier iteration of
            # this attempt stays broken (breakage is irreversible within the step too)
            broken0 = np.where(self.broke_in_step, 1.0, broken0)
        m = len(idx)
        sigma_n, tau, D = np.empty(m), np.empty(m), np.empty((m, 2, 2))
        gd, sd = np.empty(m), np.empty(m)
        flags, failed, lin = (np.empty(m, dtype=np.uint8), np.empty(m, dtype=bool),
                              np.empty(m, dtype=bool))
        nb, tb, res = np.empty(m, dtype=np.int8), np.empty(m, dtype=np.int8), np.empty((m, 6))
        moduli = law.linear_moduli()
        E_lin, G_lin = (float(moduli[0]), float(moduli[1])) if moduli is not None else (
            np.nan, np.nan)
        f = np.ascontiguousarray
        elastoplastic_jit.bonds(
            f(U, dtype=float), tp.pdofs, float(law.l_n), float(law.l_t), idx,
            f(st["eps_n_p"]), f(st["eps_t_p"]), f(st["alpha_c"]), f(st["alpha_tn"]),
            f(st["alpha_s"]), f(st["bonded"]), f(broken0), law._jit_params,
            law.apex == "break", E_lin, G_lin, tp.weights, tp.dg, tp.ds, gd, sd, sigma_n,
            tau, D, flags, failed, nb, tb, lin, res, trial["eps_t_p"], trial["eps_n_p"],
            trial["alpha_c"], trial["alpha_tn"], trial["alpha_s"], trial["broken"],
            trial["eps_t"], rc is not None, _NO_RC if rc is None else rc)
        if self.freeze_breakage:
            self.broke_in_step[idx] |= trial["broken"][idx] > 0
        return LawResult(sigma_n, tau, D, _PairState(trial, idx), flags, failed), res, gd, sd, lin

    def _tied_fused(self, tp, U, trial, rc=None):
        """:meth:`_bonds_fused` for a glued interface
        (:func:`~fem_contact.kernels.elastoplastic_jit.tied`): measured on the platens of
        the 1250-disk specimen (150 slave nodes each), ~0.2 ms of numpy calls per
        evaluation whatever their size."""
        law, idx = self.law, tp.idx
        m = len(idx)
        sigma_n, tau, D = np.empty(m), np.empty(m), np.empty((m, 2, 2))
        gd, sd, res = np.empty(m), np.empty(m), np.empty((m, 6))
        flags, lin = np.empty(m, dtype=np.uint8), np.empty(m, dtype=bool)
        elastoplastic_jit.tied(
            np.ascontiguousarray(U, dtype=float), tp.pdofs, float(law.l_n), float(law.l_t),
            idx, np.ascontiguousarray(self.state["bonded"]), float(law.E_n), float(law.E_t),
            tp.weights, tp.dg, tp.ds, gd, sd, sigma_n, tau, D, flags, lin, res,
            trial["eps_t"], trial["eps_t_p"], rc is not None, _NO_RC if rc is None else rc)
        return (LawResult(sigma_n, tau, D, _PairState(trial, idx), flags,
                          np.zeros(m, dtype=bool)), res, gd, sd, lin)

    def _assemble_pieces(self, p_sl, pdofs, kin, out, tangent):
        """``modified`` variant: distribute each node's contact force over its pieces.

        Per slave node in contact (its pair on the closest segment gives sigma_n, tau, n, t):
        ``F = -sigma_n n + tau t``; a piece (weight w, segment k, centroid xi_c) adds
        ``w F`` to the slave node and ``-w (1 - xi_c) F``, ``-w xi_c F`` to the nodes of k.
        The tangent is the exact derivative of that with the pieces frozen for the step.
        """
        S = len(self.slaves)
        pair_of = -np.ones(S, dtype=np.int64)
        pair_of[p_sl] = np.arange(len(p_sl))
        q_sl, q_k, q_w, q_xc = self._pieces
        sel = pair_of[q_sl] >= 0
        q_sl, q_k, q_w, q_xc = q_sl[sel], q_k[sel], q_w[sel], q_xc[sel]
        q_pair = pair_of[q_sl]
        nrm, tng = kin.normal[q_pair], kin.tangent[q_pair]
        sig, tau = out.sigma_n[q_pair], out.tau[q_pair]
        F = -sig[:, None] * nrm + tau[:, None] * tng  # (q, 2)
        b = np.stack([np.ones_like(q_xc), -(1.0 - q_xc), -q_xc], axis=1)  # (q, 3)
        qdofs = np.concatenate(
            [self.dofs[self.slaves[q_sl]], self.dofs[self.segments[q_k, 0]],
             self.dofs[self.segments[q_k, 1]]], axis=1)  # (q, 6)
        res = (q_w[:, None, None] * b[:, :, None] * F[:, None, :]).reshape(-1, 6)
        rows = qdofs.reshape(-1)
        vals = res.reshape(-1)
        if not tangent:
            return rows, vals, None, None, None
        law = self.law
        D = out.D[q_pair]
        deps_n = -kin.dg[q_pair] / law.l_n
        deps_t = kin.ds[q_pair] / law.l_t
        dsig = D[:, 0, 0, None] * deps_n + D[:, 0, 1, None] * deps_t  # (q, 6)
        dtau = D[:, 1, 0, None] * deps_n + D[:, 1, 1, None] * deps_t
        # dt/du = (I - t t^T)/l [0, -I, I];  dn/du = R dt/du
        P = (np.eye(2)[None] - np.einsum("qi,qj->qij", tng, tng))
        P = P / kin.length[q_pair][:, None, None]
        dt = np.concatenate([np.zeros_like(P), -P, P], axis=2)  # (q, 2, 6)
        if kin.fixed is not None:
            dt[kin.fixed[q_pair]] = 0.0  # bond frames do not rotate
        dn = np.einsum("ij,qjk->qik", nts._R, dt)
        dF = (-np.einsum("qi,qj->qij", nrm, dsig) - sig[:, None, None] * dn
              + np.einsum("qi,qj->qij", tng, dtau) + tau[:, None, None] * dt)  # (q, 2, 6)
        Kq = (q_w[:, None, None, None] * b[:, :, None, None] * dF[:, None, :, :]).reshape(-1, 6, 6)
        cols = pdofs[q_pair]  # the primary pair's DOFs
        K_rows = np.repeat(qdofs, 6, axis=1).reshape(-1)
        K_cols = np.tile(cols, (1, 6)).reshape(-1)
        return rows, vals, K_rows, K_cols, Kq.reshape(-1)

    # ------------------------------------------------------------------ output
    def point_data(self, U):
        """Per slave node in contact at the last evaluation: arrays for output."""
        ev = self.last
        if ev is None or ev.law is None:
            return None
        sl = ev.pair_slave
        out, kin = ev.law, ev.kin
        w = self.weights[sl]
        force = w[:, None] * (out.sigma_n[:, None] * kin.normal - out.tau[:, None] * kin.tangent)
        return {
            "slave": sl,
            "x": self._current(U, self.slaves[sl]),
            "gap": kin.g,
            "sigma_n": out.sigma_n,
            "tau": out.tau,
            "force": force,  # force exerted ON the slave node [N]
            "flags": out.flags,
            "state": {k: v[sl] for k, v in self._trial_state.items()},
        }


def _order_chains(segments):
    """Order segments into chains following ``end node -> start node``.

    Returns ``order`` (M,) (each chain's segments consecutive, in order), ``chain_id`` (M,)
    per segment, and ``closed`` (n_chains,) bool. Setup only (a walk over the segments).
    """
    M = len(segments)
    # compact node numbers: the keys of grouped segments (node + group x table size) are
    # sparse, a table over their range would be n_groups times the node table (measured:
    # 1.2 GB and 1.4 s for the 1250 condensed disks)
    _, segments = np.unique(segments, return_inverse=True)
    segments = segments.reshape(M, 2)
    nmax = int(segments.max()) + 1
    start_of = -np.ones(nmax, dtype=np.int64)
    start_of[segments[:, 0]] = np.arange(M)
    nxt = start_of[segments[:, 1]]
    has_prev = np.zeros(M, dtype=bool)
    has_prev[nxt[nxt >= 0]] = True
    heads = np.nonzero(~has_prev)[0].tolist()
    order, chain_id, closed = [], np.empty(M, dtype=np.int64), []
    seen = np.zeros(M, dtype=bool)
    c = 0
    h = 0  # next head
    first = 0  # every segment before it is seen (closed chains: the next unseen one)
    while True:
        if h < len(heads):
            k = heads[h]
            h += 1
            is_closed = False
        else:
            while first < M and seen[first]:
                first += 1
            if first == M:
                break
            k = first
            is_closed = True
        while k >= 0 and not seen[k]:
            seen[k] = True
            order.append(k)
            chain_id[k] = c
            k = nxt[k]
        closed.append(is_closed)
        c += 1
    return np.asarray(order, dtype=np.int64), chain_id, np.asarray(closed, dtype=bool)
