"""The simulate command: outputs in the contract's formats, determinism, one-line errors."""
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from roll_forecaster import CHANNELS
from roll_forecaster.data import bagio
from roll_forecaster.data.dataset import load_series

REPO = pathlib.Path(__file__).resolve().parents[2]


def simulate(*args):
    return subprocess.run([sys.executable, '-m', 'roll_forecaster.simulate', *map(str, args)],
                          cwd=REPO, capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))


@pytest.fixture(scope='module')
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp('sim')
    result = simulate('--heading', 120, '--duration', 6, '--seed', 4, '--noise', 'sea',
                      '--name', 'short', '--out', out, '--quiet')
    assert result.returncode == 0, result.stderr
    return out


def test_series_file_follows_the_contract(short_run):
    series = load_series(short_run / 'short.npz')
    assert series.channels == CHANNELS
    assert series.dt == pytest.approx(0.1)
    assert len(series.time) == 61 and np.allclose(np.diff(series.time), 0.1)
    assert series.scenario['heading_deg'] == 120.0 and series.scenario['seed'] == 4
    assert series.scenario['noise']['roll_white_deg'] == pytest.approx(0.1)
    assert 'stand-in' in series.scenario['stand_in_for']
    truth = load_series(short_run / 'truth' / 'short.npz')
    noise = series.values - truth.values
    assert 0 < np.std(noise[:, 0]) < np.deg2rad(0.5)
    assert 0 < np.std(noise[:, 1]) < 0.03
    index = json.loads((short_run / 'scenarios.json').read_text())
    assert index[0]['name'] == 'short'


def test_bag_matches_the_series(short_run):
    bag = bagio.read_bag(short_run / 'short')
    series = load_series(short_run / 'short.npz')
    t, roll = bag.channels['roll']
    assert len(t) == 601 and len(bag.channels['wave_bow'][0]) == 121
    origin = bag.scenario['stamp_origin']
    np.testing.assert_allclose(np.interp(series.time, t - origin, roll), series.values[:, 0],
                               atol=1e-6)
    gt, gz = bag.channels['wave_starboard']
    np.testing.assert_allclose(np.interp(series.time, gt - origin, gz), series.values[:, 3],
                               atol=1e-6)
    assert list(bag.channels) == [*CHANNELS, 'roll_rate']  # the IMU carries angular velocity
    np.testing.assert_array_equal(bag.channels['roll_rate'][0], t)
    assert 'hardware' not in bag.scenario  # no hardware-like option: nominal streams


def test_hardware_like_run_from_the_command_line(tmp_path):
    result = simulate('--heading', 120, '--duration', 6, '--seed', 4, '--noise', 'sea',
                      '--imu-rate', 10.8, '--jitter', 0.08, '--dropout', '2:1', '--imu-only',
                      '--name', 'hw', '--out', tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'noise-free (no --noise-gyro-dps)' in result.stdout  # says so
    bag = bagio.read_bag(tmp_path / 'hw')
    assert list(bag.channels) == ['roll', 'roll_rate']
    t = bag.channels['roll'][0] - bag.scenario['stamp_origin']
    assert np.median(np.diff(t)) == pytest.approx(1 / 10.8, rel=0.02)
    assert np.all(np.diff(t) > 0) and not np.any((t >= 2) & (t <= 3))
    assert bag.scenario['hardware']['jitter_fraction'] == 0.08
    assert load_series(tmp_path / 'hw.npz').channels == CHANNELS  # the grid keeps all four


def test_deterministic_by_seed(short_run, tmp_path):
    result = simulate('--heading', 120, '--duration', 6, '--seed', 4, '--noise', 'sea',
                      '--name', 'short', '--out', tmp_path, '--quiet', '--no-bags')
    assert result.returncode == 0, result.stderr
    a = load_series(short_run / 'short.npz').values
    b = load_series(tmp_path / 'short.npz').values
    np.testing.assert_array_equal(a, b)
    assert not (tmp_path / 'short').exists()


@pytest.mark.parametrize('args,needle', [
    (['--heading', '400'], 'heading'),
    (['--heading', 'north'], 'heading'),
    (['--duration', '-1'], 'duration'),
    (['--hs', '0'], 'hs'),
    (['--jitter', '0.7'], 'jitter'),
    (['--dropout', '5'], 'dropout'),
    (['--channels', 'wave_bow'], 'channels'),
    (['--gauge-rates', 'bow=-5'], 'gauge-rates'),
])
def test_bad_arguments_give_one_line_and_nonzero_exit(tmp_path, args, needle):
    result = simulate(*args, '--out', tmp_path / 'o')
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert needle in lines[-1]
    assert 'Traceback' not in result.stderr
    if 'north' not in args:
        assert len(lines) == 1


def test_unwritable_output_is_one_line(tmp_path):
    blocker = tmp_path / 'file'
    blocker.write_text('not a directory')
    result = simulate('--duration', 2, '--out', blocker / 'sub')
    assert result.returncode != 0
    assert len(result.stderr.strip().splitlines()) == 1
    assert 'not writable' in result.stderr


def test_the_write_check_leaves_another_runs_probe_alone(tmp_path):
    # Two runs started at once into one new directory: each checks with a probe of its own
    # (the probe of a shared name was removed by the other run, and one of them failed).
    from roll_forecaster.sim import batch
    (tmp_path / '.simulate_write_test').mkdir()  # a name the check must not depend on
    assert batch.check_out(tmp_path) == tmp_path
    assert sorted(p.name for p in tmp_path.iterdir()) == ['.simulate_write_test']
