"""
The node's ``/diagnostics``: one status per input and one for the model, built each period.

``Diagnostics`` keeps what a report counts since the last one (the time, the forward clock
jumps, the message callbacks over the tick budget: the watchdog) and builds the
``DiagnosticArray`` from the forecaster's own counts. An input's status says whether it
delivers (dropped out, naming the publishers on its topic; frozen; samples rejected); the
model's says what forecasts from which inputs, how fast, and what went wrong in the period
(choosing the inputs, no expert that can run, warming up, clock jumps, callbacks over budget,
non-finite forecasts). Its keys are the ones docs/faults.md and docs/node.md list. The node
reports only while it is active (a lifecycle node); ``start_period`` starts each active spell.
"""

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from roll_forecaster import threads


class Diagnostics:
    """Build the node's ``DiagnosticArray``; keep what one report counts since the last."""

    def __init__(self, name, tick_budget):
        self.name = name  # the node's fully qualified name: each status's prefix and hardware id
        self.tick_budget = tick_budget
        self.over_budget = 0  # message callbacks (each at most one tick) over tick_budget
        self.over_budget_total = 0
        self.over_budget_longest = 0.0
        self.jumps_reported = 0
        self.rate_since = time.monotonic()
        # The BLAS/OpenMP pools loaded and their threads (``threads.describe``: 9 ms, so read
        # at the first report and again once the inputs are chosen, when the learners load
        # scipy's BLAS, not every period).
        self.thread_pools = None
        self.pools_after_choice = False

    def start_period(self, fc):
        """
        Start a period afresh (the node activated): nothing before it counts in the next report.

        The node reports only while active; what ``fc`` counted up to its deactivation (samples,
        rejections, latencies) is dropped, so rates are not spread over the inactive gap.
        """
        self.rate_since = time.monotonic()
        self.over_budget_total += self.over_budget
        self.over_budget = 0
        for channel in fc.channels:
            fc.intake.take_period_counts(channel)
        fc.take_latencies()
        if fc.adaptive:
            fc.take_learn_latencies()

    def count_over_budget(self, elapsed):
        """Count a message callback that took ``elapsed`` s, over ``tick_budget``."""
        self.over_budget += 1
        self.over_budget_longest = max(self.over_budget_longest, elapsed)

    def report(self, fc, topics, now, stamp, staleness_limit, count_publishers):
        """
        Return the ``DiagnosticArray`` of the period since the last report, and start the next.

        ``topics`` maps channel to its topic, ``now`` is the node clock (s), ``stamp`` the
        array's header stamp, ``count_publishers(topic)`` the graph's count.
        """
        elapsed = max(time.monotonic() - self.rate_since, 1e-9)
        self.rate_since = time.monotonic()
        array = DiagnosticArray()
        array.header.stamp = stamp
        name = self.name
        for channel in fc.channels:
            newest = fc.intake.assembler.buffers[channel].newest
            stale = math.inf if newest is None else now - newest
            received, rejected = fc.intake.take_period_counts(channel)
            status = DiagnosticStatus(name=f'{name}: input {channel}', hardware_id=name)
            status.level, status.message = input_status(
                fc, channel, topics[channel], stale, staleness_limit, rejected, count_publishers)
            status.values = key_values(
                topic=topics[channel], rate_hz=received / elapsed,
                staleness_s=stale, buffer_fill=fc.intake.assembler.fill(channel),
                rejected_samples=fc.intake.rejected_total[channel], rejected_last_period=rejected)
            array.status.append(status)
        if self.thread_pools is None or (fc.chosen and not self.pools_after_choice):
            self.thread_pools, self.pools_after_choice = threads.describe(), fc.chosen
        array.status.append(self._model_status(fc, topics))
        return array

    def _model_status(self, fc, topics):
        """Return the model's status: what forecasts, how fast, what went wrong in the period."""
        name = self.name
        latencies, grid = fc.take_latencies(), fc.intake.assembler
        model = DiagnosticStatus(name=f'{name}: model', hardware_id=name,
                                 level=DiagnosticStatus.OK, message='ok')
        model.values = key_values(
            arch=fc.meta['arch'], d=fc.d, p=fc.p, dt=fc.dt,
            channels=','.join(fc.channels), path=fc.model_path, runtime=fc.runtime_note,
            inference_latency_mean_ms=1e3 * sum(latencies) / len(latencies) if latencies else 0.0,
            inference_latency_max_ms=1e3 * max(latencies, default=0.0),
            forecasts_published=fc.forecasts, forecasts_not_finite=fc.not_finite,
            ticks_skipped=grid.skipped_ticks, samples_out_of_order=grid.out_of_order,
            restarts=grid.restarts,
            interval_level=fc.settings.interval_level if fc.intervals is not None else 'none',
            intervals=fc.interval_source(),
            inputs_present=','.join(fc.inputs_present) if fc.chosen else 'choosing',
            experts_left_out='; '.join(f'{n} {why}' for n, why in fc.left_out.items()) or 'none',
            samples_of_inputs_left_out=sum(fc.intake.ignored.values()),
            warming_up_ticks=fc.warming_up, blas_threads=self.thread_pools)
        if not fc.chosen:
            watched, settle = fc.settle_progress()
            model.message = (f'choosing the inputs: {watched:.3g} of {settle:g} s of IMU stamps '
                             f'watched, waiting for {list(fc.inputs)}')
        elif fc.stalled:
            model.level, model.message = DiagnosticStatus.ERROR, fc.stalled
        elif fc.mixture is not None and fc.mixture.warming_up:
            updates = max((learner.updates for _, learner, _ in fc.mixture.learners), default=0)
            model.message = (f'warming up: RLS {updates}/{fc.settings.rls_warmup} updates, '
                             f'{fc.warming_up} ticks not published yet')
        if fc.adaptive:
            learning = fc.take_learn_latencies()
            ready = bool(fc.names)  # the experts exist once the inputs are chosen
            model.values += key_values(
                learning_latency_mean_ms=1e3 * sum(learning) / len(learning) if learning else 0.0,
                learning_latency_max_ms=1e3 * max(learning, default=0.0),
                experts=','.join(fc.names) or 'none yet',
                expert_weight_mean=','.join(
                    f'{w:.4f}' for w in fc.expert_weights().mean(axis=1)) if ready else 'none',
                expert_trailing_rmse_deg=','.join(
                    f'{math.degrees(r):.4f}' for r in fc.mixture.trailing_rmse())
                if ready else 'none',
                rls_resets=','.join(str(learner.resets) for _, learner, _ in fc.mixture.learners)
                if ready and fc.mixture.learners else 'none',
                rls_refits=fc.mixture.refit.fits if ready and fc.mixture.refit else 0)
        jumps = fc.intake.assembler.jumps_forward - self.jumps_reported
        self.jumps_reported = fc.intake.assembler.jumps_forward
        channel = fc.intake.assembler.last_jump_channel
        model.values += key_values(
            clock_jumps_forward=fc.intake.assembler.jumps_forward,
            last_jump_input=topics.get(channel, 'none') if channel else 'none')
        if jumps:
            model.level = DiagnosticStatus.WARN
            model.message = (f'{jumps} forward clock jump(s) in the last period, the last on '
                             f'{topics.get(channel, channel)}: the grid restarted there')
        over, self.over_budget = self.over_budget, 0
        self.over_budget_total += over
        model.values += key_values(
            callbacks_over_budget=self.over_budget_total, tick_budget_ms=1e3 * self.tick_budget,
            longest_callback_ms=1e3 * self.over_budget_longest)
        if over:
            model.level = DiagnosticStatus.WARN
            model.message = (f'{over} message callbacks over the {1e3 * self.tick_budget:.3g} ms '
                             f'budget in the last period (longest so far '
                             f'{1e3 * self.over_budget_longest:.3g} ms)')
        if fc.not_finite:
            model.level = DiagnosticStatus.ERROR
            model.message = f'{fc.not_finite} non-finite forecasts withheld'
        return model


def input_status(fc, channel, topic, stale, staleness_limit, rejected, count_publishers):
    """Return (level, message) for one input over the last diagnostics period."""
    source = ('IMU' if channel == 'roll' else 'IMU angular velocity' if channel == 'roll_rate'
              else f"gauge {channel[len('wave_'):]}")
    if stale > staleness_limit:
        age = 'no message yet' if math.isinf(stale) else f'no message for {stale:.3g} s'
        publishers = count_publishers(topic)
        cause = (f'{publishers} publisher(s) on {topic}: check their message type, QoS '
                 'and stamps against this node (ros2 topic info -v)' if publishers
                 else f'nothing publishes {topic}')
        return DiagnosticStatus.ERROR, f'{source} dropped out ({age}): no forecasts; {cause}'
    if fc.intake.frozen_since.get(channel) is not None:  # gauges only
        return DiagnosticStatus.ERROR, f'{source} frozen: {fc.intake.rejected_reason[channel]}'
    if rejected:
        level = DiagnosticStatus.ERROR if channel.startswith('wave_') else DiagnosticStatus.WARN
        return level, (f'{source}: {rejected} samples rejected '
                       f'({fc.intake.rejected_reason[channel]}); no forecast over them')
    return DiagnosticStatus.OK, 'ok'


def key_values(**values):
    """Return the values as ``KeyValue`` strings (floats with 6 significant digits)."""
    return [KeyValue(key=k, value=f'{v:.6g}' if isinstance(v, float) else str(v))
            for k, v in values.items()]
