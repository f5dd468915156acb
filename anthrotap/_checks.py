"""Shape and dtype checks shared by the public entry points.

Shapes are written as strings of dimension letters from the glossary in ``docs/architecture.md``
(N points, T frames, P people, V vertices, F faces, H height, W width) or integers, e.g.
``"N,T,2"``. The same letter must have the same size across all arrays checked with one
``dims`` dictionary.
"""

import numpy as np

from .errors import InputError

__all__ = ["as_array"]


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
    parts = [p.strip() for p in spec.split(",")] if spec else []
    if arr.ndim != len(parts):
        raise InputError(f"{name}: expected shape ({spec}), got {arr.shape}")
    bound = {} if dims is None else dims
    for axis, (part, size) in enumerate(zip(parts, arr.shape)):
        if part == "*":
            continue
        if part.isdigit():
            if size != int(part):
                raise InputError(f"{name}: expected shape ({spec}), got {arr.shape} (axis {axis})")
            continue
        if part in bound and bound[part] != size:
            raise InputError(
                f"{name}: expected shape ({spec}) with {part}={bound[part]}, got {arr.shape}"
            )
        bound[part] = size
    return arr
