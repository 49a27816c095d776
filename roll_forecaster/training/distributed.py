"""
The distributed context of a training run: rank, world size, device, the process group.

One process is a ``Context()`` with no process group; under ``torchrun`` ``start`` joins the group
(gloo on CPU, NCCL on CUDA) and the context's collectives (``total``, ``gather_objects``, ...)
move what the engine must agree on. Everything else in the engine calls these methods and never
``torch.distributed`` itself, so one loop runs on one process or many.
"""

from dataclasses import dataclass
import datetime
import os
import pathlib

import numpy as np
from roll_forecaster.cli import exit_without_teardown, UserError
import torch

DEVICES = ('auto', 'cpu', 'cuda')


@dataclass
class Context:
    """This process's place in the run: rank, world size, device and the process group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = 'cpu'
    backend: str = ''
    distributed: bool = False

    @property
    def comm_device(self):
        """Device of the tensors the collectives move (CUDA for NCCL)."""
        return self.device if self.backend == 'nccl' else 'cpu'

    def gather_objects(self, obj):
        """All-gather a picklable object: the list of every rank's, by rank."""
        if not self.distributed:
            return [obj]
        out = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    def gather_to_root(self, obj):
        """Gather a picklable object on rank 0: every rank's, by rank, there; None elsewhere."""
        if not self.distributed:
            return [obj]
        out = [None] * self.world_size if self.rank == 0 else None
        torch.distributed.gather_object(obj, out, dst=0)
        return out

    def broadcast_object(self, obj):
        """Return rank 0's ``obj`` on every rank."""
        if not self.distributed:
            return obj
        box = [obj]
        torch.distributed.broadcast_object_list(box, src=0)
        return box[0]

    def total(self, array):
        """All-reduce (sum) a float64 array; every rank gets rank 0's copy of the result."""
        array = np.asarray(array, dtype=np.float64)
        if not self.distributed:
            return array.copy()
        tensor = torch.as_tensor(array.copy()).to(self.comm_device)
        torch.distributed.all_reduce(tensor)
        torch.distributed.broadcast(tensor, src=0)
        return tensor.cpu().numpy()

    def gather_arrays(self, array):
        """All-gather one float64 array of the same shape from every rank: list by rank."""
        array = np.asarray(array, dtype=np.float64)
        if not self.distributed:
            return [array]
        tensor = torch.as_tensor(np.ascontiguousarray(array)).to(self.comm_device)
        out = [torch.empty_like(tensor) for _ in range(self.world_size)]
        torch.distributed.all_gather(out, tensor)
        return [t.cpu().numpy() for t in out]

    def barrier(self):
        """Wait for every rank."""
        if self.distributed:
            torch.distributed.barrier()


def peak_rss_mb():
    """Return this process's peak resident set size (VmHWM of its own address space), MB."""
    try:
        for line in pathlib.Path('/proc/self/status').read_text().splitlines():
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def launched_by_torchrun():
    """Return True if this process was started by torchrun (its RANK/WORLD_SIZE are set)."""
    return all(key in os.environ for key in ('RANK', 'WORLD_SIZE', 'LOCAL_RANK'))


def resolve_device(device):
    """Return 'cpu' or 'cuda' for ``--device auto|cpu|cuda``; UserError if CUDA is absent."""
    if device not in DEVICES:
        raise UserError(f'--device {device!r} is not one of {DEVICES}')
    if device == 'auto':
        return 'cuda' if torch.cuda.is_available() else 'cpu'
    if device == 'cuda' and not torch.cuda.is_available():
        raise UserError('--device cuda: no CUDA device is available to this torch '
                        f'({torch.__version__})')
    return device


def start(device='auto', timeout_s=1800):
    """
    Join the run: the torchrun process group if launched by torchrun, else a one-process run.

    gloo on CPU, NCCL on CUDA (each process on GPU ``LOCAL_RANK``). Call ``stop`` at the end.
    """
    kind = resolve_device(device)
    if not launched_by_torchrun():
        return Context(device='cuda:0' if kind == 'cuda' else 'cpu')
    rank, world = int(os.environ['RANK']), int(os.environ['WORLD_SIZE'])
    local = int(os.environ['LOCAL_RANK'])
    if kind == 'cuda':
        if local >= torch.cuda.device_count():
            raise UserError(f'LOCAL_RANK {local} but only {torch.cuda.device_count()} GPU(s)')
        torch.cuda.set_device(local)
    backend = 'nccl' if kind == 'cuda' else 'gloo'
    torch.distributed.init_process_group(
        backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    return Context(rank=rank, world_size=world, local_rank=local, backend=backend,
                   device=f'cuda:{local}' if kind == 'cuda' else 'cpu', distributed=True)


def stop(context):
    """Leave the process group (if any)."""
    if context.distributed and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def leave(code):
    """
    End a torchrun worker process: flush its output, then exit without the interpreter's teardown.

    Call it after ``stop``, once everything the process writes is closed. Gloo's worker threads
    release the last collective's work (and the tensors in it) after ``wait()`` has returned, so
    a rank that goes straight on to exit can reach the interpreter's teardown first. The thread
    then takes the GIL, CPython ends it with ``pthread_exit``, the unwind meets a noexcept
    destructor and the process aborts ("terminate called without an active exception",
    SIGABRT). That was rank 1 in 2 of 40 two-process runs on a loaded 2-core machine, backtrace
    ``ProcessGroupGloo::runLoop -> ~AsyncAllgatherWork -> decref_pyobject -> take_gil ->
    PyThread_exit_thread`` beside ``Py_FinalizeEx`` (pytorch/pytorch#179291 describes it).
    ``os._exit`` never runs that teardown.
    """
    exit_without_teardown(code)
