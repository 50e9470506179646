"""numpy arrays whose data start on a 64-byte boundary, as torch's CPU allocator places every tensor.

The learner's weights, replay buffers and the torch path's inputs live in such arrays: the compiled kernel
reads them as they are, and the torch path views them with ``torch.from_numpy``, so MKL sees the layout
(alignment, strides) a torch-allocated tensor of that shape would have.
"""

from __future__ import annotations

import math

import numpy as np

ALIGN = 64


def empty(shape: tuple[int, ...], dtype: np.dtype | type = np.float32) -> np.ndarray:
    """An uninitialised C-contiguous array of ``shape`` whose first element is ``ALIGN``-byte aligned."""
    dtype = np.dtype(dtype)
    nbytes = math.prod(shape) * dtype.itemsize
    raw = np.empty(nbytes + ALIGN, dtype=np.uint8)
    start = -raw.__array_interface__["data"][0] % ALIGN
    return raw[start : start + nbytes].view(dtype).reshape(shape)


def zeros(shape: tuple[int, ...], dtype: np.dtype | type = np.float32) -> np.ndarray:
    """:func:`empty`, filled with zeros."""
    out = empty(shape, dtype)
    out.fill(0)
    return out


def copy(a: np.ndarray) -> np.ndarray:
    """An aligned C-contiguous copy of ``a``."""
    out = empty(a.shape, a.dtype)
    np.copyto(out, a)
    return out
