"""Wire a validated case into a scene: meshes, bodies, platens, contacts, loading.

This is the only place that knows both the case's structure and the model's classes.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from fem_contact.errors import CaseError
from fem_contact.kernels.laws import (
    FLAG_YIELD_N,
    CoulombPenalty,
    FrictionlessPenalty,
    TiedPenalty,
)
from fem_contact.kernels.newton import NewtonOptions
from fem_contact.model import meshing
from fem_contact.model.bodies import ElasticBody
from fem_contact.model.mesh_io import load_mesh, require_boundaries, translated
from fem_contact.model.scene import Platen, Prescribed, Scene
from fem_contact.orchestration.stepping import PathOptions, StepOptions

log = logging.getLogger(__name__)


class Amplitude:
    """Piecewise-linear amplitude from (t, f) pairs; constant beyond the last pair."""

    def __init__(self, pairs):
        arr = np.asarray(pairs, dtype=float)
        self.t, self.f = arr[:, 0], arr[:, 1]

    def __call__(self, t: float) -> float:
        return float(np.interp(t, self.t, self.f))


@dataclass
class Built:
    scene: Scene
    prescribed: list[Prescribed]
    newton: NewtonOptions
    steps: StepOptions
    groups: dict  # name -> dofs (k, 2) of x/y, for history columns
    contacts: dict  # contact name -> list of interfaces (passes)
    materials: dict  # body name -> (E, nu)
    loads: list  # force-controlled DOFs: Prescribed(dofs, reference force, amplitude)


def mesh_cache_dir(case) -> Path:
    """Where generated meshes are cached (see docs/case_reference.md, model.mesh_cache)."""
    if case.model.mesh_cache:
        return (case.base_dir / case.model.mesh_cache).resolve()
    env = os.environ.get("FEM_CONTACT_MESH_CACHE")
    if env:
        return Path(env)
    # the case's folder, or up to two above it (cases/hard/X.toml finds meshes/ too)
    for d in (case.base_dir, *list(case.base_dir.parents)[:2]):
        if (d / "meshes").is_dir():
            return d / "meshes" / "cache"
    return Path.home() / ".cache" / "fem_contact" / "meshes"


def _make_mesh(b, cache):
    """Generated (gmsh) mesh of a disk or block body: (mesh, offset, path)."""
    if b.type == "disk":
        c = np.asarray(b.center, dtype=float)
        ref = [meshing.Refine(tuple(np.asarray(r.point) - c), r.h, r.radius, r.growth)
               for r in b.refine]
        arcs = [meshing.Arc(a.name, a.start, a.end) for a in b.arcs]
        path = meshing.disk_mesh(b.radius, b.h, arcs=arcs, refine=ref, order=b.order,
                                 cache_dir=cache)
        return load_mesh(path), c, path
    o = np.asarray(b.origin, dtype=float)
    ref = [meshing.Refine(tuple(np.asarray(r.point) - o), r.h, r.radius, r.growth)
           for r in b.refine]
    path = meshing.block_mesh(b.width, b.height, b.h, refine=ref, order=b.order, cache_dir=cache)
    return load_mesh(path), o, path


def make_law(spec, key):
    if spec.type == "frictionless":
        return FrictionlessPenalty(E_n=spec.E_n)
    if spec.type == "coulomb":
        return CoulombPenalty(E_n=spec.E_n, E_t=spec.E_t, mu=spec.mu)
    if spec.type == "tied":
        return TiedPenalty(E_n=spec.E_n, E_t=spec.E_t)
    try:
        from fem_contact.kernels.elastoplastic import law_from_config
    except ImportError as exc:  # pragma: no cover
        raise CaseError("the elastoplastic law is not available", key=key) from exc
    return law_from_config(spec)


def build(case) -> Built:
    cache = mesh_cache_dir(case)
    t = case.model.thickness
    scene = Scene()
    materials = {}
    meshes: dict[Path, object] = {}
    assemblies = {}
    for name, b in case.bodies.items():
        key = f"bodies.{name}"
        if b.type == "assembly":
            group, packing = _make_assembly(case, name, b, cache)
            assemblies[name] = (group, packing)
            materials[name] = (case.materials[b.material].E, case.materials[b.material].nu)
            scene.bodies.append(group)
            scene.body_names.append(name)
            continue
        if b.type == "mesh":
            path = (case.base_dir / b.file).resolve()
            mesh = meshes.get(path) or load_mesh(path)
            offset = np.asarray(b.offset, dtype=float)
        else:
            mesh, offset, path = _make_mesh(b, cache)
        meshes[path] = mesh
        names = {d.boundary for d in b.dirichlet}
        for c in case.contacts.values():
            for ref in (c.slave_ref, c.master_ref):
                if ref.kind == "body" and ref.name == name:
                    names.add(ref.boundary)
        require_boundaries(mesh, sorted(names), path)
        mat = case.materials[b.material]
        body = ElasticBody(translated(mesh, offset) if np.any(offset) else mesh, mat.E, mat.nu,
                           thickness=t, order=b.order, name=name)
        materials[name] = (mat.E, mat.nu)
        scene.bodies.append(body)
        scene.body_names.append(name)
        log.info("%s: %d nodes, %d elements (P%d), mesh %s", key, body.n_nodes,
                 body.n_elements, b.order, path.name)
    for name, p in case.platens.items():
        scene.platens.append(Platen(name, tuple(p.point), tuple(p.unit_normal), p.length))
    scene.finalise()

    amps = {k: Amplitude(v) for k, v in case.loading.amplitudes.items()}
    prescribed, groups = [], {}
    for name, b in case.bodies.items():
        if name in assemblies:
            continue
        body = scene.bodies[scene.body_index(name)]
        base = scene.body_offset[scene.body_index(name)]
        for i, d in enumerate(b.dirichlet):
            gname = f"{name}.{d.boundary}"
            nodes = body.boundary_nodes(d.boundary)
            gd = base + np.stack([2 * nodes, 2 * nodes + 1], axis=1)
            groups[gname] = gd
            for comp, val in ((0, d.ux), (1, d.uy)):
                if val is None:
                    continue
                prescribed.append(Prescribed(f"{gname}[{i}].{'xy'[comp]}", gd[:, comp],
                                             np.full(len(nodes), float(val)),
                                             amps.get(d.amplitude)))
    loads = []
    for name, p in case.platens.items():
        pd = scene.platen_dofs(name)
        groups[name] = pd.reshape(1, 2)
        for comp in (0, 1):
            kind, val, amp = p.control(comp)
            entry = Prescribed(f"{name}.{'xy'[comp]}", pd[comp:comp + 1], np.array([val]),
                               amps.get(amp) if amp else None)
            (loads if kind == "force" else prescribed).append(entry)

    contacts = {}
    for name, (group, packing) in assemblies.items():
        contacts[f"{name}.contacts"] = [_assembly_pairs(case, scene, name, group, packing)]
    for cname, c in case.contacts.items():
        law = make_law(case.laws[c.law], f"laws.{c.law}")
        s, m = c.slave_ref, c.master_ref
        if s.name in assemblies:
            contacts[cname] = [_assembly_platen(case, scene, cname, c, law, *assemblies[s.name])]
            continue
        master = m.name if m.kind == "platen" else (m.name, m.boundary)
        if c.algorithm == "two_pass" and m.kind == "body":
            passes = [
                scene.add_contact(f"{cname}:1", law, (s.name, s.boundary), master,
                                  algorithm="one_pass", weight=0.5,
                                  search_distance=c.search_distance),
                scene.add_contact(f"{cname}:2", law, master, (s.name, s.boundary),
                                  algorithm="one_pass", weight=0.5,
                                  search_distance=c.search_distance),
            ]
        else:
            alg = "one_pass" if c.algorithm == "two_pass" else c.algorithm
            passes = [scene.add_contact(cname, law, (s.name, s.boundary), master,
                                        algorithm=alg, search_distance=c.search_distance)]
        if c.bond is not None:
            for p in passes:
                _bond(case, scene, p, c.bond, f"contacts.{cname}.bond")
        contacts[cname] = passes

    sv, ld = case.solver, case.loading
    if sv.linear_solver == "two_level" and not any(
            getattr(b, "model", None) == "condensed" for b in scene.bodies):
        raise CaseError("'two_level' needs condensed disks (an assembly with model = "
                        "'condensed'); use 'auto'", key="solver.linear_solver")
    if sv.linear_solver in ("pardiso", "umfpack"):
        from fem_contact.kernels.newton import DirectSolver, LinearSolverUnavailable

        try:
            DirectSolver(sv.linear_solver)
        except LinearSolverUnavailable as exc:
            raise CaseError(str(exc), key="solver.linear_solver") from exc
    nopts = NewtonOptions(max_iterations=sv.max_iterations, rtol=sv.rtol, atol=sv.atol,
                          etol=sv.etol, line_search=sv.line_search, ls_stall=sv.ls_stall,
                          ls_giveup=sv.ls_giveup, low_rank=sv.low_rank_updates,
                          linear_solver=sv.linear_solver)
    bps = sorted({float(tt) for pairs in ld.amplitudes.values() for tt, _ in pairs})
    path = None
    if sv.path is not None:
        ctrl = (_control_vector(case, scene, groups, contacts, sv.path.control)
                if sv.path.control else None)
        path = PathOptions(method=sv.path.method, control=ctrl, step=sv.path.step,
                           max_steps=sv.path.max_steps,
                           max_new_yielding=sv.path.max_new_yielding or None)
    sopts = StepOptions(end_time=ld.end_time, dt0=ld.end_time / ld.steps, dt_min=ld.min_step,
                        dt_max=ld.max_step, growth=sv.growth,
                        easy_iterations=sv.easy_iterations, max_cutbacks=sv.max_cutbacks,
                        breakpoints=tuple(b for b in bps if 0 < b < ld.end_time),
                        path=path, predictor=sv.predictor, jump_tolerance=sv.jump_tolerance,
                        jump_refinements=sv.jump_refinements, cycle_accept=sv.cycle_accept)
    # bodies that nothing holds at the start: no Dirichlet condition and no bond
    bonded_bodies = set(assemblies)  # held by their contacts; springs on a whole
    # assembly's extreme nodes would not be on its disks' rigid modes
    for cname, passes in contacts.items():
        if cname not in case.contacts:
            continue
        if any(p.bonded.any() for p in passes):
            c = case.contacts[cname]
            bonded_bodies |= {r.name for r in (c.slave_ref, c.master_ref) if r.kind == "body"}
    floating = [n for n, b in case.bodies.items() if not b.dirichlet and n not in bonded_bodies]
    if floating and sv.stabilisation > 0:
        log.info("bodies without Dirichlet conditions (%s): stabilising springs %.1e K_ii",
                 ", ".join(floating), sv.stabilisation)
        scene.stabilise(floating, sv.stabilisation)
    return Built(scene, prescribed, nopts, sopts, groups, contacts, materials, loads)


def _lattice(b, key="bodies"):
    """The packing of an assembly body (seeded jitter applied) and its contact directions
    (None for a random packing: any direction). ``key``: the body's, for errors."""
    from fem_contact.model import packing as pk

    if b.packing == "random":
        try:
            p = pk.random_packing(b.width, b.height, b.radii, b.fractions, seed=b.seed,
                                  origin=b.origin)
        except ValueError as exc:
            raise CaseError(f"random packing: {exc}", key=key) from exc
        return p, None
    if b.packing == "square":
        p = pk.square_lattice(b.nx, b.ny, b.radius, b.origin)
        dirs = np.deg2rad([0.0, 90.0, 180.0, 270.0])
    else:
        p = pk.hex_lattice(b.nx, b.ny, b.radius, b.origin)
        dirs = np.deg2rad([0.0, 60.0, 90.0, 120.0, 180.0, 240.0, 270.0, 300.0])
    if b.jitter > 0:
        p = pk.jitter(p, b.jitter, b.seed)
    return p, dirs


def _template_refine(R, dirs, hc, h, rr):
    """Refinement points of a template disk of radius R: at the contact directions, or
    (``dirs`` None) all along the boundary, points at most ``rr`` apart, each refined to
    ``hc`` within ``rr``."""
    if not hc < h:
        return []
    if dirs is None:
        m = max(8, int(np.ceil(2 * np.pi * R / rr)))
        dirs = 2 * np.pi * np.arange(m) / m
    return [meshing.Refine((R * np.cos(a), R * np.sin(a)), hc, rr, max(h, 0.5 * R))
            for a in dirs]


def _make_assembly(case, name, b, cache):
    """The template disk(s) (meshed once per size class, refined at the contact
    directions, or along the boundary for random packings) and the group."""
    from fem_contact.model.assembly import DiskGroup, DiskTemplate

    packing, dirs = _lattice(b, f"bodies.{name}")
    mat = case.materials[b.material]
    hc = b.h_contact or b.h
    if b.packing == "random":
        # one template per class present (a class of fraction 0 is not meshed)
        present, classes = np.unique(packing.classes, return_inverse=True)
        radii = np.asarray(b.radii, dtype=float)[present]
        classes = classes.astype(np.int64)
        r_min = float(radii.min())
        # the same angle on every class: a bond covers at most radius_factor rad of
        # either disk (its half-width is radius_factor * min(R_i, R_j)); config checks the
        # window against the closest two neighbours can be (no node in two windows)
        windows = np.full(len(radii), np.deg2rad(b.window))
        rr = b.refine_radius or 0.25 * r_min
    else:
        radii = np.array([float(packing.radii[0])])
        classes = None
        windows = np.array([np.deg2rad(b.window)])
        rr = b.refine_radius or 0.25 * radii[0]
    templates, paths = [], []
    for k, R in enumerate(radii):  # once per size class
        ref = _template_refine(R, dirs, hc, b.h, rr)
        path = meshing.disk_mesh(R, b.h, refine=ref, order=b.order, cache_dir=cache)
        body = ElasticBody(load_mesh(path), mat.E, mat.nu, thickness=case.model.thickness,
                           order=b.order, name=f"{name}[template {k}]" if len(radii) > 1
                           else f"{name}[template]")
        templates.append(DiskTemplate(body, R, directions=dirs, window=windows[k]))
        paths.append(path)
    group = DiskGroup(templates if len(templates) > 1 else templates[0], packing.centres,
                      model=b.model, name=name, classes=classes)
    for k, tk in enumerate(templates):
        log.info("bodies.%s: %s packing, class %d: R = %.4g m, %d disks (%s), template %d "
                 "nodes (%d in contact windows), mesh %s", name, b.packing, k, tk.radius,
                 int(np.sum(group.classes == k)), b.model, tk.body.n_nodes,
                 len(tk.retained_ring), paths[k].name)
    log.info("bodies.%s: %d disks, %d unknowns", name, packing.n, group.n_dofs)
    return group, packing


def _assembly_pairs(case, scene, name, group, packing):
    from fem_contact.model.assembly import pair_contacts
    from fem_contact.model.packing import strength_scatter

    b = case.bodies[name]
    c = b.contact
    law = make_law(case.laws[c.law], f"laws.{c.law}")
    R = float(packing.radii.min())  # lattices: the radius; random packings: the smallest
    tol = max(c.bond.tolerance if c.bond else 0.0, 4 * b.jitter, 0.05 * R)
    pairs = packing.contacts(tol)
    if not len(pairs):
        raise CaseError("no two disks of the assembly are within reach of each other",
                        key=f"bodies.{name}")
    scale = strength_scatter(len(pairs), c.bond_scatter, b.seed + 1) if c.bond else None
    iface = pair_contacts(f"{name}.contacts", group, int(scene.node_offset[scene.body_index(
        name)]), scene.X, scene.dofs, pairs, law, algorithm=c.algorithm,
        bond=None if c.bond is None else (c.bond.radius_factor, c.bond.tolerance),
        bond_scale=scale, search_distance=c.search_distance or 0.25 * R,
        moments=c.bond is not None and c.bond.weights == "moments")
    scene.interfaces.append(iface)
    log.info("bodies.%s: %d contact pairs, %d bonded, %d slave nodes", name, len(pairs),
             getattr(iface, "n_bonds", 0), len(iface.slaves))
    return iface


def _assembly_platen(case, scene, cname, c, law, group, packing):
    """Disks on one side of an assembly against a platen (``<assembly>.bottom`` etc.)."""
    from fem_contact.model.assembly import platen_contacts

    b = case.bodies[c.slave_ref.name]
    side = c.slave_ref.boundary
    C, r = packing.centres, packing.radii
    xmin, xmax, ymin, ymax = packing.bbox()
    R = float(r.min())
    slack = 4 * b.jitter + 1e-6 * R
    # a random packing's top is rough (docs/assemblies.md): its top boundary is the disks
    # whose top is within the smallest radius of the highest one (none of them is under a
    # neighbour); which of them are bonded is the contact's bond tolerance's choice
    top_slack = R if b.packing == "random" else slack
    edge = {"bottom": C[:, 1] - r <= ymin + slack, "top": C[:, 1] + r >= ymax - top_slack,
            "left": C[:, 0] - r <= xmin + slack, "right": C[:, 0] + r >= xmax - slack}[side]
    disks = np.nonzero(edge)[0]
    p = case.platens[c.master_ref.name]
    iface = platen_contacts(cname, group, int(scene.node_offset[scene.body_index(b_name :=
                            c.slave_ref.name)]), scene.X, scene.dofs,
                            [(scene.platen_node[c.master_ref.name], p.unit_normal, disks)], law,
                            algorithm="one_pass" if c.algorithm == "two_pass" else c.algorithm,
                            bond=None if c.bond is None else (c.bond.radius_factor,
                                                              c.bond.tolerance),
                            search_distance=c.search_distance or 0.25 * R,
                            moments=c.bond is not None and c.bond.weights == "moments")
    g = iface.initial_gaps()
    if c.bond is not None and not iface.bonded.any():
        raise CaseError(f"no disk of {c.slave} touches platen {c.master_ref.name!r} at the "
                        f"start (smallest gap {g.min():.3g} m > tolerance "
                        f"{c.bond.tolerance:g} m)", key=f"contacts.{cname}.bond")
    if g.min() > iface.search_distance:
        log.warning("contacts.%s: platen %s is %.3g m from the nearest disk of %s", cname,
                    c.master_ref.name, g.min(), c.slave)
    scene.interfaces.append(iface)
    log.info("contacts.%s: %d disks of %s.%s against platen %s (%d bonded nodes)", cname,
             len(disks), b_name, side, c.master_ref.name, int(iface.bonded.sum()))
    return iface


EXHAUSTED = 0.25


def _softening_set(passes, intact):
    """The intact bond nodes yielding in the normal direction at the step start and still
    carrying load (above ``EXHAUSTED`` of the largest normal stress: a bond softened to
    nothing no longer responds to the loading, and controlling it stalls); when there are
    none, the nodes of the one bond holding the largest normal stress magnitude (the next
    to yield). Not a band of the most loaded bonds: bonds in series controlled together
    soften together, an equilibrium path, but not the stable one (measured on a column of
    50 disks: seven bonds softened in unison and the snap-back was lost).

    "At the step start" is the last evaluation: the converged state's on a first attempt
    (its ``step_sigma_n`` after a resume), and on a retry the failed attempt's last iterate,
    which has seen the bonds this step makes yield. Measured on the 1250-disk rigid
    compression: the converged state's set on retries too reaches 0.117 MPa past the peak
    in 520 path steps instead of 240 (the same plateaus of the curve)."""
    stress = []
    for p, m in zip(passes, intact, strict=True):
        ev = p.last
        if ev is None:  # a run resumed from a checkpoint: the committed evaluation's
            s_ = p.step_sigma_n.copy()
        else:
            s_ = np.zeros(len(p.slaves))
            if ev.law is not None and len(ev.pair_slave):
                s_[ev.pair_slave] = np.abs(ev.law.sigma_n)
        s_[~m] = 0.0
        stress.append(s_)
    smax = max((float(s_.max()) for s_ in stress if len(s_)), default=0.0)
    if smax <= 0.0:
        return intact
    yielding = [m & ((p._last_flags & FLAG_YIELD_N) > 0) & (s_ > EXHAUSTED * smax)
                for p, m, s_ in zip(passes, intact, stress, strict=True)]
    if any(y.any() for y in yielding):
        return yielding
    k = int(np.argmax([s_.max() if len(s_) else 0.0 for s_ in stress]))
    i = int(np.argmax(stress[k]))
    out = [np.zeros(len(p.slaves), dtype=bool) for p in passes]
    bid = getattr(passes[k], "bond_id", None)
    out[k] = intact[k] & (bid == bid[i]) if bid is not None else intact[k].copy()
    return out


def _add_opening(scene, c, passes, coef, key, which="opening"):
    """Add ``coef`` times the mean normal opening of a contact's bonds to ``c``: the
    area-weighted mean over bonded slave nodes of (u_s - u_m(xi_0)) . n_b, linear in U (the
    bond frame is fixed), like a crack-mouth opening in fracture tests.

    ``which = "opening"``: the bonds still intact at the step start. ``"softening"``: the
    bonds whose normal law is yielding at the step start (the localising ones), else the
    intact ones: in compression nothing breaks, and the mean over all bonds snaps back with
    the specimen (the yielding row closes while the others unload)."""
    if passes is None or not any(p.bonded.any() for p in passes):
        raise CaseError(f"an {which} control needs a bonded contact (<contact>.{which})",
                        key=key)
    # the bonds still intact at the start of the step, while there are any: the opening of
    # already broken bonds can also grow by rigid rotation while the intact part unloads
    # elastically, so it would not pick out the failure process (measured: the tension
    # snap-back stalls at 15 of 21 broken nodes with it)
    intact = [p.bonded & (p.state["broken"] == 0) if "broken" in p.state else p.bonded
              for p in passes]
    if not any(m.any() for m in intact):
        intact = [p.bonded for p in passes]
    if which == "softening":
        intact = _softening_set(passes, intact)
    wsum = sum(float(p.weights[m].sum()) for p, m in zip(passes, intact, strict=True))
    ct = np.zeros(scene.n_table_dofs)
    for p, m in zip(passes, intact, strict=True):
        ib = np.nonzero(m)[0]
        if not len(ib):
            continue
        w = coef * p.weights[ib] / wsum
        nb, xi0 = p.bond_n[ib], p.bond_xi0[ib]
        seg = p.segments[p.seg_bond[ib]]
        for nodes, f in ((p.slaves[ib], np.ones_like(xi0)), (seg[:, 0], -(1 - xi0)),
                         (seg[:, 1], -xi0)):
            for j in (0, 1):
                np.add.at(ct, p.dofs[nodes, j], w * f * nb[:, j])
    c += scene.to_unknowns(ct)


def _control_vector(case, scene, groups, contacts, control):
    """``() -> (n_dofs,)`` coefficients of ``solver.path.control`` at the current state:
    each column is the mean of a group's (Dirichlet boundary or platen) or of any body
    boundary's x or y displacement, or ``<contact>.opening``, the mean opening of a bonded
    contact's intact bonds. Checked once here (errors name the key)."""
    _control_at(case, scene, groups, contacts, control)
    return lambda: _control_at(case, scene, groups, contacts, control)


def _control_at(case, scene, groups, contacts, control):
    c = np.zeros(scene.n_dofs)
    for col, coef in control.items():
        key = f"solver.path.control.{col}"
        name, comp = col.rsplit(".", 1)
        j = 0 if comp == "ux" else 1
        if comp in ("opening", "softening"):
            _add_opening(scene, c, contacts.get(name), float(coef), key, comp)
            continue
        if name in groups:
            dofs = groups[name][:, j]
        else:
            body, _, bnd = name.partition(".")
            if body not in case.bodies or not bnd:
                raise CaseError(f"{col!r} is neither a history group ({', '.join(groups)}) "
                                "nor <body>.<boundary>.ux|uy", key=key)
            b = scene.bodies[scene.body_index(body)]
            try:
                nodes = b.boundary_nodes(bnd)
            except (KeyError, ValueError, CaseError) as exc:
                raise CaseError(f"body {body!r} has no boundary {bnd!r}", key=key) from exc
            dofs = scene.body_offset[scene.body_index(body)] + 2 * nodes + j
        dofs = np.unique(dofs)
        np.add.at(c, dofs, float(coef) / len(dofs))
    return c


def _contact_points(Xs, g, seeds, radius):
    """One centre per cluster of seeds: the seed of smallest gap, clusters taken greedily
    (seeds within ``radius`` of a chosen centre belong to it)."""
    idx = np.nonzero(seeds)[0]
    idx = idx[np.argsort(g[idx])]
    centres = []
    left = np.ones(len(idx), dtype=bool)
    while left.any():
        i = idx[np.argmax(left)]
        centres.append(Xs[i])
        left &= np.linalg.norm(Xs[idx] - Xs[i], axis=1) > radius
    return np.array(centres)


def _bond(case, scene, iface, bond, key):
    """Bond seeds (initial gap <= tolerance) and, for disk slaves, every slave node within
    ``radius_factor * R`` of a seed: the bond's extent is geometric, not a mesh property."""
    if bond.weights == "moments":
        raise CaseError("bond weights \"moments\" are for the bonds of assemblies (disk-disk "
                        "and disk-platen); this contact's bond has tributary weights",
                        key=f"{key}.weights")
    g = iface.initial_gaps()
    seeds = g <= bond.tolerance
    if not seeds.any():
        raise CaseError(f"no slave node of contact {iface.name!r} is closed at the start "
                        f"(smallest gap {g.min():.3g} m > tolerance {bond.tolerance:g} m)",
                        key=key)
    body_name = scene.body_names[int(np.searchsorted(scene.node_offset, iface.slaves[0],
                                                     side="right") - 1)]
    b = case.bodies[body_name]
    bonded = seeds.copy()
    if b.type == "disk":
        # the bond is centred on the initial contact point (the node of smallest gap; for
        # seeds in several separate places, the nearest such point). Each node's tributary
        # length [d - L/2, d + L/2] (d: distance to the centre) is cut at the bond radius
        # lambda R; a node partly inside carries that fraction of its area, so the bonded
        # area is 2 lambda R t whatever the mesh
        Xs = iface.X[iface.slaves]
        centres = _contact_points(Xs, g, seeds, bond.radius_factor * b.radius)
        dist, _ = cKDTree(centres).query(Xs, k=1)
        L = iface.weights / case.model.thickness
        lam_r = bond.radius_factor * b.radius
        frac = np.clip((lam_r - (dist - 0.5 * L)) / L, 0.0, 1.0)
        frac[seeds] = 1.0
        bonded = frac > 0.0
        iface.weights = np.where(bonded, iface.weights * frac, iface.weights)
    iface.set_bonds(bonded)
