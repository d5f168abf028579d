"""Views into the flat state buffers, cheap enough for the per-step kernels.

Compiled code keeps a reference count on every array view it holds; a kernel that names fifteen
views of its buffers pays for thirty atomic count updates per call, which was most of the cost of
a CQI step. Inside compiled code :func:`strided` therefore builds views that hold no reference
(the buffers are the kernel's own arguments, alive for the whole call, and no view leaves the
kernel). In plain Python (and with ``NUMBA_DISABLE_JIT=1``) the same function is an ordinary,
bounds-checked ``as_strided`` view.

The view helpers here and the ``*_views`` functions built on them are ``register_jitable``:
compiled when a kernel calls them, plain Python when Python calls them, so a view without a
reference count never reaches Python.

Nothing in the package asks numba to inline at its IR level (``inline="always"``): after such an
inlining numba runs a dead-code pass that drops writes through arrays it cannot prove to alias
an argument, and these views are exactly such arrays. LLVM still inlines the small helpers.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, overload, register_jitable
from numba.np.arrayobj import make_array, populate_array


def strided(buf: np.ndarray, start: int, shape: tuple[int, ...], strides: tuple[int, ...]) -> np.ndarray:
    """A view of ``buf`` from element ``start`` with the given shape and byte strides."""
    extent = 1 + sum((n - 1) * s for n, s in zip(shape, strides, strict=True)) // buf.itemsize if all(shape) else 0
    if start < 0 or start + extent > buf.shape[0]:
        raise IndexError(f"view of {extent} elements at {start} overruns a buffer of {buf.shape[0]}")
    return np.lib.stride_tricks.as_strided(buf[start:], shape=shape, strides=strides)


@intrinsic
def _unowned_view(typingctx: Any, buf: Any, start: Any, shape: Any, strides: Any) -> Any:
    sig = types.Array(buf.dtype, len(shape), "A")(buf, start, shape, strides)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        source = make_array(signature.args[0])(context, builder, args[0])
        out = make_array(signature.return_type)(context, builder)
        populate_array(
            out,
            data=builder.gep(source.data, [args[1]]),
            shape=cgutils.unpack_tuple(builder, args[2]),
            strides=cgutils.unpack_tuple(builder, args[3]),
            itemsize=source.itemsize,
            meminfo=None,
        )
        return out._getvalue()

    return sig, codegen


@overload(strided)
def _strided_compiled(buf, start, shape, strides):  # type: ignore[no-untyped-def]
    def impl(buf, start, shape, strides):  # type: ignore[no-untyped-def]
        return _unowned_view(buf, start, shape, strides)

    return impl


@register_jitable
def vector(buf, start, n):
    return strided(buf, start, (n,), (buf.itemsize,))


@register_jitable
def matrix(buf, start, rows, cols):
    size = buf.itemsize
    return strided(buf, start, (rows, cols), (cols * size, size))


@register_jitable
def tensor3(buf, start, n0, n1, n2):
    size = buf.itemsize
    return strided(buf, start, (n0, n1, n2), (n1 * n2 * size, n2 * size, size))


@register_jitable
def tensor4(buf, start, n0, n1, n2, n3):
    size = buf.itemsize
    return strided(buf, start, (n0, n1, n2, n3), (n1 * n2 * n3 * size, n2 * n3 * size, n3 * size, size))
