"""Case files: TOML -> validated, frozen pydantic models (the only module reading TOML).

Public API
----------
* :func:`load_case` ``(path, overrides=()) -> Case``: read, override, validate, cross-check.
* :func:`case_from_dict` ``(data, base_dir=".", overrides=(), path=None) -> Case``: the same
  from an already parsed mapping (scripts, tests).
* :func:`apply_overrides` ``(data, overrides) -> dict``: ``"key.path=value"`` strings.
* :func:`case_to_dict` ``(case) -> dict``: the resolved case (defaults filled), JSON-ready.
* :func:`dump_toml` ``(d) -> str``: a small TOML writer (``fem-contact check`` prints with it).
* :func:`parse_ref` ``(ref) -> SurfaceRef``: ``"body.boundary"`` or ``"platen"``.

Every problem is raised as one :class:`~fem_contact.errors.CaseError` whose ``key`` is the
dotted key path (``bodies.top.radius``, ``bodies.disk.dirichlet[0].uy``) or the file at
fault. The whole file is data: nothing in it is evaluated. See ``docs/case_reference.md``.
"""

from __future__ import annotations

import difflib
import json
import math
import re
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    model_validator,
)

from fem_contact.errors import CaseError

__all__ = [
    "Arc",
    "AssemblyBody",
    "AssemblyContact",
    "BlockBody",
    "Bond",
    "Case",
    "CaseInfo",
    "CompressionTension",
    "Contact",
    "CoulombLaw",
    "Curve",
    "Dirichlet",
    "DiskBody",
    "ElastoplasticLaw",
    "FrictionlessLaw",
    "GFN",
    "Hertz",
    "Loading",
    "Material",
    "MeshBody",
    "ModelOptions",
    "Output",
    "Platen",
    "Refine",
    "Shear",
    "Solver",
    "SurfaceRef",
    "Verification",
    "apply_overrides",
    "arc_length",
    "case_from_dict",
    "case_to_dict",
    "check_runnable",
    "dump_toml",
    "load_case",
    "parse_ref",
    "read_toml",
]

#: relative tolerance of the overlap checks: bodies touching within 1e-9 of their size pass
TOUCH_TOL = 1e-9

DISK_BOUNDARIES = ("surface", "rest")
#: arc names the mesher uses for its own groups
RESERVED_ARC_NAMES = frozenset({"surface", "rest", "domain"})
#: angles closer than this [deg] are equal (as in the mesher)
ANGLE_TOL_DEG = 1e-9
BLOCK_BOUNDARIES = ("bottom", "right", "top", "left", "surface")

_BODY_NAME = re.compile(r"[A-Za-z0-9_]+")

# --------------------------------------------------------------------------------------
# value types: strict-ish (no str -> number, no bool -> number, ints accepted for floats),
# non-finite numbers rejected everywhere (every float of a case is a physical value)
# --------------------------------------------------------------------------------------


def _F(**constraints) -> Any:
    return Annotated[float, Field(strict=True, allow_inf_nan=False, **constraints)]


Real = _F()
Positive = _F(gt=0)
NonNegative = _F(ge=0)
Point = tuple[Real, Real]
StrictStr = Annotated[str, Field(strict=True)]
StrictBool = Annotated[bool, Field(strict=True)]


def _I(**constraints) -> Any:
    return Annotated[int, Field(strict=True, **constraints)]


def _exact_int(v: Any) -> Any:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"expected the integer 1 or 2, got {_describe(v)}")
    return v


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------------------
# sections
# --------------------------------------------------------------------------------------


class CaseInfo(_Model):
    """``[case]``."""

    name: Annotated[str, Field(strict=True, pattern=r"^[A-Za-z0-9_-]+$")]
    description: StrictStr = ""


class ModelOptions(_Model):
    """``[model]``."""

    thickness: Positive = 1.0
    mesh_cache: StrictStr | None = None


class Material(_Model):
    """``[materials.<name>]``: linear elastic, plane strain."""

    E: Positive
    nu: _F(ge=0, lt=0.5)


class Dirichlet(_Model):
    """One entry of ``bodies.<name>.dirichlet``: ``u = value * amplitude(t)``."""

    boundary: StrictStr
    ux: Real | None = None
    uy: Real | None = None
    amplitude: StrictStr | None = None


class Arc(_Model):
    """A named arc of a disk's boundary, counter-clockwise from ``start`` to ``end`` [deg].

    The arc may wrap over 360 (``start=330, end=30`` and ``start=330, end=390`` are the same
    60 degree arc); ``end - start == 360`` is the whole circle. Arcs may overlap.
    """

    name: Annotated[str, Field(strict=True, pattern=r"^[A-Za-z0-9_]+$")]
    start: Real
    end: Real


def arc_length(arc: Arc) -> float:
    """Angular length [deg] of an arc in (0, 360]; 0.0 for a degenerate arc."""
    span = arc.end - arc.start
    if abs(span - 360.0) <= ANGLE_TOL_DEG:
        return 360.0
    length = span % 360.0
    if length <= ANGLE_TOL_DEG or 360.0 - length <= ANGLE_TOL_DEG:
        return 0.0
    return length


class Refine(_Model):
    """Local mesh refinement around an absolute point."""

    point: Point
    h: Positive
    radius: NonNegative
    growth: Positive


class _BodyBase(_Model):
    material: StrictStr
    order: Annotated[Literal[1, 2], BeforeValidator(_exact_int)] = 1
    dirichlet: tuple[Dirichlet, ...] = ()


class DiskBody(_BodyBase):
    """``type = "disk"``: a meshed disk."""

    type: Literal["disk"]
    radius: Positive
    center: Point = (0.0, 0.0)
    h: Positive
    arcs: tuple[Arc, ...] = ()
    refine: tuple[Refine, ...] = ()

    @property
    def boundaries(self) -> tuple[str, ...]:
        """Valid boundary names: the arcs, ``surface`` (all) and ``rest`` (not in an arc)."""
        return tuple(a.name for a in self.arcs) + DISK_BOUNDARIES

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)``."""
        (cx, cy), r = self.center, self.radius
        return (cx - r, cy - r, cx + r, cy + r)


class BlockBody(_BodyBase):
    """``type = "block"``: a meshed axis-aligned rectangle, ``origin`` = lower-left corner."""

    type: Literal["block"]
    width: Positive
    height: Positive
    origin: Point = (0.0, 0.0)
    h: Positive
    refine: tuple[Refine, ...] = ()

    @property
    def boundaries(self) -> tuple[str, ...]:
        return BLOCK_BOUNDARIES

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        (x0, y0) = self.origin
        return (x0, y0, x0 + self.width, y0 + self.height)


class MeshBody(_BodyBase):
    """``type = "mesh"``: a mesh file (path relative to the case file), shifted by ``offset``."""

    type: Literal["mesh"]
    file: StrictStr
    offset: Point = (0.0, 0.0)

    @property
    def boundaries(self) -> None:
        """Unknown until the mesh is read (its physical groups)."""
        return None


class AssemblyContact(_Model):
    """``[bodies.<name>.contact]``: the contacts between the disks of an assembly."""

    law: StrictStr
    algorithm: Literal["one_pass", "modified"] = "modified"
    search_distance: Positive | None = None
    bond: Bond | None = None
    #: coefficient of variation of the bond size (seeded lognormal, mean 1): each bond's
    #: half-width is ``bond.radius_factor * R`` times its factor, scaling its stiffness and
    #: strength together, as the bond-radius scatter of bonded-particle models
    bond_scatter: _F(ge=0, lt=1) = 0.0


ASSEMBLY_BOUNDARIES = ("bottom", "top", "left", "right")


LATTICE_KEYS = ("nx", "ny", "radius")
RANDOM_KEYS = ("radii", "fractions", "width", "height")


class AssemblyBody(_BodyBase):
    """``type = "assembly"``: a packing of disks, all copies of one meshed disk per size.

    ``packing``: ``square`` (``nx`` per row, ``ny`` rows of equal disks of ``radius``, the
    paper's specimen is 25 x 50), ``hex`` (odd rows shifted by R) or ``random`` (a seeded
    random packing of a ``width`` x ``height`` rectangle, radii from the size classes
    ``radii`` with number ``fractions``, neighbours exactly touching:
    ``model.packing.random_packing``; one template disk per class). ``origin``: lower-left
    corner of the bounding box. ``model``: ``full`` (FE disks), ``condensed`` (FE disks
    condensed onto their contact windows) or ``rigid`` (three DOFs per disk). ``h``:
    element size away from the contact points, ``h_contact`` at them (within
    ``refine_radius``; random packings: along the whole boundary, sizes absolute, the same
    for every class). ``window`` [deg]: the arc about each contact direction whose nodes can
    touch (random packings: the same angle on every class, at most
    ``asin(r_min / (r_max + r_min))``).
    ``jitter`` [m] (lattices): seeded random centre offsets (radii shrink by it so that
    nothing overlaps; touching pairs open by up to 4 jitter: bond them with
    ``bond.tolerance >= 4 jitter``). Boundaries for contacts with platens: the disks of the
    ``bottom``/``top`` row and ``left``/``right`` column (random packings: the disks
    touching that side of the bounding box; ``top``: whose top is within the smallest
    radius of the highest one, the top being rough).
    """

    type: Literal["assembly"]
    packing: Literal["square", "hex", "random"] = "square"
    nx: _I(ge=1) | None = None
    ny: _I(ge=1) | None = None
    radius: Positive | None = None
    radii: tuple[Positive, ...] | None = None
    fractions: tuple[NonNegative, ...] | None = None
    width: Positive | None = None
    height: Positive | None = None
    origin: Point = (0.0, 0.0)
    model: Literal["full", "condensed", "rigid"] = "rigid"
    h: Positive
    h_contact: Positive | None = None
    refine_radius: Positive | None = None
    window: _F(gt=0, le=90) = 30.0  # deg
    jitter: NonNegative = 0.0
    seed: _I(ge=0) = 0
    contact: AssemblyContact

    @property
    def boundaries(self) -> tuple[str, ...]:
        return ASSEMBLY_BOUNDARIES

    @property
    def r_min(self) -> float:
        """The smallest disk radius (lattices: ``radius``)."""
        if self.packing == "random":
            f = self.fractions or (1.0,) * len(self.radii)
            return float(min(r for r, x in zip(self.radii, f, strict=False) if x > 0))
        return float(self.radius)

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        (x0, y0) = self.origin
        if self.packing == "random":
            return (x0, y0, x0 + self.width, y0 + self.height)
        r = self.radius
        if self.packing == "square":
            return (x0, y0, x0 + 2 * r * self.nx, y0 + 2 * r * self.ny)
        w = 2 * r * self.nx + (r if self.ny > 1 else 0.0)
        return (x0, y0, x0 + w, y0 + 2 * r + math.sqrt(3.0) * r * (self.ny - 1))


Body = Annotated[Union[DiskBody, BlockBody, MeshBody, AssemblyBody],  # noqa: UP007
                 Field(discriminator="type")]


class Platen(_Model):
    """``[platens.<name>]``: a rigid straight segment, translating.

    Each direction is either displacement-controlled (``ux``/``uy`` [m]) or force-controlled
    (``fx``/``fy`` [N], the force applied *to* the platen; its displacement is then an
    unknown): mixed control. A direction with neither is held at zero displacement. The
    values are multiplied by ``amplitude_x``/``amplitude_y`` if given, else by ``amplitude``.
    """

    point: Point
    normal: Point
    length: Positive
    ux: Real | None = None
    uy: Real | None = None
    fx: Real | None = None
    fy: Real | None = None
    amplitude: StrictStr | None = None
    amplitude_x: StrictStr | None = None
    amplitude_y: StrictStr | None = None

    @model_validator(mode="after")
    def _control(self) -> Platen:
        for c in ("x", "y"):
            if getattr(self, f"u{c}") is not None and getattr(self, f"f{c}") is not None:
                raise ValueError(f"give u{c} or f{c}, not both (mixed control is per direction)")
        return self

    def control(self, comp: int) -> tuple[str, float, str | None]:
        """("displacement" | "force", reference value, amplitude name) of direction comp."""
        c = "xy"[comp]
        amp = getattr(self, f"amplitude_{c}") or self.amplitude
        f = getattr(self, f"f{c}")
        if f is not None:
            return "force", float(f), amp
        u = getattr(self, f"u{c}")
        return "displacement", float(u or 0.0), amp

    @property
    def unit_normal(self) -> tuple[float, float]:
        n = math.hypot(*self.normal)
        return (self.normal[0] / n, self.normal[1] / n)


class FrictionlessLaw(_Model):
    """``type = "frictionless"``: linear normal penalty."""

    type: Literal["frictionless"]
    E_n: Positive


class CoulombLaw(_Model):
    """``type = "coulomb"``: normal and tangential penalty, Coulomb friction."""

    type: Literal["coulomb"]
    E_n: Positive
    E_t: Positive
    mu: NonNegative


class CompressionTension(_Model):
    """Normal yield in compression or tension: ``sigma_y + b1 a^2 + b2 a + b3 >= residual``."""

    sigma_y: Positive
    b1: Real
    b2: Real
    b3: Real = 0.0
    residual: NonNegative = 0.0


class Shear(_Model):
    """Tangential hardening/softening ``H_t = b1 a^2 + b2 a + b3``, floored at ``residual``."""

    b1: Real
    b2: Real
    b3: Real = 0.0
    residual: NonNegative = 0.0


class GFN(_Model):
    """Force-dependent shear modulus ``G = (F_N^(1/3) - R) m``, regularised and floored."""

    R: Real
    m: Positive
    G_min: Positive
    F_reg: Positive


class ElastoplasticLaw(_Model):
    """``type = "elastoplastic"``: the paper's law (DESIGN 1.3-1.5)."""

    type: Literal["elastoplastic"]
    E_n: Positive
    l_n: Positive
    l_t: Positive
    G: Positive | None = None
    G_FN: GFN | None = None
    compression: CompressionTension
    tension: CompressionTension
    shear: Shear
    c: NonNegative
    eta: NonNegative
    mu_broken: NonNegative | None = None
    apex: Literal["break", "slip"] = "break"

    @model_validator(mode="after")
    def _defaults(self) -> ElastoplasticLaw:
        if self.mu_broken is None:
            object.__setattr__(self, "mu_broken", self.eta)
        return self


class TiedLaw(_Model):
    """Bilateral linear penalty (glue): ``sigma_n = E_n eps_n``, ``tau = E_t eps_t``, both signs."""

    type: Literal["tied"]
    E_n: Positive
    E_t: Positive


Law = Annotated[
    Union[FrictionlessLaw, CoulombLaw, ElastoplasticLaw, TiedLaw],  # noqa: UP007
    Field(discriminator="type"),
]


class Bond(_Model):
    """Initial bonding of a contact (DESIGN 1.5).

    Seeds are the slave nodes whose initial gap is at most ``tolerance`` [m]; the bond is
    every slave node within ``radius_factor * R`` of a seed (R the slave disk's radius; for
    other slaves the seeds alone). Bonded nodes take their initial gap as stress-free.
    """

    radius_factor: Positive = 1.0
    tolerance: NonNegative = 0.0
    # the bonded nodes' weights: "tributary" (default), each node's length along the
    # surface cut at the bond's edge (about the area; the macro peak moved by ~1 % between
    # contact meshes); "moments", for assemblies' bonds (disk-disk and disk-platen): each
    # bond integrated exactly to its second moment (area, centroid and bending as the
    # continuous bond's whatever the contact mesh: docs/assemblies.md, "Bond quadrature")
    weights: Literal["moments", "tributary"] = "tributary"


class Specimen(_Model):
    """``[specimen]``: specimen stress and strain from a force and a displacement column.

    ``stress = sign * force / area``, ``strain = sign * displacement / length``; the default
    ``sign = -1`` makes compression of a platen pushed in -y positive.
    """

    force: StrictStr
    displacement: StrictStr
    area: Positive
    length: Positive
    sign: Literal[-1, 1] = -1
    # stop once the stress has fallen below this fraction of its peak (after the peak)
    stop_fraction: _F(gt=0, lt=1) | None = None


@dataclass(frozen=True)
class SurfaceRef:
    """A contact surface: ``kind`` is ``"body"`` (with ``boundary``) or ``"platen"``."""

    kind: Literal["body", "platen"]
    name: str
    boundary: str | None = None


def parse_ref(ref: str) -> SurfaceRef:
    """``"disk.surface"`` -> body ``disk``, boundary ``surface``; ``"bottom"`` -> platen."""
    if "." in ref:
        body, boundary = ref.split(".", 1)
        return SurfaceRef("body", body, boundary)
    return SurfaceRef("platen", ref)


class Contact(_Model):
    """``[contacts.<name>]``: slave nodes of one surface against master segments of another."""

    slave: StrictStr
    master: StrictStr
    law: StrictStr
    algorithm: Literal["one_pass", "two_pass", "modified"] = "modified"
    search_distance: Positive | None = None
    bond: Bond | None = None

    @property
    def slave_ref(self) -> SurfaceRef:
        return parse_ref(self.slave)

    @property
    def master_ref(self) -> SurfaceRef:
        return parse_ref(self.master)


class Loading(_Model):
    """``[loading]``: amplitudes (piecewise linear in t) and the time stepping."""

    amplitudes: dict[str, tuple[tuple[Real, Real], ...]] = {}
    end_time: Positive | None = None
    steps: _I(ge=1) = 10
    min_step: Positive | None = None
    max_step: Positive | None = None

    @model_validator(mode="after")
    def _defaults(self) -> Loading:
        if self.end_time is None:
            lasts = [pairs[-1][0] for pairs in self.amplitudes.values() if pairs]
            end = max(lasts) if lasts and max(lasts) > 0 else 1.0
            object.__setattr__(self, "end_time", float(end))
        if self.min_step is None:
            object.__setattr__(self, "min_step", self.end_time * 1e-6)
        if self.max_step is None:
            object.__setattr__(self, "max_step", self.end_time / self.steps)
        return self


class PathControl(_Model):
    """``[solver.path]``: path following through limit points and snap-back.

    ``method``: ``"arc_length"`` (the step's length in the space of all displacements,
    free and prescribed, is held: traces snap-back), ``"indirect"`` (the combination
    ``control`` of displacement columns, or ``<contact>.opening``, the mean opening of a
    bonded contact's intact bonds, or ``<contact>.softening``, the mean opening of its
    bonds yielding in the normal direction (the intact ones while none yields), grows by
    ``step`` [m] per step: for localised failure),
    or ``"auto"`` (displacement control until a step cannot be completed or jumps, then
    path following: indirect if ``control`` is given, else arc length).
    """

    method: Literal["arc_length", "indirect", "auto"] = "arc_length"
    control: dict[str, Real] = {}
    step: Positive | None = None
    max_steps: _I(ge=1) = 1000
    #: assemblies: at most this many bonds may start to yield in one path step (a step
    #: that starts more is refined); 0: no limit
    max_new_yielding: _I(ge=0) = 1

    @model_validator(mode="after")
    def _check(self) -> PathControl:
        if self.method == "indirect" and not self.control:
            raise ValueError("method 'indirect' needs control = { \"<column>\" = coefficient }"
                             " (history displacement columns, e.g. \"upper.load.uy\")")
        for k in self.control:
            if not k.endswith((".ux", ".uy", ".opening", ".softening")):
                raise ValueError(f"control {k!r} must be a displacement column ending in "
                                 ".ux or .uy, or <contact>.opening or <contact>.softening")
        return self


class Solver(_Model):
    """``[solver]``: Newton, line search, cut-back, linear solver, path following."""

    max_iterations: _I(ge=1) = 25
    rtol: Positive = 1e-8
    atol: NonNegative = 1e-10
    etol: Positive = 1e-16
    line_search: StrictBool = True
    # give up an attempt (cut back) after this many iterations in a row whose line search
    # took at most 1/16 of the Newton step with no contact state change (0: off)
    ls_stall: _I(ge=0) = 0
    # with ls_stall: a line search with no trial below the start by 1/16 stops there
    ls_giveup: StrictBool = False
    # a step about to fail (an active-set cycle, a stalled line search or stagnation) with
    # an iterate that met the residual tolerance: accept that iterate (docs/solver.md)
    cycle_accept: StrictBool = True
    max_cutbacks: _I(ge=0) = 10
    growth: _F(gt=1) = 1.5
    easy_iterations: _I(ge=1) = 4
    # "auto": the two-level solver where condensed disks make most of the unknowns, else
    # "direct" (SuperLU on a nested-dissection ordering); docs/linear_solvers.md
    linear_solver: Literal["auto", "direct", "superlu", "umfpack", "pardiso",
                           "two_level"] = "auto"
    # a tangent that differs from the last factorised one in a few unknowns is solved by a
    # low-rank update of its factors (SuperLU methods; docs/linear_solvers.md)
    low_rank_updates: StrictBool = True
    path: PathControl | None = None
    # the first iterate of a load-controlled step (see docs/solver.md)
    predictor: Literal["auto", "tangent", "secant", "none"] = "auto"
    # displacement control: a step whose driving force falls by more than this fraction of
    # its peak is refined jump_refinements times, then reported as an unstable jump
    jump_tolerance: _F(ge=0, lt=1) = 0.25
    jump_refinements: _I(ge=0) = 3
    # bodies without Dirichlet conditions and bonds: springs of stiffness factor * K_ii at
    # four extreme nodes, to their start-of-step position (0 disables; the springs' force
    # is the history.csv column stabilisation.force)
    stabilisation: _F(ge=0, lt=1) = 1e-8


class Curve(_Model):
    """``[output.curve]``: the main plot, from ``history.csv`` columns."""

    x: StrictStr
    y: StrictStr
    x_scale: Real = 1.0
    y_scale: Real = 1.0
    xlabel: StrictStr | None = None
    ylabel: StrictStr | None = None


class Output(_Model):
    """``[output]``."""

    vtk: StrictBool = True
    vtk_every: _I(ge=1) = 1
    # seconds of wall time between two checkpoints written (0: after every converged step)
    checkpoint_interval: NonNegative = 1.0
    # curve.png and newton.png at the end of the run (fem-contact plot makes them later)
    plots: StrictBool = True
    curve: Curve | None = None


class Hertz(_Model):
    """``[verification.hertz]``: compare a contact with the Hertz solution."""

    contact: StrictStr


class Verification(_Model):
    """``[verification]``."""

    hertz: Hertz | None = None


class Case(_Model):
    """A validated case. ``path`` is the case file, ``base_dir`` its folder."""

    case: CaseInfo
    model: ModelOptions = ModelOptions()
    materials: dict[str, Material] = {}
    bodies: Annotated[dict[str, Body], Field(min_length=1)]
    platens: dict[str, Platen] = {}
    laws: dict[str, Law] = {}
    contacts: dict[str, Contact] = {}
    loading: Loading = Loading()
    solver: Solver = Solver()
    output: Output = Output()
    verification: Verification = Verification()
    specimen: Specimen | None = None

    _path: Path | None = PrivateAttr(default=None)
    _base_dir: Path = PrivateAttr(default_factory=Path.cwd)

    @property
    def path(self) -> Path | None:
        """The case file (``None`` for a case built from a dict)."""
        return self._path

    @property
    def base_dir(self) -> Path:
        """Folder relative paths of the case are resolved against."""
        return self._base_dir

    def resolve(self, p: str | Path) -> Path:
        """A path of the case (``bodies.X.file``, ``model.mesh_cache``) as an absolute path."""
        p = Path(p).expanduser()
        return p if p.is_absolute() else (self._base_dir / p)

    @property
    def mesh_cache_dir(self) -> Path | None:
        """``model.mesh_cache`` resolved, or ``None`` (the caller decides)."""
        mc = self.model.mesh_cache
        return None if mc is None else self.resolve(mc)


# --------------------------------------------------------------------------------------
# loading a case
# --------------------------------------------------------------------------------------


def load_case(path: str | Path, overrides: Iterable[str] = (), drop: Iterable[str] = ()) -> Case:
    """Read a TOML case file, apply ``--set`` overrides, validate and cross-check it.

    ``drop``: dotted keys removed before the overrides (e.g. ``"solver.path"``, to run a
    case without its path following; a key that is absent is ignored)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise CaseError("case file not found", key=str(path)) from None
    except IsADirectoryError:
        raise CaseError("case path is a directory, not a file", key=str(path)) from None
    except UnicodeDecodeError as e:
        raise CaseError(f"case file is not valid UTF-8 ({e.reason})", key=str(path)) from None
    except OSError as e:
        raise CaseError(f"cannot read case file ({e.strerror})", key=str(path)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CaseError(f"malformed TOML: {e}", key=str(path)) from None
    for key in drop:
        *parents, last = key.split(".")
        d = data
        for k in parents:
            d = d.get(k, {}) if isinstance(d, dict) else {}
        if isinstance(d, dict):
            d.pop(last, None)
    path = path.resolve()
    return case_from_dict(data, base_dir=path.parent, overrides=overrides, path=path)


def read_toml(path: str | Path) -> dict[str, Any]:
    """The plain data of a TOML file, not validated (e.g. the ``case.toml`` a run stores in
    its output folder). A missing or malformed file raises CaseError naming it."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except OSError as e:
        raise CaseError(f"cannot read ({e.strerror or e})", key=str(path)) from None
    except UnicodeDecodeError as e:
        raise CaseError(f"not valid UTF-8 ({e.reason})", key=str(path)) from None
    except tomllib.TOMLDecodeError as e:
        raise CaseError(f"malformed TOML: {e}", key=str(path)) from None


def case_from_dict(
    data: Mapping[str, Any],
    base_dir: str | Path = ".",
    overrides: Iterable[str] = (),
    path: str | Path | None = None,
) -> Case:
    """Validate a parsed case mapping (relative paths resolve against ``base_dir``)."""
    data = apply_overrides(data, overrides)
    try:
        case = Case.model_validate(data)
    except ValidationError as e:
        raise _translate(e) from None
    case._base_dir = Path(base_dir).resolve()
    case._path = None if path is None else Path(path)
    _cross_check(case)
    return case


# --------------------------------------------------------------------------------------
# overrides
# --------------------------------------------------------------------------------------


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML (number, string, array, ...), else the text itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: Mapping[str, Any], overrides: Iterable[str] | None) -> dict[str, Any]:
    """Return a deep copy of ``data`` with ``"key.path=value"`` overrides applied.

    The value is read as a TOML value (``2e-3``, ``true``, ``"s"``, ``[1, 2]``,
    ``{E = 1e9, nu = 0.2}``), else taken as a bare string. Missing tables are created;
    an integer segment indexes an array (``bodies.disk.dirichlet.0.uy=0``).
    """
    root = _deepcopy(data)
    if overrides is None:
        overrides = ()
    if isinstance(overrides, str):
        overrides = [overrides]
    for item in overrides:
        if not isinstance(item, str) or "=" not in item:
            raise CaseError(f"override {item!r} is not of the form key.path=value", key="--set")
        key, _, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        parts = key.split(".")
        if not key or any(not p.strip() for p in parts):
            raise CaseError(f"override {item!r}: empty key segment in {key!r}", key="--set")
        if raw == "":
            raise CaseError(f"override {item!r}: missing value after '='", key="--set")
        parts = [p.strip() for p in parts]
        value = parse_value(raw)
        node: Any = root
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            here = ".".join(parts[: i + 1])
            if isinstance(node, list):
                if not re.fullmatch(r"\d+", part):
                    raise CaseError(
                        f"override {item!r}: {'.'.join(parts[:i])!r} is an array; "
                        f"index it with an integer, not {part!r}",
                        key="--set",
                    )
                idx = int(part)
                if idx >= len(node):
                    raise CaseError(
                        f"override {item!r}: index {idx} out of range for "
                        f"{'.'.join(parts[:i])!r} ({len(node)} items)",
                        key="--set",
                    )
                if last:
                    node[idx] = value
                else:
                    node = node[idx]
            elif isinstance(node, dict):
                if last:
                    node[part] = value
                else:
                    if part not in node:
                        node[part] = {}
                    node = node[part]
            else:
                raise CaseError(
                    f"override {item!r}: {'.'.join(parts[:i])!r} is a value, not a table "
                    f"(cannot set {here!r})",
                    key="--set",
                )
    return root


def _deepcopy(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {k: _deepcopy(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_deepcopy(v) for v in x]
    return x


# --------------------------------------------------------------------------------------
# ValidationError -> one CaseError
# --------------------------------------------------------------------------------------

_TYPE_NAMES = {
    str: "string",
    bool: "boolean",
    int: "integer",
    float: "float",
    list: "array",
    tuple: "array",
    dict: "table",
}


def _describe(v: Any) -> str:
    name = _TYPE_NAMES.get(type(v), type(v).__name__)
    if isinstance(v, (dict, list, tuple)):
        s = json.dumps(v, default=str)
    elif isinstance(v, bool):
        s = "true" if v else "false"
    else:
        s = repr(v)
    if len(s) > 60:
        s = s[:57] + "..."
    return f"{name} {s}"


def _num(x: Any) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _suggest(word: str, choices: Iterable[str]) -> str:
    choices = sorted(set(choices))
    close = difflib.get_close_matches(str(word), choices, n=1, cutoff=0.6)
    if close:
        return f"; did you mean {close[0]!r}?"
    if choices:
        return f" (valid: {', '.join(choices)})"
    return ""


def _unwrap(tp: Any) -> Any:
    """Strip ``Annotated`` and ``Optional`` from a type."""
    while True:
        origin = typing.get_origin(tp)
        if origin is Annotated:
            tp = typing.get_args(tp)[0]
            continue
        if origin in (Union, types.UnionType):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(args) == 1:
                tp = args[0]
                continue
        return tp


def _tagged_members(tp: Any) -> dict[str, type[BaseModel]] | None:
    """``{tag: model}`` if ``tp`` is a union of models discriminated on ``type``."""
    if typing.get_origin(tp) not in (Union, types.UnionType):
        return None
    members: dict[str, type[BaseModel]] = {}
    for m in typing.get_args(tp):
        if not (isinstance(m, type) and issubclass(m, BaseModel) and "type" in m.model_fields):
            return None
        for tag in typing.get_args(m.model_fields["type"].annotation):
            members[tag] = m
    return members


def _resolve_loc(loc: tuple) -> tuple[list, Any]:
    """Walk ``Case`` along a pydantic ``loc``: (display parts without union tags, type)."""
    tp: Any = Case
    parts: list = []
    i = 0
    while i < len(loc):
        tp = _unwrap(tp)
        head = loc[i]
        tagged = _tagged_members(tp)
        if tagged is not None:
            if head in tagged:  # the discriminator's tag in the loc: not a key of the file
                tp = tagged[head]
                i += 1
                continue
            return parts + list(loc[i:]), None
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            field = tp.model_fields.get(head) if isinstance(head, str) else None
            parts.append(head)
            tp = field.annotation if field is not None else None
        elif typing.get_origin(tp) is dict:
            parts.append(head)
            tp = typing.get_args(tp)[1]
        elif typing.get_origin(tp) in (list, tuple):
            parts.append(head)
            args = typing.get_args(tp)
            if len(args) == 2 and args[1] is Ellipsis:
                tp = args[0]
            elif isinstance(head, int) and head < len(args):
                tp = args[head]
            else:
                tp = None
        else:
            return parts + list(loc[i:]), None
        i += 1
    return parts, tp


def _dotted(parts: Iterable) -> str:
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + str(p)
    return out


def _model_keys(tp: Any) -> list[str] | None:
    tp = _unwrap(tp)
    tagged = _tagged_members(tp)
    if tagged is not None:
        return sorted({k for m in tagged.values() for k in m.model_fields})
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return list(tp.model_fields)
    return None


_PRIORITY = {"extra_forbidden": 0, "union_tag_invalid": 1, "union_tag_not_found": 1}


def _translate(exc: ValidationError) -> CaseError:
    errors = sorted(exc.errors(), key=lambda e: _PRIORITY.get(e["type"], 2))
    err = errors[0]
    key, message = _error_message(err)
    if len(errors) > 1:
        message += f" (and {len(errors) - 1} more problem{'s' if len(errors) > 2 else ''})"
    return CaseError(message, key=key or None)


def _error_message(err: dict) -> tuple[str, str]:
    etype, loc, value = err["type"], tuple(err["loc"]), err.get("input")
    ctx = err.get("ctx") or {}
    parts, tp = _resolve_loc(loc)
    key = _dotted(parts)

    if etype == "extra_forbidden":
        _, parent_tp = _resolve_loc(loc[:-1])
        valid = _model_keys(parent_tp) or []
        message = f"unknown key {loc[-1]!r}{_suggest(str(loc[-1]), valid)}"
        if len(loc) >= 2:  # a key of another member of a discriminated union?
            _, union_tp = _resolve_loc(loc[:-2])
            tagged = _tagged_members(_unwrap(union_tp)) or {}
            if loc[-2] in tagged:
                owners = [t for t, m in tagged.items() if loc[-1] in m.model_fields]
                if owners:
                    message = (
                        f"unknown key {loc[-1]!r} for type {loc[-2]!r} (it is a key of type "
                        f"{' / '.join(map(repr, owners))})"
                    )
        return key, message
    if etype in ("union_tag_invalid", "union_tag_not_found"):
        tagged = _tagged_members(_unwrap(tp)) or {}
        tags = sorted(tagged)
        key = _dotted([*parts, "type"])
        if not isinstance(value, Mapping):
            return _dotted(parts), f"expected a table, got {_describe(value)}"
        if etype == "union_tag_not_found":
            return key, f"missing required key 'type' (one of {', '.join(map(repr, tags))})"
        tag = value.get("type")
        return key, f"unknown type {tag!r}{_suggest(str(tag), tags)}"
    if etype == "missing":
        return key, "missing required key"
    if etype in ("float_type", "float_parsing"):
        hint = ""
        if isinstance(value, str) and re.match(r"\s*[-+]?(\d|\.\d)", value):
            hint = " (case files are SI numbers without units or quotes, e.g. E = 2.1e11)"
        return key, f"expected a number, got {_describe(value)}{hint}"
    if etype in ("int_type", "int_parsing", "int_from_float"):
        return key, f"expected an integer, got {_describe(value)}"
    if etype in ("string_type", "string_sub_type"):
        return key, f"expected a string, got {_describe(value)}"
    if etype in ("bool_type", "bool_parsing"):
        return key, f"expected true or false, got {_describe(value)}"
    if etype == "finite_number":
        return key, f"must be a finite number, got {_describe(value)}"
    for t, op in (
        ("greater_than", ">"),
        ("greater_than_equal", ">="),
        ("less_than", "<"),
        ("less_than_equal", "<="),
    ):
        if etype == t:
            bound = next(iter(ctx.values())) if ctx else "?"
            return key, f"must be {op} {_num(bound)}, got {_num(value)}"
    if etype == "literal_error":
        choices = list(typing.get_args(_unwrap(tp))) if tp is not None else []
        shown = ", ".join(json.dumps(c) for c in choices) or ctx.get("expected", "")
        hint = (
            _suggest(value, [c for c in choices if isinstance(c, str)])
            if isinstance(value, str)
            else ""
        )
        hint = hint if hint.startswith(";") else ""
        return key, f"must be one of {shown}; got {_describe(value)}{hint}"
    if etype == "string_pattern_mismatch":
        pattern = ctx.get("pattern", "").strip("^$")
        return key, f"must match {pattern} (got {_describe(value)})"
    if etype in ("model_type", "dict_type", "model_attributes_type"):
        return key, f"expected a table, got {_describe(value)}"
    if etype in ("tuple_type", "list_type"):
        return key, f"expected an array, got {_describe(value)}"
    if etype in ("too_short", "too_long"):
        utp = _unwrap(tp)
        args = typing.get_args(utp) if typing.get_origin(utp) is tuple else ()
        if args and Ellipsis not in args:
            names = "[x, y]" if len(args) == 2 else f"{len(args)} values"
            return key, f"expected an array of {len(args)} numbers {names}, got {_describe(value)}"
        if etype == "too_short":
            return key, f"needs at least {ctx.get('min_length')} item(s), got {_describe(value)}"
        return key, f"allows at most {ctx.get('max_length')} item(s), got {_describe(value)}"
    if etype in ("value_error", "assertion_error"):
        msg = err["msg"]
        for prefix in ("Value error, ", "Assertion failed, "):
            if msg.startswith(prefix):
                msg = msg[len(prefix) :]
        return key, msg
    return key, f"{err['msg']} (got {_describe(value)})"


# --------------------------------------------------------------------------------------
# cross-checks (each raises one CaseError naming the key)
# --------------------------------------------------------------------------------------


def _cross_check(case: Case) -> None:
    _check_mesh_cache(case)
    amplitudes = case.loading.amplitudes
    for name, pairs in amplitudes.items():
        key = f"loading.amplitudes.{name}"
        if len(pairs) < 2:
            raise CaseError(f"needs at least 2 [t, f] pairs, got {len(pairs)}", key=key)
        if pairs[0][0] != 0.0:
            raise CaseError(f"the first t must be 0, got {_num(pairs[0][0])}", key=f"{key}[0]")
        for i in range(1, len(pairs)):
            if not pairs[i][0] > pairs[i - 1][0]:
                raise CaseError(
                    f"t must increase strictly: {_num(pairs[i][0])} follows "
                    f"{_num(pairs[i - 1][0])}",
                    key=f"{key}[{i}]",
                )
    lo = case.loading
    if lo.min_step > lo.max_step:
        raise CaseError(
            f"min_step {_num(lo.min_step)} exceeds max_step {_num(lo.max_step)}",
            key="loading.min_step",
        )
    if lo.min_step > lo.end_time:
        raise CaseError(
            f"min_step {_num(lo.min_step)} exceeds end_time {_num(lo.end_time)}",
            key="loading.min_step",
        )

    def check_amplitude(name: str | None, key: str) -> None:
        if name is not None and name not in amplitudes:
            raise CaseError(
                f"unknown amplitude {name!r}{_suggest(name, amplitudes)}"
                + ("" if amplitudes else " (no [loading.amplitudes] defined)"),
                key=key,
            )

    for bname, body in case.bodies.items():
        bkey = f"bodies.{bname}"
        if not _BODY_NAME.fullmatch(bname):
            raise CaseError(f"body name {bname!r} must match [A-Za-z0-9_]+", key=bkey)
        if body.material not in case.materials:
            raise CaseError(
                f"unknown material {body.material!r}{_suggest(body.material, case.materials)}",
                key=f"{bkey}.material",
            )
        if isinstance(body, DiskBody):
            _check_arcs(body, bkey)
        if isinstance(body, AssemblyBody):
            _check_assembly(case, body, bkey)
        valid = body.boundaries
        for i, bc in enumerate(body.dirichlet):
            dkey = f"{bkey}.dirichlet[{i}]"
            if bc.ux is None and bc.uy is None:
                raise CaseError("give at least one of 'ux', 'uy'", key=dkey)
            if valid is not None and bc.boundary not in valid:
                raise CaseError(
                    f"unknown boundary {bc.boundary!r} of {body.type} {bname!r}"
                    f"{_suggest(bc.boundary, valid)}",
                    key=f"{dkey}.boundary",
                )
            check_amplitude(bc.amplitude, f"{dkey}.amplitude")
        if isinstance(body, (DiskBody, BlockBody)):
            xmin, ymin, xmax, ymax = body.bbox
            for i, rf in enumerate(body.refine):
                rkey = f"{bkey}.refine[{i}]"
                if rf.h > body.h:
                    raise CaseError(
                        f"refine h {_num(rf.h)} exceeds the body's h {_num(body.h)}",
                        key=f"{rkey}.h",
                    )
                (px, py), r = rf.point, rf.radius
                if not (xmin - r <= px <= xmax + r and ymin - r <= py <= ymax + r):
                    raise CaseError(
                        f"point ({_num(px)}, {_num(py)}) lies outside the body's bounding box "
                        f"[{_num(xmin)}, {_num(xmax)}] x [{_num(ymin)}, {_num(ymax)}] "
                        f"(+ radius {_num(r)}); refine points are absolute coordinates",
                        key=f"{rkey}.point",
                    )
        if isinstance(body, MeshBody):
            f = case.resolve(body.file)
            if not f.is_file():
                raise CaseError(f"mesh file not found: {f}", key=f"{bkey}.file")

    _check_overlaps(case)

    for pname, platen in case.platens.items():
        pkey = f"platens.{pname}"
        if not _BODY_NAME.fullmatch(pname):
            raise CaseError(f"platen name {pname!r} must match [A-Za-z0-9_]+", key=pkey)
        if pname in case.bodies:
            raise CaseError(f"platen name {pname!r} is also a body name", key=pkey)
        if math.hypot(*platen.normal) == 0.0:
            raise CaseError("must be a non-zero vector", key=f"{pkey}.normal")
        for a in ("amplitude", "amplitude_x", "amplitude_y"):
            check_amplitude(getattr(platen, a), f"{pkey}.{a}")

    for cname, contact in case.contacts.items():
        ckey = f"contacts.{cname}"
        for role in ("slave", "master"):
            _check_ref(case, getattr(contact, role), f"{ckey}.{role}")
        if contact.slave_ref.kind == "platen":
            raise CaseError(
                f"platen {contact.slave!r} cannot be a slave (a platen has no nodes); "
                "make it the master",
                key=f"{ckey}.slave",
            )
        if contact.slave == contact.master:
            raise CaseError(
                f"slave and master are the same surface {contact.slave!r}", key=f"{ckey}.master"
            )
        for role, ref in (("slave", contact.slave_ref), ("master", contact.master_ref)):
            if ref.kind == "body" and isinstance(case.bodies.get(ref.name), AssemblyBody):
                if role == "master":
                    raise CaseError(f"an assembly ({ref.name!r}) can only be the slave of "
                                    "a contact with a platen", key=f"{ckey}.master")
                if contact.master_ref.kind != "platen":
                    raise CaseError(f"the master of a contact with assembly {ref.name!r} "
                                    "must be a platen (its own disks' contacts are in "
                                    f"[bodies.{ref.name}.contact])", key=f"{ckey}.master")
                if contact.algorithm == "two_pass":
                    raise CaseError("two_pass needs a meshed master; use one_pass or "
                                    "modified against a platen", key=f"{ckey}.algorithm")
        if contact.law not in case.laws:
            raise CaseError(
                f"unknown law {contact.law!r}{_suggest(contact.law, case.laws)}",
                key=f"{ckey}.law",
            )
        law = case.laws[contact.law]
        if contact.bond is not None and not isinstance(law, ElastoplasticLaw | TiedLaw):
            raise CaseError(
                f"a bond needs an elastoplastic law (it carries tension up to the tensile "
                f"yield); law {contact.law!r} is {law.type}",
                key=f"{ckey}.bond",
            )

    for lname, law in case.laws.items():
        if isinstance(law, ElastoplasticLaw) and (law.G is None) == (law.G_FN is None):
            raise CaseError(
                "give exactly one of 'G' (constant shear modulus) and 'G_FN' (force-dependent)",
                key=f"laws.{lname}.G",
            )

    hz = case.verification.hertz
    if hz is not None and hz.contact not in case.contacts:
        raise CaseError(
            f"unknown contact {hz.contact!r}{_suggest(hz.contact, case.contacts)}",
            key="verification.hertz.contact",
        )


def _check_mesh_cache(case: Case) -> None:
    """A case is data: it may not make the program write files outside its own folder. The
    mesh cache it names must lie inside the case file's folder (a shared cache elsewhere is
    the user's choice, set by the environment variable FEM_CONTACT_MESH_CACHE)."""
    mc = case.model.mesh_cache
    if mc is None:
        return
    if mc.strip() == "" or mc.startswith("~"):
        raise CaseError(f"must be a folder inside the case file's folder, got {mc!r}",
                        key="model.mesh_cache")
    base = case.base_dir.resolve()
    where = (base / mc).resolve()
    if not where.is_relative_to(base):
        raise CaseError(
            f"{mc!r} lies outside the case file's folder {base}: a case may write only "
            "inside its own folder (set FEM_CONTACT_MESH_CACHE for a cache elsewhere)",
            key="model.mesh_cache",
        )


def check_runnable(case: Case) -> None:
    """Checks that only a run needs (``fem-contact check`` and ``run`` make them; a case
    used for its data alone need not pass): every body must be held.

    A body is held by a ``dirichlet`` condition, or through a chain of contacts that leads
    to a body with one or to a platen with a displacement-controlled direction (a body held
    only by contacts is fine). A body that nothing holds, or a group of bodies held only by
    each other, can move as a rigid body: the stiffness matrix is singular. A
    force-controlled platen must touch something. Raises one CaseError naming the body or
    platen.
    """
    neighbours: dict[str, set[str]] = {n: set() for n in (*case.bodies, *case.platens)}
    for c in case.contacts.values():
        a, b = c.slave_ref.name, c.master_ref.name
        if a in neighbours and b in neighbours:
            neighbours[a].add(b)
            neighbours[b].add(a)
    held = {n for n, b in case.bodies.items() if b.dirichlet}
    held |= {n for n, p in case.platens.items()
             if "displacement" in (p.control(0)[0], p.control(1)[0])}
    for pname in case.platens:
        if not neighbours[pname] and pname not in held:
            raise CaseError(
                "is force-controlled in x and y but no contact names it: nothing resists "
                "its force", key=f"platens.{pname}")
    seen: set[str] = set()
    for start in (*case.bodies, *case.platens):
        if start in seen:
            continue
        group, todo = [], [start]
        seen.add(start)
        while todo:
            n = todo.pop()
            group.append(n)
            for m in sorted(neighbours[n] - seen):
                seen.add(m)
                todo.append(m)
        if held.intersection(group):
            continue
        body = next((n for n in case.bodies if n in group), None)
        if body is None:
            continue  # only force-controlled platens: reported with their bodies
        if not neighbours[body]:
            raise CaseError(
                "is held by nothing: it has no dirichlet condition and no contact names it, "
                "so it can move freely (give it a dirichlet condition or a contact)",
                key=f"bodies.{body}")
        others = ", ".join(repr(n) for n in sorted(group) if n != body)
        raise CaseError(
            f"is not connected to any support: it has no dirichlet condition, and its "
            f"contacts lead only to {others}, none of which has one or is a "
            "displacement-controlled platen", key=f"bodies.{body}")


def _check_arcs(body: DiskBody, bkey: str) -> None:
    seen: set[str] = set()
    for j, arc in enumerate(body.arcs):
        akey = f"{bkey}.arcs[{j}]"
        if arc.name in RESERVED_ARC_NAMES:
            raise CaseError(f"arc name {arc.name!r} is reserved", key=f"{akey}.name")
        if arc.name in seen:
            raise CaseError(f"duplicate arc name {arc.name!r}", key=f"{akey}.name")
        seen.add(arc.name)
        if arc_length(arc) == 0.0:
            raise CaseError(
                f"arc {arc.name!r} has zero length (start {_num(arc.start)}, "
                f"end {_num(arc.end)} [deg])",
                key=f"{akey}.end",
            )


def _check_ref(case: Case, ref: str, key: str) -> None:
    r = parse_ref(ref)
    if r.kind == "platen":
        if ref in case.platens:
            return
        if ref in case.bodies:
            raise CaseError(
                f"{ref!r} is a body: name one of its boundaries as '{ref}.<boundary>'"
                + (
                    f" ({', '.join(case.bodies[ref].boundaries)})"
                    if case.bodies[ref].boundaries
                    else ""
                ),
                key=key,
            )
        choices = list(case.platens) + [f"{b}.surface" for b in case.bodies]
        raise CaseError(f"unknown platen or surface {ref!r}{_suggest(ref, choices)}", key=key)
    if r.name not in case.bodies:
        raise CaseError(f"unknown body {r.name!r}{_suggest(r.name, case.bodies)}", key=key)
    valid = case.bodies[r.name].boundaries
    if valid is not None and r.boundary not in valid:
        raise CaseError(
            f"unknown boundary {r.boundary!r} of {case.bodies[r.name].type} {r.name!r}"
            f"{_suggest(r.boundary, valid)}",
            key=key,
        )


def _check_overlaps(case: Case) -> None:
    items = [(n, b) for n, b in case.bodies.items()
             if not isinstance(b, MeshBody | AssemblyBody)]
    for j in range(len(items)):
        for i in range(j):
            (na, a), (nb, b) = items[i], items[j]
            why = _overlap(a, b)
            if why:
                raise CaseError(f"overlaps body {na!r} ({why})", key=f"bodies.{nb}")


def _check_packing_keys(body: AssemblyBody, bkey: str) -> None:
    """The keys of the chosen packing are given, the other packings' keys are not (a
    ``jitter`` of 0, as a resolved case file writes it, is no jitter)."""
    given = body.model_fields_set - ({"jitter"} if body.jitter == 0 else set())
    random = body.packing == "random"
    need, other = (("radii", "width", "height"), LATTICE_KEYS + ("jitter",)) if random \
        else (LATTICE_KEYS, RANDOM_KEYS)
    for k in other:
        if k in given:
            owner = ("square / hex" if k in LATTICE_KEYS + ("jitter",) else "random")
            raise CaseError(f"{k!r} does not apply to packing {body.packing!r} (it is a key "
                            f"of packing {owner})", key=f"{bkey}.{k}")
    for k in need:
        if getattr(body, k) is None:
            raise CaseError(f"missing required key (packing {body.packing!r})",
                            key=f"{bkey}.{k}")
    if not random:
        return
    r = body.radii
    if not r:
        raise CaseError("give at least one radius", key=f"{bkey}.radii")
    if len(set(r)) != len(r):
        raise CaseError(f"radii {list(map(_num, r))} repeat a size class", key=f"{bkey}.radii")
    f = body.fractions
    if f is not None:
        if len(f) != len(r):
            raise CaseError(f"{len(f)} fractions for {len(r)} radii (one number fraction per "
                            "size class)", key=f"{bkey}.fractions")
        if sum(f) <= 0:
            raise CaseError("the fractions are all 0", key=f"{bkey}.fractions")
    rmax = max(x for x, fx in zip(r, f or (1.0,) * len(r), strict=True) if fx > 0)
    for k in ("width", "height"):
        if getattr(body, k) < 4 * rmax:
            raise CaseError(f"{k} {_num(getattr(body, k))} is below two of the largest disks "
                            f"(4 x {_num(rmax)})", key=f"{bkey}.{k}")


def _check_assembly(case: Case, body: AssemblyBody, bkey: str) -> None:
    if body.dirichlet:
        raise CaseError("an assembly is held through contacts with platens, not by "
                        "dirichlet conditions", key=f"{bkey}.dirichlet")
    _check_packing_keys(body, bkey)
    c = body.contact
    if c.law not in case.laws:
        raise CaseError(f"unknown law {c.law!r}{_suggest(c.law, case.laws)}",
                        key=f"{bkey}.contact.law")
    if c.bond is not None and not isinstance(case.laws[c.law], ElastoplasticLaw | TiedLaw):
        raise CaseError(f"a bond needs an elastoplastic or tied law; law {c.law!r} is "
                        f"{case.laws[c.law].type}", key=f"{bkey}.contact.bond")
    if body.h_contact is not None and body.h_contact > body.h:
        raise CaseError(f"h_contact {_num(body.h_contact)} exceeds h {_num(body.h)}",
                        key=f"{bkey}.h_contact")
    what = "the smallest radius" if body.packing == "random" else "the radius"
    if body.h > body.r_min:
        raise CaseError(f"h {_num(body.h)} exceeds {what} {_num(body.r_min)}",
                        key=f"{bkey}.h")
    if body.packing != "random" and body.jitter >= 0.25 * body.radius:
        raise CaseError(f"jitter {_num(body.jitter)} m must be below a quarter of the radius "
                        f"({_num(0.25 * body.radius)} m)", key=f"{bkey}.jitter")
    if body.packing == "random":
        # two disks of the smallest class touching each other and a disk of the largest
        # one are 2 asin(r_min / (r_max + r_min)) apart seen from its centre: the closest
        # two neighbours can be (equal disks: 60 deg, as hex)
        f = body.fractions or (1.0,) * len(body.radii)
        r_max = max(r for r, x in zip(body.radii, f, strict=True) if x > 0)
        half = math.degrees(math.asin(body.r_min / (r_max + body.r_min)))
        if body.window > half:
            dflt = "" if "window" in body.model_fields_set else " (the default)"
            raise CaseError(f"window {_num(body.window)} deg{dflt} exceeds half the smallest "
                            f"angle between two neighbours of a disk of radius {_num(r_max)} "
                            f"(asin(r_min / (r_max + r_min)) = {half:.4g} deg): a node "
                            "would belong to two contacts; give a smaller window",
                            key=f"{bkey}.window")
    else:
        half = 45.0 if body.packing == "square" else 30.0
        if body.window > half:
            raise CaseError(f"window {_num(body.window)} deg exceeds half the angle between "
                            f"neighbours of a {body.packing} packing ({_num(half)} deg): a "
                            "node would belong to two contacts", key=f"{bkey}.window")
    if c.bond is not None and body.jitter > 0 and c.bond.tolerance < 4 * body.jitter:
        raise CaseError(f"bond tolerance {_num(c.bond.tolerance)} is below 4 x jitter "
                        f"({_num(4 * body.jitter)}): jittered neighbours would not be bonded",
                        key=f"{bkey}.contact.bond.tolerance")


def _overlap(a: DiskBody | BlockBody, b: DiskBody | BlockBody) -> str | None:
    """Why two bodies overlap (``None`` if they are apart or touch within TOUCH_TOL)."""
    if isinstance(a, BlockBody) and isinstance(b, DiskBody):
        a, b = b, a
    if isinstance(a, DiskBody) and isinstance(b, DiskBody):
        d = math.dist(a.center, b.center)
        rr = a.radius + b.radius
        if d < rr - TOUCH_TOL * rr:
            return f"centre distance {_num(d)} < sum of radii {_num(rr)}"
        return None
    if isinstance(a, DiskBody):  # disk a, block b
        x0, y0, x1, y1 = b.bbox
        cx, cy = a.center
        d = math.hypot(cx - min(max(cx, x0), x1), cy - min(max(cy, y0), y1))
        size = max(a.radius, b.width, b.height)
        if d < a.radius - TOUCH_TOL * size:
            return f"the disk reaches {_num(a.radius - d)} into the block"
        return None
    ax0, ay0, ax1, ay1 = a.bbox
    bx0, by0, bx1, by1 = b.bbox
    w = min(ax1, bx1) - max(ax0, bx0)
    h = min(ay1, by1) - max(ay0, by0)
    size = max(a.width, a.height, b.width, b.height)
    if w > TOUCH_TOL * size and h > TOUCH_TOL * size:
        return f"the blocks intersect over {_num(w)} x {_num(h)}"
    return None


# --------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------


def case_to_dict(case: Case) -> dict[str, Any]:
    """The resolved case (defaults filled) as plain JSON-serialisable data.

    Every key is present; optional values that are unset are ``None``. A table with a
    ``type`` discriminator lists ``type`` first.
    """
    return _type_first(case.model_dump(mode="json"))


def _type_first(x: Any) -> Any:
    if isinstance(x, dict):
        out = {"type": x["type"]} if "type" in x else {}
        out.update((k, _type_first(v)) for k, v in x.items() if k != "type")
        return out
    if isinstance(x, list):
        return [_type_first(v) for v in x]
    return x


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _toml_key(k: Any) -> str:
    k = str(k)
    return k if _BARE_KEY.fullmatch(k) else _toml_str(k)


def _toml_str(s: str) -> str:
    out = ['"']
    for ch in s:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ch == "\r":
            out.append("\\r")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        text = repr(v)
        if "e" not in text and (abs(v) >= 1e6):
            text = f"{Decimal(text).normalize():e}"
        return text
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        items = [f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None]
        return "{" + ", ".join(items) + "}"
    if v is None:
        raise TypeError("TOML cannot represent None inside an array")
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


def dump_toml(d: Mapping[str, Any]) -> str:
    """Write a mapping as TOML. ``None`` values are omitted (TOML has no null)."""
    lines: list[str] = []

    def table(prefix: list[str], tbl: Mapping[str, Any], header: str | None) -> None:
        has_values = any(
            v is not None and not (isinstance(v, Mapping) or _is_table_array(v))
            for v in tbl.values()
        )
        if header is not None and (has_values or not tbl or header.startswith("[[")):
            if lines:
                lines.append("")
            lines.append(header)
        subs = []
        for k, v in tbl.items():
            if v is None:
                continue
            if isinstance(v, Mapping) or _is_table_array(v):
                subs.append((k, v))
            else:
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs:
            path = [*prefix, _toml_key(k)]
            if isinstance(v, Mapping):
                table(path, v, f"[{'.'.join(path)}]")
            else:
                for item in v:
                    table(path, item, f"[[{'.'.join(path)}]]")

    table([], d, None)
    return "\n".join(lines) + "\n"
