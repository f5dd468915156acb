"""Shape and dtype checks shared by the public entry points.

Shapes are written as strings of dimension letters from the glossary in ``docs/architecture.md``
(N points, T frames, P people, V vertices, F faces, H height, W width) or integers, e.g.
``"N,T,2"``. The same letter must have the same size across all arrays checked with one
``dims`` dictionary.
"""

import numpy as np

from .errors import InputError

__all__ = ["as_array", "as_array_like", "as_frames"]


def as_array(value, name: str, spec: str, dims: dict | None = None, dtype=None) -> np.ndarray:
    """Coerce ``value`` to an array and check its shape against ``spec``.

    Parameters
    ----------
    value : array_like
    name : str
        Argument name used in the error message.
    spec : str
        Comma-separated dimensions: a letter binds a size, an integer fixes one, ``*`` is free.
    dims : dict, optional
        Letter -> size bindings shared between calls; updated in place.
    dtype : numpy dtype, optional
        Cast to this dtype (``np.asarray(value, dtype)``).

    Raises
    ------
    TypeError
        If the value cannot be converted to a numeric array.
    InputError
        If the rank or a dimension does not match; the message gives expected vs actual.
    """
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: cannot convert {type(value).__name__} to an array: {exc}") from exc
    if arr.dtype == object:
        raise TypeError(f"{name}: expected a numeric array, got dtype object")
    _check_shape(arr.shape, name, spec, dims)
    return arr


def _check_shape(shape: tuple, name: str, spec: str, dims: dict | None) -> None:
    parts = [p.strip() for p in spec.split(",")] if spec else []
    if len(shape) != len(parts):
        raise InputError(f"{name}: expected shape ({spec}), got {shape}")
    bound = {} if dims is None else dims
    for axis, (part, size) in enumerate(zip(parts, shape)):
        if part == "*":
            continue
        if part.isdigit():
            if size != int(part):
                raise InputError(f"{name}: expected shape ({spec}), got {shape} (axis {axis})")
            continue
        if part in bound and bound[part] != size:
            raise InputError(
                f"{name}: expected shape ({spec}) with {part}={bound[part]}, got {shape}"
            )
        bound[part] = size


def as_array_like(value, name: str, spec: str, dims: dict | None = None, dtype_kind: str | None = None):
    """Check the shape of an array-like without loading it (a Zarr array, a lazily posed mesh
    sequence, or a NumPy array); anything else goes through :func:`as_array`.

    Large per-frame inputs (frames, flows, vertices) are read one frame or window at a time, so
    they stay on disk until needed. ``dtype_kind``: required ``numpy.dtype.kind`` (e.g. ``"u"``).
    """
    if not (hasattr(value, "shape") and hasattr(value, "dtype") and hasattr(value, "__getitem__")):
        value = as_array(value, name, spec, dims)
    shape = tuple(int(s) for s in value.shape)
    if dtype_kind is not None and np.dtype(value.dtype).kind not in dtype_kind:
        raise InputError(f"{name}: expected dtype kind {dtype_kind!r}, got {value.dtype}")
    _check_shape(shape, name, spec, dims)
    return value


def as_frames(frames, name: str = "frames", dims: dict | None = None, spec: str = "T,H,W,3"):
    """Video frames (T, H, W, 3) uint8 RGB, left lazy when they already are uint8 (a Zarr array
    from the cache is read frame by frame); other inputs are converted to a uint8 array."""
    if getattr(frames, "dtype", None) == np.uint8 and hasattr(frames, "shape"):
        return as_array_like(frames, name, spec, dims)
    return as_array(frames, name, spec, dims, dtype=np.uint8)
