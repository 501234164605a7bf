"""The planner's compiled code: numba's ``njit`` with a disk cache that is never stale.

numba caches a compiled function on disk under the hash of *its own* source file, so a
function that calls compiled functions of other modules (the potential field's walk calls
the kernel's projection, rotation and distances) would keep running their old code after
those modules change.  The functions compiled with :func:`njit` here are cached under the
hash of every module of the planner that holds compiled code (``COMPILED_MODULES``): any
change to any of them recompiles all of them, once.

The cache lives in ``__pycache__`` beside the sources when it is writable, else in the
user's cache directory (numba's own two places).  A process loads the compiled code when
it imports the planner's ``plan``, in about half a second (:func:`~.pipeline.warm_up`,
run when :mod:`.pipeline` is imported); the first process after an install or a change compiles it
(about 30 s on 2 cores).
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numba
from numba.core import caching

HERE = Path(__file__).resolve().parent
#: The modules whose compiled functions call each other (the stamp of every one of them).
COMPILED_MODULES = (
    "barriers.py",
    "camera.py",
    "field_kernel.py",
    "image_trajectories.py",
    "interaction_matrix.py",
    "jit.py",
    "parameterization.py",
    "reachability.py",
    "timing_law.py",
)


@functools.cache
def planner_stamp() -> str:
    """The SHA-256 of the compiled modules' sources, in order."""
    h = hashlib.sha256()
    for name in COMPILED_MODULES:
        h.update((HERE / name).read_bytes())
    return h.hexdigest()


def _ours(py_file: str) -> bool:
    return Path(py_file).resolve().parent == HERE and Path(py_file).name in COMPILED_MODULES


class _PlannerStamp:
    """A locator's source stamp: numba's (the function's own file) and the planner's."""

    def get_source_stamp(self) -> Any:
        return (super().get_source_stamp(), planner_stamp())  # type: ignore[misc]

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> Any:
        if not _ours(py_file):
            return None
        return super().from_function(py_func, py_file)  # type: ignore[misc]


def _numba_locator(name: str) -> Any:
    # public names since numba 0.68, underscored before
    return getattr(caching, name, None) or getattr(caching, "_" + name)


_UserProvided: Any = _numba_locator("UserProvidedCacheLocator")
_InTree: Any = _numba_locator("InTreeCacheLocator")
_UserWide: Any = _numba_locator("UserWideCacheLocator")


class UserProvidedLocator(_PlannerStamp, _UserProvided):
    """``NUMBA_CACHE_DIR`` when it is set, with the planner's stamp."""


class InTreeLocator(_PlannerStamp, _InTree):
    """``__pycache__`` beside the sources, with the planner's stamp."""


class UserWideLocator(_PlannerStamp, _UserWide):
    """The user's cache directory, with the planner's stamp."""


def _register() -> None:
    # public since numba 0.68, underscored before
    impl: Any = next(
        getattr(caching, n) for n in ("CacheImpl", "_CacheImpl") if hasattr(caching, n)
    )
    classes = impl._locator_classes
    for cls in (UserWideLocator, InTreeLocator, UserProvidedLocator):
        if cls not in classes:
            classes.insert(0, cls)


_register()


def njit(*args: Any, **kwargs: Any) -> Callable[..., Any]:
    """``numba.njit(..., cache=True, nogil=True)`` under the planner's stamp (module
    docstring).  ``nogil``: a compiled call releases the GIL, so that a long one (a
    potential-field walk can take a second) does not stall the other threads of the
    process -- the service's event loop, which reads the other requests' bodies and
    answers ``/health`` while a plan runs in a worker thread."""
    kwargs.setdefault("cache", True)
    kwargs.setdefault("nogil", True)
    return numba.njit(*args, **kwargs)
