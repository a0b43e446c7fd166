"""Optional numba compilation.

The models and the Kalman core are written once, as plain scalar Python over numpy arrays, and
compiled with numba when it is installed (the ``fast`` extra).  Without numba the very same
functions run as ordinary Python (slow but identical results), so there is one implementation
of the maths.  Set ``MAGHEADING_NO_JIT=1`` to force the interpreted path (used by tests to check
both agree).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from types import ModuleType
from typing import Any

numba: ModuleType | None
try:  # pragma: no cover - depends on the environment
    if os.environ.get("MAGHEADING_NO_JIT"):
        raise ImportError
    numba = importlib.import_module("numba")

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False


def jit(func: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit(cache=True, fastmath=False)`` when numba is available, else identity."""
    if numba is not None:
        return numba.njit(cache=True)(func)
    return func


def jit_inline(func: Callable[..., Any]) -> Callable[..., Any]:
    """Like :func:`jit`, inlined into compiled callers (small helpers of the inner loop)."""
    if numba is not None:
        return numba.njit(cache=True, inline="always")(func)
    return func


def jit_parallel(func: Callable[..., Any]) -> Callable[..., Any]:
    """Parallel (``prange``) compilation when numba is available, else identity."""
    if numba is not None:
        return numba.njit(cache=True, parallel=True)(func)
    return func


prange: Callable[..., Any]
if numba is not None:
    prange = numba.prange
else:  # pragma: no cover
    prange = range
