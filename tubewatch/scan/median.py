"""``np.median``, the same values several times faster.

``np.median`` partitions at both middle ranks and at the last (for its NaN check) in one call,
which costs several times a partition at the upper middle rank alone; the lower middle value
is then the largest of the part below it. The middle values are averaged by ``np.mean`` as
``np.median`` averages them (the same reduction of the same one or two values, so the same
result to the bit, signed zeros included). Anything else (NaN, integers, empty input, another
axis) goes to ``np.median`` itself.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray


def median(a: NDArray[Any], axis: int = -1, keepdims: bool = False) -> Any:
    """``np.median(a, axis=axis, keepdims=keepdims)`` of a float array (shape (..., n)) along
    its last axis: a numpy scalar for 1-D input, else an array of a's dtype."""
    a = np.asarray(a)
    if a.dtype.kind != "f" or a.ndim == 0 or a.shape[-1] == 0 or axis not in (-1, a.ndim - 1):
        return np.median(a, axis=axis, keepdims=keepdims)
    n = a.shape[-1]
    k = n // 2
    part = np.partition(a, k, axis=-1)
    # NaN sorts last: if there is any, one lies at or after rank k.
    if np.isnan(part[..., k:]).any():
        return np.median(a, axis=axis, keepdims=keepdims)
    if n % 2:
        middle = part[..., k : k + 1]
    else:
        middle = np.stack([part[..., :k].max(axis=-1), part[..., k]], axis=-1)
    return np.mean(middle, axis=-1, keepdims=keepdims)
