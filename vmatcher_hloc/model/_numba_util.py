"""Shared pieces of the numba CPU kernels: bit casts for bf16 / float32 and a thread split for nogil kernels.

Importing this module requires numba (the kernels' modules are imported lazily and fall back to PyTorch).

Items are split over Python threads running the nogil kernel rather than numba's ``parallel=True``: the
workers of numba's 'omp' threading layer (without TBB) keep spinning and starve the PyTorch ops that follow,
and its 'workqueue' layer aborts the process on concurrent calls from several threads.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic, overload


@intrinsic
def i32_as_f32(typingctx, x):  # noqa: ARG001 (numba intrinsic signature)
    """Reinterpret the bits of an int32 as a float32."""
    sig = types.float32(types.int32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return sig, codegen


@intrinsic
def f32_as_u32(typingctx, x):  # noqa: ARG001 (numba intrinsic signature)
    """Reinterpret the bits of a float32 as a uint32."""
    sig = types.uint32(types.float32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return sig, codegen


@njit(inline="always", cache=True)
def bf16_to_f32(bits):
    """bf16 (its uint16 bits) -> float32, exact."""
    return i32_as_f32(np.int32(bits) << np.int32(16))


@njit(inline="always", cache=True)
def f32_to_bf16(x):
    """float32 -> bf16 bits, rounded to nearest even as torch rounds."""
    u = f32_as_u32(x)
    return np.uint16((u + np.uint32(0x7FFF) + ((u >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16))


def load_f32(value):  # noqa: ARG001 (numba overload below)
    """An element of a float32 array, or of a bf16 array held as uint16 bits, as float32 (in kernels)."""
    raise NotImplementedError("numba kernels only")


@overload(load_f32, inline="always")
def _load_f32(value):
    if isinstance(value, types.Integer):
        return lambda value: bf16_to_f32(value)
    return lambda value: value


def store_f32(array, index, value):  # noqa: ARG001 (numba overload below)
    """``array[index] = value`` for a float32 array, or rounded to bf16 for a uint16 (bf16 bits) array."""
    raise NotImplementedError("numba kernels only")


@overload(store_f32, inline="always")
def _store_f32(array, index, value):
    if isinstance(array.dtype, types.Integer):
        def store(array, index, value):
            array[index] = f32_to_bf16(value)
        return store

    def store_plain(array, index, value):
        array[index] = value
    return store_plain


_pool: list = [None, 0]  # [executor, its worker count]


def run_split(kernel: Callable[..., None], items: int, threads: int, *args: Any) -> None:
    """``kernel(*args, start, stop)`` over [0, items) in ``threads`` contiguous blocks (the caller runs
    the first one). Kernels write disjoint slices of their output, so the split does not change results."""
    threads = max(1, min(threads, items))
    if threads == 1:
        kernel(*args, 0, items)
        return
    if _pool[1] < threads - 1:
        if _pool[0] is not None:
            _pool[0].shutdown(wait=False)
        _pool[0] = ThreadPoolExecutor(threads - 1, thread_name_prefix="vmatcher-numba")
        _pool[1] = threads - 1
    bounds = [items * k // threads for k in range(threads + 1)]
    futures = [_pool[0].submit(kernel, *args, bounds[k], bounds[k + 1]) for k in range(1, threads)]
    kernel(*args, bounds[0], bounds[1])
    for f in futures:
        f.result()
