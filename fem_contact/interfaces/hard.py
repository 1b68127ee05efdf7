"""The hard cases of issue 4 (``cases/hard/*.toml``): variants, outcome checks, ``bench hard``.

Each case file states in its header what it tests and the expected outcome. This module
knows, per case file (by its stem), the variants to run (``--set`` overrides: the penalty
sweep's seven-plus decades, the two stiffness limits, ...) and a check that turns one run's
output folder into numbers and a one-line verdict. ``tests/test_hard_cases.py`` asserts on
the numbers (its own thresholds, the ones the headers state); ``fem-contact bench hard``
prints them as a Markdown table. A case file without an entry here is run once and judged
by its summary status alone, so new files under ``cases/hard/`` are benched without code.

Runs go through :func:`fem_contact.interfaces.runner.run_case` in-process, into folders the
caller gives (the bench uses a temporary directory).
"""

from __future__ import annotations

import logging
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

HARD_DIR = Path(__file__).resolve().parents[2] / "cases" / "hard"

#: the penalty sweep's values [Pa/m]: 1e12 (400 x softer than the bodies' E*/a) to 1e20
PENALTY_SWEEP = tuple(10.0**k for k in range(12, 21))
#: beyond the sweep: converges, but only after cut-backs (see tests/test_hard_cases.py)
PENALTY_EXTREME = (1e21,)
#: the range where the bodies govern and max|gap| E_n must be constant
PENALTY_BODY_RANGE = 1e16


@dataclass(frozen=True)
class Variant:
    """One run of a hard case: the file's stem, a label, and ``--set`` overrides."""

    case: str
    label: str
    overrides: tuple[str, ...] = ()
    drop: tuple[str, ...] = ()  # dotted keys removed from the case (e.g. "solver.path")

    @property
    def path(self) -> Path:
        return HARD_DIR / f"{self.case}.toml"


def _sweep(values, tag=""):
    return [Variant("penalty_sweep", f"penalty_sweep E_n={e:.0e}{tag}", (f"laws.pen.E_n={e:g}",))
            for e in values]


VARIANTS: dict[str, list[Variant]] = {
    "penalty_sweep": _sweep(PENALTY_SWEEP) + _sweep(PENALTY_EXTREME, " (extreme)"),
    "stiffness_contrast": [
        Variant("stiffness_contrast", "stiffness_contrast contact 1e4 x stiffer"),
        Variant("stiffness_contrast", "stiffness_contrast contact 1e4 x softer",
                ("laws.pen.E_n=2.1e9",)),
    ],
    "snapback_tension": [
        Variant("snapback_tension", "snapback_tension (indirect: bond opening)"),
        Variant("snapback_tension", "snapback_tension (arc length)",
                ('solver.path={method="arc_length"}',)),
        Variant("snapback_tension", "snapback_tension (displacement control)",
                drop=("solver.path",)),
    ],
    "floating_disk": [
        Variant("floating_disk", "floating_disk (stabilised)"),
        Variant("floating_disk", "floating_disk (solver.stabilisation = 0)",
                ("solver.stabilisation=0",)),
    ],
    "bond_break_many": [
        Variant("bond_break_many", "bond_break_many (c > sigma_t: tensile break)"),
        Variant("bond_break_many", "bond_break_many (paper's c = 1 MPa < sigma_t)",
                ("laws.brittle.c=1e6",)),
    ],
}


def variants(names=None) -> list[Variant]:
    """Every variant of every ``cases/hard/*.toml`` (or of the stems in ``names``)."""
    out = []
    for path in sorted(HARD_DIR.glob("*.toml")):
        if names and path.stem not in names:
            continue
        out.extend(VARIANTS.get(path.stem, [Variant(path.stem, path.stem)]))
    return out


# ------------------------------------------------------------------------------------ runs


@dataclass
class HardRun:
    """One finished run: the validated case, its output folder and summary."""

    variant: Variant
    case: object
    out: Path
    summary: dict
    code: int
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def history(self) -> dict[str, np.ndarray]:
        from fem_contact.interfaces.output import read_history

        if "history" not in self._cache:
            self._cache["history"] = read_history(self.out / "history.csv")
        return self._cache["history"]

    @property
    def newton(self) -> dict[str, np.ndarray]:
        from fem_contact.interfaces.output import read_history

        if "newton" not in self._cache:
            self._cache["newton"] = read_history(self.out / "newton.csv")
        return self._cache["newton"]

    def contact_steps(self) -> list[int]:
        """Steps with a ``vtk/contacts_<step>.vtu`` file, in order."""
        return sorted(int(p.stem.rsplit("_", 1)[1])
                      for p in (self.out / "vtk").glob("contacts_*.vtu"))

    def contacts(self, step: int | None = None) -> dict[str, np.ndarray]:
        """Contact point data of a step (default: the last one written)."""
        import meshio

        if step is None:
            step = self.contact_steps()[-1]
        m = meshio.read(self.out / "vtk" / f"contacts_{step:06d}.vtu")
        return {k: np.asarray(v) for k, v in m.point_data.items()}

    def bodies_displacement(self, step: int | None = None) -> np.ndarray:
        """Nodal displacement of all bodies, node-interleaved, from ``vtk/bodies_*.vtu``."""
        import meshio

        files = sorted((self.out / "vtk").glob("bodies_*.vtu"))
        f = files[-1] if step is None else self.out / "vtk" / f"bodies_{step:06d}.vtu"
        return np.asarray(meshio.read(f).point_data["displacement"])[:, :2].reshape(-1)


def run_variant(v: Variant, out_dir) -> HardRun:
    """Run ``v`` into ``out_dir`` (which must not exist or be empty)."""
    from fem_contact.interfaces.config import load_case
    from fem_contact.interfaces.runner import run_case

    case = load_case(v.path, list(v.overrides), drop=v.drop)
    summary, code = run_case(case, Path(out_dir))
    return HardRun(v, case, Path(out_dir), summary, code)


# ---------------------------------------------------------------------------------- checks


@dataclass
class Check:
    """A run's outcome: ``ok``, a one-line ``text`` and the numbers behind it."""

    ok: bool
    text: str
    values: dict = field(default_factory=dict)


def _completed(run: HardRun) -> bool:
    return run.summary.get("status") == "completed"


def _amp_end(case, name) -> float:
    pairs = case.loading.amplitudes[name] if name else [(0.0, 1.0)]
    return float(np.interp(case.loading.end_time, [p[0] for p in pairs], [p[1] for p in pairs]))


def _prescribed_uy(case, body) -> float:
    """The prescribed y displacement of ``body``'s first Dirichlet entry with ``uy``, at
    the end of the analysis [m]."""
    d = next(d for d in case.bodies[body].dirichlet if d.uy is not None)
    return float(d.uy) * _amp_end(case, d.amplitude)


def penalty_metrics(run: HardRun) -> dict:
    """Penalty sweep run: penetration max|gap|, peak pressure, load, at the last step."""
    E_n = float(run.case.laws["pen"].E_n)
    pd = run.contacts()
    closed = pd["sigma_n"] > 0
    pen = float(-pd["gap"][closed].min()) if closed.any() else 0.0
    return {"E_n": E_n, "penetration": pen, "pen_times_E_n": pen * E_n,
            "p_max": float(pd["sigma_n"].max()), "closed": int(closed.sum()),
            "load": float(abs(run.history["disk.load.fy"][-1])),
            "delta": float(-_prescribed_uy(run.case, "disk"))}


def check_penalty(run: HardRun) -> Check:
    if not _completed(run):
        return Check(False, f"did not complete: {run.summary.get('message', '')}")
    m = penalty_metrics(run)
    m["cond1"] = tangent_condition(run)
    cond = f", cond1 ~ {m['cond1']:.2g}" if np.isfinite(m["cond1"]) else ""
    ok = run.summary.get("cutbacks", 0) == 0
    return Check(ok, f"max|gap| = {m['penetration']:.3g} m, max|gap| E_n = "
                     f"{m['pen_times_E_n']:.4g} Pa, load {m['load']:.4g} N{cond}"
                     + ("" if ok else f"; {run.summary['cutbacks']} cut-backs"), m)


def check_penalty_sweep(runs: list[HardRun]) -> Check:
    """Across the sweep: every run completes without cut-backs; in the body-dominated range
    max|gap| E_n is constant (penetration ~ 1/E_n); the softest run's penalty takes nearly
    all the prescribed displacement; the load grows with E_n."""
    if not all(_completed(r) for r in runs):
        bad = [r.variant.label for r in runs if not _completed(r)]
        return Check(False, f"did not complete: {', '.join(bad)}")
    ms = sorted((penalty_metrics(r) for r in runs), key=lambda m: m["E_n"])
    E = np.array([m["E_n"] for m in ms])
    pen = np.array([m["penetration"] for m in ms])
    load = np.array([m["load"] for m in ms])
    body = E >= PENALTY_BODY_RANGE
    pe = pen[body] * E[body]
    spread = float(pe.max() / pe.min() - 1.0) if body.sum() >= 2 else math.nan
    ratios = pen[body][:-1] / pen[body][1:] * (E[body][:-1] / E[body][1:]) if body.sum() >= 2 \
        else np.array([math.nan])
    soft_share = float(pen[0] / ms[0]["delta"])
    cut = sum(r.summary.get("cutbacks", 0) for r in runs)
    its = [r.summary.get("newton_iterations", 0) for r in runs]
    v = {"E_n": E.tolist(), "penetration": pen.tolist(), "load": load.tolist(),
         "pen_E_spread": spread, "decade_ratio_dev": float(np.abs(ratios - 1.0).max()),
         "soft_share": soft_share, "load_monotone": bool(np.all(np.diff(load) > 0)),
         "cutbacks": cut, "iterations": its, "decades": float(np.log10(E[-1] / E[0]))}
    ok = (spread <= 0.02 and v["decade_ratio_dev"] <= 0.02 and soft_share >= 0.95
          and v["load_monotone"] and cut == 0)
    return Check(ok, f"{v['decades']:.0f} decades: max|gap| E_n constant within "
                     f"{100 * spread:.2g}% for E_n >= {PENALTY_BODY_RANGE:.0e}; softest run: "
                     f"penetration {100 * soft_share:.1f}% of the prescribed; Newton "
                     f"iterations {its[0]} -> {its[-1]}; {cut} cut-backs", v)


def tangent_condition(run: HardRun) -> float:
    """1-norm condition estimate of the free-free tangent at the last written state
    (``scipy.sparse.linalg.onenormest`` on the LU); frictionless bodies-only cases, whose
    tangent depends on the displacement alone. NaN when it cannot be formed."""
    try:
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        from fem_contact.orchestration.build import build

        b = build(run.case)
        sc = b.scene
        U = np.zeros(sc.n_dofs)
        u = run.bodies_displacement()
        U[: len(u)] = u
        sc.begin_step(U)
        _, K, _ = sc.residual(U, tangent=True)
        fixed = np.zeros(sc.n_dofs, dtype=bool)
        for p in b.prescribed:
            fixed[p.dofs] = True
        free = np.nonzero(~fixed)[0]
        Kff = sp.csc_matrix(K[free][:, free])
        lu = spla.splu(Kff)
        inv = spla.LinearOperator(Kff.shape, matvec=lu.solve, dtype=float,
                                  rmatvec=lambda x: lu.solve(x, trans="T"))
        return float(spla.norm(Kff, 1) * spla.onenormest(inv))
    except Exception as exc:  # only reported, never judged
        log.warning("condition estimate failed: %s", exc)
        return math.nan


def ironing_metrics(run: HardRun) -> dict:
    """Disk dragged over many segments: the full-slip part of the tangential force."""
    h = run.history
    mu = float(run.case.laws["coulomb"].mu)
    fx, fy = h["disk.load.fx"], h["disk.load.fy"]
    closed, slip = h["disk_block.closed"], h["disk_block.slip"]
    drag = np.abs(h["disk.load.ux"]) > 0
    full = drag & (closed > 0) & (slip == closed)
    first = int(np.argmax(full)) if full.any() else len(fx)
    sel = np.arange(len(fx)) >= first  # from the first full-slip step on
    f = fx[sel]
    mean = float(np.abs(f).mean()) if f.size else math.nan
    d2 = float(np.abs(np.diff(f, 2)).max() / mean) if f.size > 2 else math.nan
    ratio = np.abs(fx[sel] / fy[sel])
    block = run.case.bodies["block"]
    h_master = min([r.h for r in block.refine] + [block.h])
    ux = h["disk.load.ux"]
    return {"mu": mu, "stick_steps": int(drag.sum() - sel[drag].sum()),
            "slip_steps": int(sel.sum()), "all_slip_after": bool(np.all(full[sel])),
            "second_diff": d2, "range": float(np.ptp(f) / mean) if f.size else math.nan,
            "ratio_dev": float(np.abs(ratio / mu - 1.0).max()) if f.size else math.nan,
            "segments_crossed": float((ux.max() - ux.min()) / h_master),
            "fx_mean": mean}


def check_ironing(run: HardRun) -> Check:
    if not _completed(run):
        return Check(False, f"did not complete: {run.summary.get('message', '')}")
    m = ironing_metrics(run)
    ok = (m["slip_steps"] >= 20 and m["all_slip_after"] and m["second_diff"] <= 0.02
          and m["range"] <= 0.02 and m["ratio_dev"] <= 0.01)
    return Check(ok, f"{m['segments_crossed']:.0f} segments crossed; full slip from drag "
                     f"step {m['stick_steps'] + 1} on; fx: max|d2|/mean "
                     f"{100 * m['second_diff']:.2g}%, range {100 * m['range']:.2g}%; "
                     f"|fx/fy|/mu - 1 <= {100 * m['ratio_dev']:.2g}%", m)


def cyclic_metrics(run: HardRun) -> dict:
    """Cyclic shear: per half cycle after a reversal, the stick steps, the end state."""
    h, case = run.history, run.case
    mu = float(case.laws["friction"].mu)
    pairs = case.loading.amplitudes["cycle"]
    tb = [float(t) for t, _ in pairs]
    fb = [float(f) for _, f in pairs]
    t, fx, fy = h["time"], h["top.top.fx"], h["top.top.fy"]
    closed, slip = h["interface.closed"], h["interface.slip"]
    eps = 1e-9 * case.loading.end_time
    halves = []
    for k in range(1, len(tb) - 1):
        if fb[k] == fb[k + 1]:
            continue
        drive = np.sign(fb[k + 1] - fb[k])
        m = (t > tb[k] + eps) & (t <= tb[k + 1] + eps)
        if not m.any():
            continue
        idx = np.nonzero(m)[0]
        stick = 0
        while stick < len(idx) and slip[idx[stick]] == 0:
            stick += 1
        e = idx[-1]
        halves.append({
            "t0": tb[k], "drive": float(drive), "first_step_slip": int(slip[idx[0]]),
            "stick_steps": stick, "end_all_slip": bool(slip[e] == closed[e] > 0),
            "end_fx": float(fx[e]), "end_ratio": float(abs(fx[e] / fy[e])),
            "sign_flip": bool(np.sign(fx[idx[0] - 1]) != np.sign(fx[e])),
            "end_sign_ok": bool(np.sign(fx[e]) == drive)})
    rev = halves[1:]  # the first half cycle starts from rest, the others at a reversal
    return {"mu": mu, "halves": halves, "reversals": len(rev),
            "stick_after_reversal": [hc["stick_steps"] for hc in rev],
            "first_step_slip_after_reversal": [hc["first_step_slip"] for hc in rev],
            "ratio_dev": max(abs(hc["end_ratio"] / mu - 1.0) for hc in halves) if halves
            else math.nan}


def check_cyclic(run: HardRun) -> Check:
    if not _completed(run):
        return Check(False, f"did not complete: {run.summary.get('message', '')}")
    m = cyclic_metrics(run)
    rev = m["halves"][1:]
    ok = (m["reversals"] >= 3 and all(hc["first_step_slip"] == 0 and hc["stick_steps"] >= 3
                                      and hc["sign_flip"] for hc in rev)
          and all(hc["end_all_slip"] and hc["end_sign_ok"] for hc in m["halves"])
          and m["ratio_dev"] <= 0.01)
    return Check(ok, f"{m['reversals']} reversals: stick for {m['stick_after_reversal']} steps,"
                     f" then full slip at |fx/fy| = mu within {100 * m['ratio_dev']:.2g}%", m)


def gfn_metrics(run: HardRun) -> dict:
    """G(F_N) through zero: the shear stiffness each stuck point shows, against the law."""
    from fem_contact.kernels.elastoplastic import ShearModulusFN
    from fem_contact.kernels.laws import FLAG_SLIP

    spec = run.case.laws["bond"].G_FN
    law = ShearModulusFN(spec.R, spec.m, spec.G_min, spec.F_reg)
    G_eff, G_law, F_N = [], [], []
    for st in run.contact_steps():
        pd = run.contacts(st)
        e = pd["eps_t"] - pd["eps_t_p"]
        sn, tau = pd["sigma_n"], pd["tau"]
        stick = ((pd["flags"].astype(np.uint8) & FLAG_SLIP) == 0) & (np.abs(e) > 1e-12)
        area = np.linalg.norm(pd["force"][:, :2], axis=1) / np.hypot(sn, tau)
        G_eff.append(tau[stick] / e[stick])
        F = sn[stick] * area[stick]
        F_N.append(F)
        G_law.append(law.value(F))
    G_eff, G_law, F_N = (np.concatenate(a) for a in (G_eff, G_law, F_N))
    h = run.history
    fy, fx = h["top.top.fy"], h["top.top.fx"]
    s = np.sign(fy[np.abs(fy) > 0])
    comp = fy < 0  # the support pushes down on the top: compression
    return {"points": int(G_eff.size), "G_eff_min": float(G_eff.min()),
            "G_eff_max": float(G_eff.max()), "G_min": float(spec.G_min),
            "finite": bool(np.all(np.isfinite(G_eff))),
            "law_dev": float(np.abs(G_eff / G_law - 1.0).max()),
            "F_N_min": float(F_N.min()), "F_N_max": float(F_N.max()),
            "zero_crossings": int(np.count_nonzero(np.diff(s) != 0)),
            "yielded": int(h["interface.yield_n"].max() + h["interface.slip"].max()),
            "broken": int(h["interface.broken"].max()),
            "fx_tension_over_compression": float(np.abs(fx[~comp]).min()
                                                 / np.abs(fx[comp]).max())}


def check_gfn(run: HardRun) -> Check:
    if not _completed(run):
        return Check(False, f"did not complete: {run.summary.get('message', '')}")
    m = gfn_metrics(run)
    ok = (m["finite"] and m["G_eff_min"] >= m["G_min"] * (1 - 1e-6) and m["law_dev"] <= 1e-6
          and m["zero_crossings"] >= 3 and m["yielded"] == 0 and m["broken"] == 0
          and run.summary.get("cutbacks", 0) == 0)
    return Check(ok, f"F_N through zero {m['zero_crossings']} times; G shown "
                     f"{m['G_eff_min']:.3g}..{m['G_eff_max']:.3g} Pa (G_min {m['G_min']:.3g}),"
                     f" = G(F_N) within {m['law_dev']:.1g}", m)


def contrast_metrics(run: HardRun) -> dict:
    """Disk on a rigid platen: stiff- and soft-contact limits."""
    case = run.case
    disk = case.bodies["disk"]
    E = float(case.materials[disk.material].E)
    R, t = float(disk.radius), float(case.model.thickness)
    E_n = float(case.laws["pen"].E_n)
    delta = -_prescribed_uy(case, "disk")
    pd = run.contacts()
    closed = pd["sigma_n"] > 0
    load = float(abs(run.history["floor.fy"][-1]))
    winkler = 4.0 / 3.0 * E_n * t * math.sqrt(2.0 * R) * delta**1.5
    hz = run.summary.get("hertz", {})
    return {"E_n": E_n, "stiffness_ratio": E_n * R / E, "load": load, "winkler": winkler,
            "winkler_dev": load / winkler - 1.0,
            "penetration": float(-pd["gap"][closed].min()), "delta": delta,
            "p_max": float(pd["sigma_n"].max()),
            "a_err": hz.get("a_rel_error", math.nan), "p0_err": hz.get("p0_rel_error", math.nan),
            "p0": hz.get("p0_analytic", math.nan)}


def check_contrast(run: HardRun) -> Check:
    if not _completed(run):
        return Check(False, f"did not complete: {run.summary.get('message', '')}")
    m = contrast_metrics(run)
    cut = run.summary.get("cutbacks", 0)
    if m["stiffness_ratio"] >= 1e2:
        ok = abs(m["a_err"]) <= 0.01 and abs(m["p0_err"]) <= 0.01 and cut == 0
        text = (f"stiff contact: Hertz a {100 * m['a_err']:+.2f}%, p0 {100 * m['p0_err']:+.2f}%;"
                f" max|gap| = {m['penetration']:.3g} m = p_max/E_n")
    else:
        ok = abs(m["winkler_dev"]) <= 0.01 and m["penetration"] >= 0.99 * m["delta"] and cut == 0
        text = (f"soft contact: load {m['load']:.4g} N vs Winkler {m['winkler']:.4g} N "
                f"({100 * m['winkler_dev']:+.2f}%); max|gap| = {m['penetration']:.3g} m")
    return Check(ok, text, m)


def bond_break_metrics(run: HardRun) -> dict:
    """Many bonds break in one step: the break step, the broken count, the force drop."""
    h, case = run.history, run.case
    law = case.laws["brittle"]
    top = case.bodies["top"]
    area = float(top.width) * float(case.model.thickness)
    # pure tension breaks at sigma_t, or at sigma_n = -c if c < sigma_t (the shear limit
    # eta (c + sigma_n) vanishes there, docs/law.md section 8)
    strength = min(float(law.tension.sigma_y), float(law.c)) * area
    fy = h["top.top.fy"]
    closed, broken = h["interface.closed"], h["interface.broken"]
    n_bonded = int(closed[0]) if closed.size else 0  # intact bonds are all closed
    m = {"bonded": n_bonded, "broken_final": int(broken[-1]) if broken.size else 0,
         "strength": strength, "steps_run": int(len(fy))}
    if not (broken > 0).any():
        return m | {"break_step": None}
    k = int(np.argmax(broken > 0))
    open_after = (np.arange(len(fy)) >= k) & (closed == 0)
    m.update(break_step=int(h["step"][k]), broken_at_break=int(broken[k]),
             peak=float(fy[:k].max()) if k else math.nan,
             open_force=float(np.abs(fy[open_after]).max()) if open_after.any() else math.nan,
             reclosed=bool(closed[-1] == n_bonded),
             final_force=float(fy[-1]))
    return m


def check_bond_break(run: HardRun) -> Check:
    m = bond_break_metrics(run)
    if not _completed(run):
        return Check(False, f"did not complete: {run.summary.get('message', '')}", m)
    if m.get("break_step") is None:
        return Check(False, "no bond broke", m)
    ok = (m["broken_at_break"] == m["bonded"] and m["peak"] <= m["strength"] * (1 + 1e-6)
          and m["open_force"] <= 1e-9 * m["peak"] and m["reclosed"] and m["final_force"] < 0)
    text = (f"{m['broken_at_break']}/{m['bonded']} bonds broke in step {m['break_step']}; "
            f"force {m['peak']:.4g} N (strength {m['strength']:.4g} N) -> "
            f"{m['open_force']:.1g} N while open; "
            + ("re-closed in compression" if m["reclosed"] else "did not re-close"))
    return Check(ok, text, m)


def snapback_metrics(run: HardRun) -> dict:
    """Peak, how far the load factor falls after it, broken bond nodes, final stress."""
    h = run.history
    t, s = np.asarray(h["time"]), np.asarray(h["specimen.stress"])
    if not len(s):
        return {"steps_run": 0}
    i = int(np.argmax(s))
    return {"steps_run": int(len(s)), "peak": float(s[i]), "t_peak": float(t[i]),
            "t_min_after": float(t[i:].min()), "broken": int(h["bond.broken"][-1]),
            "final_stress": float(s[-1]), "t_end": float(t[-1])}


def check_snapback(run: HardRun) -> Check:
    """With path following: traced through the snap-back (the load factor falls to below
    0.35 of its peak value), every bond node but a few broken, zero stress at the end. Under
    displacement control: stops at the peak with exit status 1 and the reason."""
    m = snapback_metrics(run)
    if getattr(run.case.solver, "path", None) is None:
        ok = run.code == 1 and "no convergence" in run.summary.get("message", "")
        return Check(ok, f"stops at t = {m.get('t_end', math.nan):.4g} after "
                     f"{m['steps_run']} steps (peak {m.get('peak', math.nan) / 1e6:.3f} MPa): "
                     + run.summary.get("message", "")[:80], m)
    if not _completed(run):
        return Check(False, f"did not complete: {run.summary.get('message', '')}", m)
    ratio = m["t_min_after"] / m["t_peak"]
    ok = ratio < 0.35 and m["broken"] >= 15 and abs(m["final_stress"]) < 1e-9 * m["peak"]
    return Check(ok, f"peak {m['peak'] / 1e6:.3f} MPa at t = {m['t_peak']:.4f}; load factor "
                 f"falls to {ratio:.2f} of it; {m['broken']} bond nodes broken; final stress "
                 f"{m['final_stress']:.1g} Pa", m | {"ratio": ratio})


def check_floating(run: HardRun) -> Check:
    """Stabilised: completes, the platens balance and the springs carry < 1e-6 of the final
    force. Without stabilisation: stops with a singular tangent naming the free mode."""
    h = run.history
    if run.case.solver.stabilisation == 0:
        msg = run.summary.get("message", "")
        ok = run.code == 1 and "singular tangent" in msg and "rigid-body mode" in msg
        return Check(ok, f"stops: {msg[msg.find('singular'):][:70]}", {})
    if not _completed(run):
        return Check(False, f"did not complete: {run.summary.get('message', '')}", {})
    f_top, f_bot = float(h["upper.fy"][-1]), float(h["lower.fy"][-1])
    stab = float(h["stabilisation.force"][-1])
    m = {"force": abs(f_top), "imbalance": abs(f_top + f_bot) / abs(f_top),
         "springs": stab / abs(f_top)}
    ok = m["imbalance"] < 1e-6 and m["springs"] < 1e-6
    return Check(ok, f"final force {m['force']:.4g} N; platens balance to {m['imbalance']:.1e}; "
                 f"springs carry {m['springs']:.1e} of it", m)


def snapback_plot(runs: list[HardRun], path) -> Path:
    """The traced snap-back paths and the displacement-controlled attempt, one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    styles = {"indirect": ("C0", "-", "o"), "arc": ("C1", "--", "."),
              "displacement": ("C3", "-", "x")}
    for r in runs:
        h = r.history
        key = next((k for k in styles if k in r.variant.label), "indirect")
        c, ls, mk = styles[key]
        u = np.asarray(h["upper.load.uy"]) * 1e6
        ax.plot(u, np.asarray(h["specimen.stress"]) / 1e6, color=c, ls=ls, marker=mk, ms=3,
                lw=1.2, label=r.variant.label.split("(", 1)[-1].rstrip(")"))
    peaks = [float(np.asarray(r.history["upper.load.uy"])[
        int(np.argmax(r.history["specimen.stress"]))]) * 1e6
        for r in runs if len(r.history["time"])]
    if peaks:
        ax.set_xlim(0.0, 2.0 * max(peaks))  # the snap-back, not the free separation after it
    ax.set_xlabel("load-point displacement [um]")
    ax.set_ylabel("bond stress (force / nominal bond area) [MPa]")
    ax.set_title("snapback_tension: traced path and displacement control")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


CHECKS = {
    "snapback_tension": check_snapback,
    "floating_disk": check_floating,
    "penalty_sweep": check_penalty,
    "ironing": check_ironing,
    "cyclic_shear": check_cyclic,
    "gfn_through_zero": check_gfn,
    "stiffness_contrast": check_contrast,
    "bond_break_many": check_bond_break,
}


def check(run: HardRun) -> Check:
    """The case's own check, or the summary status for a case without one."""
    fn = CHECKS.get(run.variant.case)
    if fn is None:
        ok = _completed(run)
        return Check(ok, "summary status only" if ok else run.summary.get("message", ""))
    try:
        return fn(run)
    except Exception as exc:  # a check must not hide the run's numbers
        log.warning("%s: check failed: %s", run.variant.label, exc)
        return Check(False, f"check raised {type(exc).__name__}: {exc}")


# ----------------------------------------------------------------------------------- bench


def _path_following(run: HardRun) -> str:
    path = getattr(run.case.solver, "path", None)
    if path is None:
        return "no"
    txt = str(getattr(path, "method", "yes"))
    start = run.summary.get("path_following_from_step")
    return f"{txt} (from step {start})" if start else txt


def _row(run: HardRun, chk: Check) -> dict:
    s = run.summary
    ips = s.get("iterations_per_step") or {}
    mean, mx = ips.get("mean"), ips.get("max")
    return {"case": run.variant.label, "DOFs": s.get("dofs"), "steps": s.get("steps", 0),
            "Newton it. mean / max": (f"{mean:.2f} / {mx}" if mean is not None else "-"),
            "cut-backs": s.get("cutbacks", 0), "path following": _path_following(run),
            "wall [s]": f"{s.get('wall_time', math.nan):.3g}",
            "outcome": _md(f"{s.get('status', '?')}, {'PASS' if chk.ok else 'FAIL'}: {chk.text}")}


def _md(text: str) -> str:
    """A table cell: pipes escaped (|fx/fy|, max|gap|), one line."""
    return " ".join(str(text).split()).replace("|", "\\|")


def bench_hard(names=None, work_dir=None, quick=False, plot=None) -> list[dict]:
    """Run every hard variant (or those of ``names``; ``quick``: without the extreme-penalty
    one) and return one table row each, plus a row for the penalty sweep as a whole.
    ``plot``: a PNG path for :func:`snapback_plot` (when the snap-back variants ran)."""
    rows, sweep, snaps = [], [], []
    todo = [v for v in variants(names)
            if not (quick and v in _sweep(PENALTY_EXTREME, " (extreme)"))]
    with tempfile.TemporaryDirectory(dir=work_dir) as d:
        for i, v in enumerate(todo):
            run = run_variant(v, Path(d) / f"{i:02d}_{v.case}")
            chk = check(run)
            rows.append(_row(run, chk))
            log.info("%s: %s", v.label, rows[-1]["outcome"])
            if v.case == "penalty_sweep" and v in _sweep(PENALTY_SWEEP):
                sweep.append(run)
            if v.case == "snapback_tension":
                snaps.append(run)
        if plot is not None and snaps:
            snapback_plot(snaps, plot)
        if sweep:
            chk = check_penalty_sweep(sweep)
            rows.append({k: "" for k in rows[0]} | {
                "case": "penalty_sweep (the sweep)",
                "outcome": _md(f"{'PASS' if chk.ok else 'FAIL'}: {chk.text}")})
    return rows
