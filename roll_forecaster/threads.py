"""
One BLAS and OpenMP thread for the run time's processes, whatever the user's shell holds.

The node's numerical work per tick is small: the in-situ RLS learners' ``dsymv``/``dsyr`` on a
few hundred regressors and the experts' ONNX graphs (whose sessions take one thread by their own
options, ``forecast.model_file.session``). OpenBLAS left to itself starts one worker per core, and
a worker woken by such a call spins between calls: the installed default node in a plain shell
held 87 % of a core on this 2-core machine against 7.5 % with ``OPENBLAS_NUM_THREADS=1`` (issue
30). So every run-time entry point (``node``, ``replay``, ``view``) calls ``limit`` before it
imports numpy: it sets the thread variables of OpenBLAS, OpenMP, MKL and BLIS in its own
environment (each library reads its variable when it loads, scipy's BLAS included, which the
node loads later) and, through ``threadpoolctl``, limits every pool already loaded. The
environment variable ``ROLL_FORECASTER_THREADS`` (default 1) raises it; nothing else in the
shell does. Training and the offline tools do not call it: they keep their threads.
"""

import os

ENV = 'ROLL_FORECASTER_THREADS'
DEFAULT = 1
# The variables the BLAS and OpenMP libraries a Python process may load read when they load.
VARIABLES = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS', 'BLIS_NUM_THREADS',
             'VECLIB_MAXIMUM_THREADS', 'NUMEXPR_NUM_THREADS')


def wanted(environ=None):
    """Return the count ``ROLL_FORECASTER_THREADS`` asks for: a whole number >= 1, else 1."""
    value = (os.environ if environ is None else environ).get(ENV, '').strip()
    try:
        count = int(value)
    except ValueError:
        return DEFAULT
    return count if count >= 1 else DEFAULT


def limit(count=None):
    """
    Hold BLAS and OpenMP to ``count`` threads (default: ``wanted()``) in this process.

    Sets the libraries' variables (for those not loaded yet, and this process's children) and
    limits the pools already loaded. Returns the count.
    """
    count = wanted() if count is None else count
    for name in VARIABLES:
        os.environ[name] = str(count)
    if loaded_pools():
        from threadpoolctl import threadpool_limits
        threadpool_limits(limits=count)
    return count


def loaded_pools():
    """Tell whether a BLAS or OpenMP library may be loaded already (numpy, scipy, torch)."""
    import sys
    return any(name in sys.modules for name in ('numpy', 'scipy', 'torch', 'onnxruntime'))


def pools():
    """
    Return ``[(library, api, threads)]`` of every BLAS and OpenMP pool loaded in this process.

    ``library`` is the file's name (``libscipy_openblas64_-...so``), ``api`` ``blas`` or
    ``openmp``: what ``threadpoolctl`` finds mapped now.
    """
    from threadpoolctl import threadpool_info
    return [(os.path.basename(info['filepath']), info['user_api'], int(info['num_threads']))
            for info in threadpool_info()]


def describe(found=None):
    """Return one line naming each loaded pool and its threads (a ``/diagnostics`` value)."""
    found = pools() if found is None else found
    return ', '.join(f'{library} {api} {threads}' for library, api, threads in found) or 'none'
