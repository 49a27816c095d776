"""
The training engine: one loop for every model, on one process or many (PyTorch DDP).

The protocol is ``recipe``'s (chronological 8:2 split per series and a validation slice at the
end of the training part, min-max scaling fitted on the training parts, windows of look-back d
and horizon p, Adam, weighted MSE, early stopping that keeps epoch 0 unless a later epoch is
strictly better, the highway started at the ARX whose ridge validates best), with nothing held
in memory that grows with the data. The rooms it draws on:

- ``sources``: bags, grid-array files or series in memory, read once into a cache;
- ``catalogue``: the segments, the scaler and the balance weights, the same on every rank;
- ``tsqr``: the highway's and the baseline's least squares, streamed;
- ``stream``: each rank's shuffled fit windows; ``distributed``: the process group.

``fit`` is the loop (the package's one ``loss.backward()``): ``train --data``, ``train --bag``,
``torchrun`` and the studies (``train``: splits of series in memory) all go through it. Under
``torchrun`` the model is wrapped in ``DistributedDataParallel`` (gradients averaged: the global
batch is world size x batch size), validation losses are all-reduced so every rank takes the same
early-stopping decision, and only rank 0 writes the artifact. ``evaluate`` scores the model
beside the plain ARX and persistence; ``validation_intervals`` fits the artifact's
split-conformal calibration on rank 0 from every rank's validation residuals, in catalogue order.
"""

from dataclasses import asdict, dataclass, replace
import math
import time

import numpy as np
from roll_forecaster.cli import UserError
from roll_forecaster.data import gaps
from roll_forecaster.training import recipe
from roll_forecaster.training.catalogue import catalogue, DETAIL_LIMIT
from roll_forecaster.training.distributed import Context
from roll_forecaster.training.layout import Layout
from roll_forecaster.training.models import Highway, make_model, ScaledForecaster
from roll_forecaster.training.sources import series_sources
from roll_forecaster.training.stream import BLOCK, FitWindows, iterate_part, SHUFFLE_BUFFER
from roll_forecaster.training.tsqr import accumulate_arx, select_arx
import torch
from torch.utils.data import DataLoader

REFERENCE_BATCH = 50  # the paper's batch: learning rates are scaled relative to it
LR_SCALINGS = ('sqrt', 'linear', 'none')


def prepare(context, sources, layout, protocol, dt, cache_dir, workers=0, max_gap=None,
            gap_factor=gaps.GAP_FACTOR):
    """First pass: the catalogue, the scaler, the balance weights and the ARX statistics."""
    plan = catalogue(context, sources, layout, protocol, dt, cache_dir, workers, max_gap,
                     gap_factor)
    accumulate_arx(context, plan, workers)
    return plan


@dataclass
class Options:
    """How to run the training: batch per process, workers, learning-rate scaling, buffer."""

    batch_size: int = REFERENCE_BATCH
    workers: int = 0
    lr_scaling: str = 'sqrt'
    shuffle_buffer: int = SHUFFLE_BUFFER


def scaled_learning_rate(base, global_batch, scaling):
    """
    Learning rate for a global batch (world size x batch size) from the rate at batch 50.

    ``sqrt`` (default): base x sqrt(global / 50), the square-root rule for Adam (its update
    noise scales as 1/sqrt(batch)); ``linear``: base x global / 50 (Goyal et al., for SGD);
    ``none``: base. At batch 50 on one process all three give the paper's rate.
    """
    ratio = global_batch / REFERENCE_BATCH
    if scaling == 'sqrt':
        return base * math.sqrt(ratio)
    if scaling == 'linear':
        return base * ratio
    if scaling == 'none':
        return base
    raise UserError(f'--lr-scaling {scaling!r} is not one of {LR_SCALINGS}')


def steps_per_epoch(plan, world_size, batch_size):
    """Return the steps every rank takes per epoch: its largest share of fit windows / batch."""
    largest = max(sum(b - a for _, a, b in pieces)
                  for pieces in plan.part_pieces('fit', world_size))
    return max(1, -(-largest // batch_size))


def _validation_loss(context, plan, net):
    """All-reduced weighted validation loss (normalised units), as recipe.train's."""
    device = context.device
    total = 0.0
    net.eval()
    with torch.no_grad():
        for segment, x, y in iterate_part(plan, 'validation', context.rank, context.world_size):
            x = torch.as_tensor(plan.scaler.inputs(x), dtype=torch.float32, device=device)
            y = torch.as_tensor(plan.scaler.roll(y), dtype=torch.float32, device=device)
            error = ((net(x) - y) ** 2).mean(dim=1).double()
            total += float(error.sum()) * segment.validation_weight
    return float(context.total([total])[0] / plan.counts['validation'])


def _init_highway(net, arx):
    """Start the highway at ``arx`` (normalised units) and the network at zero output."""
    with torch.no_grad():
        net.linear.weight.copy_(torch.as_tensor(arx.coef.T, dtype=torch.float32))
        net.linear.bias.copy_(torch.as_tensor(arx.intercept, dtype=torch.float32))
        last = net.net.head[-1]
        last.weight.zero_()
        last.bias.zero_()


def _parameter_groups(net, protocol):
    """Adam groups: a highway's linear (ARX) part is fine-tuned at a smaller learning rate."""
    if not isinstance(net, Highway):
        return [{'params': list(net.parameters())}]
    return [{'params': list(net.net.parameters())},
            {'params': list(net.linear.parameters()),
             'lr': protocol.learning_rate * protocol.highway_lr_factor}]


class Coverage:
    """Per segment, the lowest and highest fit window and the count a rank saw in a pass."""

    def __init__(self, n_segments):
        self.low = np.full(n_segments, np.iinfo(np.int64).max, np.int64)
        self.high = np.full(n_segments, -1, np.int64)
        self.count = np.zeros(n_segments, np.int64)

    def add(self, segment, window):
        """Record a batch's rows (numpy int arrays)."""
        np.minimum.at(self.low, segment, window)
        np.maximum.at(self.high, segment, window)
        np.add.at(self.count, segment, 1)

    def shards(self, plan):
        """Return [{'segment', 'fit_windows': [low, high], 'count'}] of the segments seen."""
        return [{'segment': plan.segments[g].label, 'segment_index': int(g),
                 'fit_windows': [int(self.low[g]), int(self.high[g])],
                 'count': int(self.count[g])} for g in np.flatnonzero(self.count)]


def fit(context, plan, arch, hyperparameters, seed, protocol, options, progress=None):
    """
    Train ``arch`` on the plan's streams; return (ScaledForecaster on the CPU, history).

    Every rank runs this; the early-stopping decision comes from the all-reduced validation loss,
    so all ranks stop together with the same best weights.
    """
    torch.manual_seed(seed)
    layout = plan.layout
    net = make_model(arch, len(layout.inputs), layout.d, layout.p, **(hyperparameters or {}))
    highway_arx = None
    if isinstance(net, Highway):
        if not plan.arx:
            accumulate_arx(context, plan)
        arx, highway_arx = select_arx(plan)
        _init_highway(net, arx)
    device = torch.device(context.device)
    net.to(device)
    model = net
    if context.distributed:
        model = torch.nn.parallel.DistributedDataParallel(
            net, device_ids=[device.index] if device.type == 'cuda' else None,
            gradient_as_bucket_view=True, static_graph=True)
    global_batch = options.batch_size * context.world_size
    protocol = replace(protocol, batch_size=options.batch_size,
                       learning_rate=scaled_learning_rate(protocol.learning_rate, global_batch,
                                                          options.lr_scaling))
    optimiser = torch.optim.Adam(_parameter_groups(net, protocol),
                                 lr=protocol.learning_rate)
    steps = steps_per_epoch(plan, context.world_size, options.batch_size)
    stream = FitWindows(plan, context.rank, context.world_size, options.workers,
                        options.batch_size, steps, seed, options.shuffle_buffer)
    loader = DataLoader(stream, batch_size=None, num_workers=options.workers,
                        pin_memory=device.type == 'cuda')
    coverage = Coverage(len(plan.segments))
    started = time.perf_counter()
    best_loss = _validation_loss(context, plan, net)
    best_state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    best_epoch, history, step_seconds, epoch_seconds = 0, [best_loss], 0.0, []
    for epoch in range(1, protocol.max_epochs + 1):
        net.train()
        stream.set_epoch(epoch)
        step_started = time.perf_counter()
        taken = 0
        for batch in loader:
            if epoch == 1:
                first = batch['cycle'].numpy() == 0
                coverage.add(batch['segment'].numpy()[first], batch['window'].numpy()[first])
            x = batch['x'].to(device, non_blocking=True)
            y = batch['y'].to(device, non_blocking=True)
            w = batch['w'].to(device, non_blocking=True)
            loss = torch.mean(((model(x) - y) ** 2).mean(dim=1) * w)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            taken += 1
        if taken != steps:
            raise RuntimeError(f'rank {context.rank} took {taken} steps, not {steps}')
        step_seconds += time.perf_counter() - step_started
        val_loss = _validation_loss(context, plan, net)
        epoch_seconds.append(time.perf_counter() - step_started)
        history.append(val_loss)
        if val_loss < best_loss:
            best_loss, best_epoch = val_loss, epoch
            best_state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
        if progress is not None:
            progress(epoch, val_loss)
        if epoch - best_epoch >= protocol.patience:
            break
    loop_seconds = time.perf_counter() - started
    epochs_run = len(history) - 1
    net.load_state_dict(best_state)
    net.to('cpu')
    scaler = plan.scaler
    module = ScaledForecaster(net.eval(), scaler.input_min, scaler.input_range,
                              scaler.roll_min, scaler.roll_range).eval()
    windows_per_epoch = steps * options.batch_size * context.world_size
    seen = context.gather_objects(coverage.shards(plan))
    info = {'epochs_run': epochs_run, 'best_epoch': best_epoch, 'validation_loss': history,
            'protocol': asdict(protocol)}
    if highway_arx is not None:
        info['highway_arx'] = highway_arx
    info['distributed'] = {
        'engine': 'stream', 'world_size': context.world_size,
        'backend': context.backend or 'none (one process)', 'device': str(device),
        'device_name': (torch.cuda.get_device_name(device) if device.type == 'cuda'
                        else 'cpu'),
        'batch_size_per_process': options.batch_size, 'global_batch': global_batch,
        'lr_scaling': options.lr_scaling, 'learning_rate': protocol.learning_rate,
        'workers_per_process': options.workers, 'shuffle_buffer': options.shuffle_buffer,
        'block': BLOCK, 'steps_per_epoch': steps, 'windows_per_epoch': windows_per_epoch,
        'shards_epoch_1': [_capped(s) for s in seen],
        'fit_windows_seen_epoch_1': [int(sum(e['count'] for e in s)) for s in seen]}
    info['timing'] = dict(plan.timing, train_loop_s=loop_seconds, train_steps_s=step_seconds,
                          epoch_s=epoch_seconds, windows_trained=windows_per_epoch * epochs_run,
                          windows_per_s=windows_per_epoch * epochs_run / max(loop_seconds, 1e-9),
                          step_windows_per_s=(windows_per_epoch * epochs_run
                                              / max(step_seconds, 1e-9)))
    return module, info


def plan_of(splits, protocol=None, arx=False):
    """
    Return the engine's Plan of the series of ``splits``: in memory, no cache file.

    Its windows, scaler and balance weights are those of ``splits``; ``arx``: with the ARX
    statistics (``tsqr.accumulate_arx``; ``fit`` adds them for a highway net when missing).
    """
    protocol = splits.protocol if protocol is None else protocol
    layout = Layout(list(dict.fromkeys(['roll', *splits.channels])), splits.channels,
                    splits.d, splits.p)
    context = Context()
    plan = catalogue(context, series_sources(splits.series), layout, protocol,
                     splits.series[0].dt, cache_dir=None)
    if arx:
        accumulate_arx(context, plan)
    return plan


SPLIT_FIELDS = ('train_fraction', 'validation_fraction', 'max_fit_windows')


def train(arch, splits, seed=0, protocol=None, hyperparameters=None, progress=None):
    """
    Train ``arch`` on the series of ``splits`` (``recipe.make_splits``), in this process.

    The series go into the engine as in-memory sources (no cache file); its windows, scaler and
    balance weights are those of ``splits``. ``protocol`` (default: the splits') sets the
    optimisation and stopping; its split settings must be the splits'. Returns
    (ScaledForecaster, history) as ``fit``.
    """
    protocol = splits.protocol if protocol is None else protocol
    for name in SPLIT_FIELDS:
        if getattr(protocol, name) != getattr(splits.protocol, name):
            raise ValueError(f'protocol.{name} {getattr(protocol, name)!r} differs from the '
                             f'one of the splits, {getattr(splits.protocol, name)!r}')
    context, plan = Context(), plan_of(splits, protocol)
    options = Options(batch_size=protocol.batch_size)
    return fit(context, plan, arch, hyperparameters, seed, protocol, options, progress)


def _capped(entries):
    if len(entries) <= DETAIL_LIMIT:
        return entries
    return entries[:DETAIL_LIMIT] + [{'more_segments': len(entries) - DETAIL_LIMIT}]


def evaluate(context, plan, module, arx):
    """
    Score the model, the plain ARX and persistence on the validation and test parts.

    Returns (validation RMSE per step of the model, deg; {label: {name: per-step RMSE, deg}};
    pooled test RMSE per step {name: ...}), all-reduced over the ranks.
    """
    started = time.perf_counter()
    layout, scaler = plan.layout, plan.scaler
    device = torch.device(context.device)
    module = module.to(device)
    names = ['model', 'arx'] + (['persistence'] if layout.channels[0] == 'roll' else [])
    p = layout.p
    validation = np.zeros(p + 1)
    for _, x, y in iterate_part(plan, 'validation', context.rank, context.world_size):
        forecast = _forecast(module, x, device)
        validation[:p] += np.sum((forecast - y) ** 2, axis=0)
        validation[p] += len(x)
    sums = np.zeros((len(plan.segments), len(names), p))
    counts = np.zeros(len(plan.segments))
    for segment, x, y in iterate_part(plan, 'test', context.rank, context.world_size):
        forecasts = [_forecast(module, x, device),
                     arx.predict(scaler.inputs(x)) * scaler.roll_range + scaler.roll_min]
        if 'persistence' in names:
            forecasts.append(np.repeat(x[:, -1, 0][:, None], p, axis=1))
        for k, forecast in enumerate(forecasts):
            sums[segment.index, k] += np.sum((forecast - y) ** 2, axis=0)
        counts[segment.index] += len(x)
    validation = context.total(validation)
    reduced = context.total(np.concatenate([sums.ravel(), counts]))
    sums = reduced[:sums.size].reshape(sums.shape)
    counts = reduced[sums.size:]
    module.to('cpu')
    by_label = {}
    for segment in plan.segments:
        entry = by_label.setdefault(segment.label, [np.zeros((len(names), p)), 0.0])
        entry[0] += sums[segment.index]
        entry[1] += counts[segment.index]

    def rmse(total, count):
        return np.degrees(np.sqrt(total / max(count, 1))).tolist()
    labels = {label: {name: rmse(total[k], count) for k, name in enumerate(names)}
              for label, (total, count) in by_label.items() if count}
    pooled = {name: rmse(sums[:, k].sum(axis=0), counts.sum()) for k, name in enumerate(names)}
    plan.timing['evaluation_s'] = time.perf_counter() - started
    return rmse(validation[:p], validation[p]), labels, pooled


def validation_intervals(context, plan, module):
    """
    Return the interval calibration on the validation slice (``recipe.validation_intervals``).

    Each rank forecasts its contiguous share of the validation windows (``iterate_part``) and
    keeps those of global index 0, k, 2k, ... (``recipe.calibration_stride``: all of them up
    to ``recipe.CALIBRATION_WINDOWS``, so what is held stays bounded); their residuals [n, p]
    and roll RMS [n] go to rank 0 in rank order, which is the catalogue order of a one-process
    run, and rank 0 applies the one-process rule to them, so the result does not depend on which
    rank scored which window. Returns the meta entry on rank 0, None elsewhere.
    """
    layout = plan.layout
    total = plan.counts['validation']
    stride = recipe.calibration_stride(total)
    device = torch.device(context.device)
    module = module.to(device)
    position = total * context.rank // context.world_size  # part_pieces' share edges
    residuals, rms = [np.zeros((0, layout.p))], [np.zeros(0)]
    for _, x, y in iterate_part(plan, 'validation', context.rank, context.world_size):
        keep = (position + np.arange(len(x))) % stride == 0
        position += len(x)
        if stride > 1:
            x, y = x[keep], y[keep]
        if not len(x):
            continue
        residuals.append(y - _forecast(module, x, device))
        rms.append(recipe.roll_rms_of(x, layout.channels))
    module.to('cpu')
    with_roll = 'roll' in layout.channels
    mine = (np.concatenate(residuals), np.concatenate(rms) if with_roll else None)
    del residuals, rms
    gathered = context.gather_to_root(mine)
    del mine
    if gathered is None:
        return None

    def joined(k):
        parts = [entry[k] for entry in gathered]
        return parts[0] if len(parts) == 1 else np.concatenate(parts)
    return recipe.validation_intervals(joined(0), joined(1) if with_roll else None, total)


def _forecast(module, x, device):
    with torch.no_grad():
        tensor = torch.as_tensor(x, dtype=torch.float32).to(device)
        return module(tensor).double().cpu().numpy()
