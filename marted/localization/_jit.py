"""A typed ``numba.njit(cache=True, nogil=True)``: mypy sees the decorated function's own signature."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

F = TypeVar("F", bound=Callable[..., Any])


def njit(fn: F) -> F:
    """Compile ``fn`` in nopython mode, cached on disk next to its module.

    ``nogil``: the daemon runs localization in an executor thread; the compiled code lets go
    of the GIL so the 16 ms attitude task on the event loop is not held up by it.
    """
    return cast(F, numba.njit(cache=True, nogil=True)(fn))
