"""Typed errors of fem_contact.

The CLI maps them to exit statuses (DESIGN 3): :class:`CaseError` -> 2 (bad input),
:class:`SolverError` and its subclasses -> 1 (ran but did not complete).
Library code raises these and never prints or exits.
"""

from __future__ import annotations


class FemContactError(Exception):
    """Base class of every error fem_contact raises on purpose."""


class CaseError(FemContactError):
    """Bad input: a case file, a key, a value or a file it names.

    ``key`` is the dotted key path (``bodies.top.radius``) or file that is at fault.
    """

    def __init__(self, message: str, key: str | None = None):
        self.key = key
        super().__init__(f"{key}: {message}" if key else message)


class MeshError(CaseError):
    """A mesh that cannot be made or read, or lacks a named boundary."""


class SolverError(FemContactError):
    """The analysis ran but could not complete (results up to the last converged step kept)."""


class ConvergenceError(SolverError):
    """Newton did not converge (after the allowed cut-backs)."""


class ReturnMappingError(SolverError):
    """A contact law's local return mapping failed at some contact points."""

    def __init__(self, message: str, points=None):
        self.points = points
        super().__init__(message)


class SingularTangentError(SolverError):
    """The global tangent is singular (e.g. an unsupported rigid-body mode)."""


def caused_by_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` is Ctrl-C (KeyboardInterrupt), or an error it caused. A
    KeyboardInterrupt raised in Python code that compiled code called back into (numba
    unpickling a kernel's constants the first time it runs) reaches the caller as a
    ``SystemError`` ("returned a result with an exception set") whose cause chain holds
    it (seen in CI: a SIGINT during a run's first low-rank update exited 1 with a
    traceback instead of 130); numba's compiler may wrap it in an error of its own."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False
