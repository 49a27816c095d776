"""Interval calibration of real model files, and the coverage check on fresh series."""
import json

import numpy as np
import pytest
from roll_forecaster import CHANNELS, intervals
from roll_forecaster.forecast import conformal
from roll_forecaster.training import artifact
from synthetic import calibration_series
import torch


class HoldLastRoll(torch.nn.Module):
    """Persistence as a TorchScript model: every step repeats the newest roll."""

    def __init__(self, p: int):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, -1, 0:1].repeat(1, self.p)


@pytest.fixture
def model(tmp_path):
    path = tmp_path / 'hold.pt'
    artifact.save(HoldLastRoll(5), {'arch': 'persistence', 'd': 8, 'p': 5, 'dt': 0.1,
                                    'channels': list(CHANNELS)}, path)
    return path


def test_calibration_is_stored_in_the_model_file_and_keeps_the_module(model, tmp_path):
    data = [calibration_series(tmp_path / f'calib_{i}.npz', i) for i in range(2)]
    before = artifact.load(model)[0](torch.ones(2, 8, 4))
    assert intervals.main(['calibrate', str(model), '--data', *data]) == 0
    module, meta = artifact.load(model)
    torch.testing.assert_close(module(torch.ones(2, 8, 4)), before)
    calibration = meta['intervals']
    assert calibration['scale'] == 'roll_rms'  # the errors here grow with the amplitude
    assert calibration['spearman_abs_residual_vs_roll_rms'] > conformal.NORMALISE_ABOVE
    assert set(calibration['levels']) == {'0.5', '0.9', '0.95'}
    assert all(len(q) == 5 for q in calibration['levels'].values())
    assert np.all(np.diff(calibration['levels']['0.9']) > 0)  # wider further ahead


def test_coverage_on_fresh_series_is_near_nominal(model, tmp_path):
    calib = [calibration_series(tmp_path / f'calib_{i}.npz', i) for i in range(3)]
    check = [calibration_series(tmp_path / f'check_{i}.npz', 10 + i) for i in range(3)]
    intervals.main(['calibrate', str(model), '--data', *calib])
    out = tmp_path / 'docs'
    assert intervals.main(['check', '--models', str(model), '--check', *check,
                           '--out', str(out)]) == 0
    report = json.loads((out / 'intervals.json').read_text())
    for level, values in report['models']['hold.pt']['coverage']['90']['levels'].items():
        assert np.all(np.abs(np.asarray(values['coverage']) - float(level)) < 0.04)
    assert (out / 'figures' / 'res_intervals_hold.png').stat().st_size > 10000
    assert 'Worst per-step coverage error' in (out / 'intervals.md').read_text()


def test_an_uncalibrated_model_is_refused_in_one_line(model, tmp_path, capsys):
    check = [calibration_series(tmp_path / 'check.npz', 5, n=500)]
    assert intervals.main(['check', '--models', str(model), '--check', *check]) == 2
    assert 'not calibrated' in capsys.readouterr().err
