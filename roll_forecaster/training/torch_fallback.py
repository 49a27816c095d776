"""
A model file run through torch: the fallback of ``runtime.load``, and nothing else.

Used for files without an ONNX graph (written before model files held one, or a module ONNX
cannot express), for a graph ONNX Runtime does not reproduce, and for ``runtime='torchscript'``.
It loads the TorchScript module (``artifact.load``, its checks included), runs it on one thread
like the ONNX Runtime sessions, and gives ``runtime`` an in-memory ONNX export and the module's
outputs on the artifact's probe windows, so the file's ONNX and an old file's export are checked
the same way. Importing this module imports torch; only ``runtime._through_torch`` does.
"""

import numpy as np
from roll_forecaster.training import artifact
import torch

export_onnx = artifact.export_onnx


def load(path):
    """Return ``(scripted module, meta)``; inference on one thread from now on."""
    torch.set_num_threads(1)  # a forecast is one small batch-1 call; the cores are the node's
    return artifact.load(path)


class TorchScriptRunner:
    """Run the scripted module without autograd."""

    name = 'torchscript'

    def __init__(self, module):
        self.module = module

    def __call__(self, window):
        """Forecast ``[p]`` rad from one window ``[1, d, C]`` (float32 numpy array)."""
        return self.batch(window)[0]

    def batch(self, windows):
        """Forecast ``[n, p]`` rad from windows ``[n, d, C]``."""
        with torch.no_grad():  # not inference_mode: safe after an ONNX export of the module
            return self.module(torch.from_numpy(np.asarray(windows, dtype=np.float32))).numpy()


def probes(runner, meta):
    """Return the artifact's probe windows with ``runner``'s outputs (``probes.json``'s form)."""
    windows = artifact.probe_windows(meta)
    return {'windows': windows, 'outputs': runner.batch(windows)}
