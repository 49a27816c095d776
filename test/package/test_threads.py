"""
The run time holds BLAS and OpenMP to one thread by itself; training keeps its threads (issue 30).

Each check runs in a fresh interpreter with a hostile shell (``OPENBLAS_NUM_THREADS=8``,
``OMP_NUM_THREADS=8``), as a user's may be: the run-time entry modules (``node``, ``replay``,
``view``) then load numpy, scipy's BLAS (the RLS learners' ``dsymv``/``dsyr``) and ONNX
Runtime, and ``threadpoolctl`` reports from inside what every pool runs. No timing: the counts.
"""
import json
import os
import subprocess
import sys

import pytest
from roll_forecaster import threads
from roll_forecaster.ros import rig

HOSTILE = {'OPENBLAS_NUM_THREADS': '8', 'OMP_NUM_THREADS': '8', 'MKL_NUM_THREADS': '8'}
PROBE = """
import json, sys
import roll_forecaster.{module}
import numpy
from roll_forecaster import threads
from roll_forecaster.forecast import blas
blas.routines()  # scipy's BLAS, as the RLS learners load it
import onnxruntime  # noqa
numpy.ones((300, 300)) @ numpy.ones((300, 300))  # a BLAS call large enough for workers
print(json.dumps({{'pools': threads.pools(), 'env': {{k: v for k, v in __import__('os').environ.items()
                                                   if k in threads.VARIABLES}}}}))
"""


def probe(module, **env):
    result = subprocess.run([sys.executable, '-c', PROBE.format(module=module)],
                            env=dict(os.environ, **env), capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.splitlines()[-1])


@pytest.mark.parametrize('module', ['node', 'replay', 'view'])
def test_a_run_time_entry_point_runs_one_blas_thread_in_a_hostile_shell(module):
    found = probe(module, **HOSTILE)
    apis = {api for _, api, _ in found['pools']}
    assert 'blas' in apis, found  # numpy's and scipy's OpenBLAS both loaded
    assert len([p for p in found['pools'] if p[1] == 'blas']) >= 2, found
    assert all(count == 1 for _, _, count in found['pools']), found
    assert all(found['env'][name] == '1' for name in threads.VARIABLES), found


def test_roll_forecaster_threads_raises_the_limit():
    found = probe('node', ROLL_FORECASTER_THREADS='2', **HOSTILE)
    expected = min(2, os.cpu_count())  # OpenBLAS runs at most one thread per core
    assert all(count == expected for _, api, count in found['pools'] if api == 'blas'), found
    assert found['env']['OPENBLAS_NUM_THREADS'] == '2'


def test_training_keeps_its_threads():
    """The training tool's import sets no limit: torch and BLAS keep what the shell gives."""
    script = ('import json, os, torch, roll_forecaster.train; '
              'from roll_forecaster import threads; '
              "print(json.dumps([torch.get_num_threads(), os.environ.get('OPENBLAS_NUM_THREADS'),"
              ' threads.pools()]))')
    env = {k: v for k, v in os.environ.items() if k not in threads.VARIABLES}
    result = subprocess.run([sys.executable, '-c', script], env=env, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    torch_threads, variable, pools = json.loads(result.stdout.splitlines()[-1])
    assert torch_threads == os.cpu_count() and variable is None
    assert max(count for _, _, count in pools) == os.cpu_count(), pools


@pytest.mark.parametrize('value, count', [('', 1), ('0', 1), ('-3', 1), ('two', 1), ('1', 1),
                                          ('4', 4), (' 2 ', 2)])
def test_the_variable_is_read_as_a_whole_number_of_at_least_one(value, count):
    assert threads.wanted({threads.ENV: value}) == count
    assert threads.wanted({}) == 1


def test_the_bench_starts_the_entry_points_without_thread_variables():
    env = dict(os.environ, PATH='/bin', ROLL_FORECASTER_THREADS='3', **HOSTILE)
    clean = rig.clean_environment(env)
    assert clean['PATH'] == '/bin'
    assert not set(clean) & {*threads.VARIABLES, threads.ENV}
