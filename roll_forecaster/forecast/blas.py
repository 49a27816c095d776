"""
The two BLAS routines of the in-situ RLS update, ``dsymv`` and ``dsyr``, from scipy's wrapper.

The update of an RLS covariance P (n = 81, 161 and 161 for the default node's three learners)
is a symmetric matrix-vector product and a symmetric rank-1 update. numpy has neither: with its
``@``, ``outer`` and in-place arithmetic the update makes five passes over the whole n x n
matrix; ``dsymv`` and ``dsyr`` make one each over its upper triangle (n = 161: 134 against 67 µs
per update, warm, on this 2-core machine).

``scipy.linalg.blas`` is where scipy offers them, but importing it imports all of
``scipy.linalg`` first: 0.53 s here, half of the node's start-up. What it re-exports is the
extension module ``scipy.linalg._fblas`` (f2py, linked against scipy's own BLAS), which loads
alone in 10 ms; so ``routines`` loads that file by its path, registered under its own name (a
later ``import scipy.linalg`` in the same process takes the same module), and falls back to
``scipy.linalg.blas`` where the file is not where scipy 1.17 puts it. test_online.py checks
the update against the textbook one and the fallback; test_runtime.py, in a fresh interpreter,
that the node's imports and an update leave ``scipy.linalg`` out and that the routines are
``scipy.linalg.blas``'s own.
"""

import functools
import importlib.machinery
import importlib.util
import pathlib
import sys

MODULE = 'scipy.linalg._fblas'


@functools.lru_cache(maxsize=None)
def routines():
    """Return (dsymv, dsyr): scipy's f2py wrappers of the BLAS routines."""
    module = sys.modules.get(MODULE) or _load_by_path()
    if module is None:
        from scipy.linalg import blas as module
    return module.dsymv, module.dsyr


def _load_by_path():
    """Load ``scipy.linalg._fblas`` from its file without importing scipy; None if not found."""
    spec = importlib.util.find_spec('scipy')  # finds the package without running it
    if spec is None or not spec.submodule_search_locations:
        return None
    suffixes = tuple(importlib.machinery.EXTENSION_SUFFIXES)
    for folder in spec.submodule_search_locations:
        for path in sorted(pathlib.Path(folder, 'linalg').glob('_fblas.*')):
            if path.name.endswith(suffixes):
                loader = importlib.machinery.ExtensionFileLoader(MODULE, str(path))
                module_spec = importlib.util.spec_from_file_location(MODULE, path, loader=loader)
                module = importlib.util.module_from_spec(module_spec)
                loader.exec_module(module)
                sys.modules[MODULE] = module
                return module
    return None
