"""The project's exceptions, all under one base so callers can catch them together."""

from __future__ import annotations


class BimanualCmpError(Exception):
    """Base of every error this package raises on purpose."""


class InputError(BimanualCmpError, ValueError):
    """An argument has the wrong shape, a non-finite value, or a value outside its range."""


class UnknownNameError(BimanualCmpError, KeyError):
    """A name (arm, variant, run id, CMP id) that is not one of the known choices."""

    def __init__(self, kind: str, name: object, choices: list[str] | tuple[str, ...]) -> None:
        self.kind = kind
        self.name = name
        self.choices = tuple(choices)
        super().__init__(f"unknown {kind} {name!r}; choose one of: {', '.join(self.choices)}")

    def __str__(self) -> str:  # KeyError would quote the message otherwise
        return str(self.args[0])


class WorkspaceError(BimanualCmpError):
    """An inverse-kinematics target the arms cannot reach (or a solve that does not converge)."""


class ModelMismatchError(BimanualCmpError):
    """A stored artefact (a CMP) was made for a different robot model."""


class StorageError(BimanualCmpError):
    """A stored file is missing, corrupt or cannot be written."""


class DivergenceError(BimanualCmpError):
    """The simulation produced non-finite or runaway values."""


class SweepAbortedError(BimanualCmpError):
    """A sweep cannot go on: a worker died or could not start, or the cluster went away; the finished
    cases are kept, a rerun resumes."""
