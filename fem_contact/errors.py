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
