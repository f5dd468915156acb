"""Exceptions raised by the AnthroTAP library.

Every error that comes from bad input names the file (or argument) and the problem, so that a
dataset run can report one bad video and go on with the others.
"""

__all__ = ["AnthroTAPError", "InputError", "VideoError", "BodyModelError"]


class AnthroTAPError(Exception):
    """Base class of all errors raised by :mod:`anthrotap`."""


class InputError(AnthroTAPError, ValueError):
    """An input (file, array, parameter) is malformed; the message says which and why."""


class VideoError(InputError):
    """A video file or frame folder is missing, unreadable, truncated or empty."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):  # picklable across processes (Dask workers)
        return (type(self), (self.path, self.problem))


class BodyModelError(AnthroTAPError):
    """The body model could not be built or loaded."""
