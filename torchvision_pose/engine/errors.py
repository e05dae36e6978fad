"""The engine's exception types: each one names what went wrong and what is left intact.

The CLI catches :data:`USER_ERRORS` and prints the message without a traceback; anything else is
a bug and keeps its traceback.
"""

from __future__ import annotations

__all__ = ["CheckpointError", "IncompatibleCheckpointError", "NonFiniteLossError", "FeatureCacheTooLargeError",
           "USER_ERRORS"]


class CheckpointError(RuntimeError):
    """A checkpoint could not be written or read (missing, corrupt, unsafe, or the disk failed)."""


class IncompatibleCheckpointError(CheckpointError, ValueError):
    """A checkpoint holds another architecture or another ObjectSet than the one asked for; the
    message lists what differs."""


class NonFiniteLossError(FloatingPointError):
    """A loss term, the gradient (``terms == ["gradient"]``) or, before a checkpoint, the weights
    (``["parameters"]``) became NaN or infinite; the message names what, the step and the
    diagnostic file written for it (none for the weights)."""

    def __init__(self, message: str, *, terms: list[str], step: int, diagnostic: str | None) -> None:
        super().__init__(message)
        self.terms = terms
        self.step = step
        self.diagnostic = diagnostic


class FeatureCacheTooLargeError(MemoryError):
    """The feature cache would not fit in the memory it may use (a choice of sizes the user can
    change, unlike a ``MemoryError`` from an allocation, which stays a bug report)."""


USER_ERRORS: tuple[type[BaseException], ...] = (
    CheckpointError, NonFiniteLossError, FeatureCacheTooLargeError, FileNotFoundError, FileExistsError,
    NotADirectoryError, PermissionError,
    ValueError, TypeError,
)
