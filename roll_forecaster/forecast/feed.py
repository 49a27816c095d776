"""
Feed recorded samples to a live forecaster exactly as the node's callbacks do (ROS-free).

``drive`` is how the offline tools (``evaluate bag``, ``scoring.run_live_forecaster``) and the
tests replay samples through ``roll_forecaster.forecast.live.LiveForecaster``: the same pushes
in the same order, the same forecasts per sample (at most ``TICKS_PER_SAMPLE``, which the node
takes too) and ``learn`` after each, so the forecasts equal the live ones. At one BLAS thread,
as the node runs (``roll_forecaster.threads``), whatever the tool's process holds.
"""

from roll_forecaster.forecast import blas

TICKS_PER_SAMPLE = 64  # forecasts the node (and ``drive``) takes after one sample, at most


def drive(forecaster, samples, on_forecast=None):
    """
    Feed recorded samples to ``forecaster`` as the node does; call ``on_forecast(forecaster)``.

    ``samples`` maps channel to (stamps s, values): roll in rad (from the IMU quaternion, as the
    node computes it), ``roll_rate`` in rad/s (from the same IMU messages), elevations in m; an
    input the forecaster may use but ``samples`` lacks is a sensor the vessel does not have.
    They are pushed in stamp order (roll with its rate, as one IMU message), those that
    complete no window held back until one does (``hold`` / ``release``), then ``forecast``
    until it returns None (at most ``TICKS_PER_SAMPLE`` times) with ``learn`` after each
    forecast, exactly as the node's callbacks do, so the forecasts equal the live ones.

    Held to one BLAS thread (``threadpoolctl``) while it runs, as the node is: the per-tick
    work is a few products on a few hundred numbers, where a second thread only spins and
    takes a core from the tool's other workers (``evaluate calibration --jobs 2`` from a plain
    shell on a 2-core machine ran 3.4-4.5x as long with each worker's two threads,
    docs/adaptive.md); and a threaded product
    may sum in another order than the node's. scipy's BLAS, which the learners load when the
    inputs are chosen, is loaded first, so that the limit holds it too.
    """
    from threadpoolctl import threadpool_limits
    blas.routines()
    with threadpool_limits(limits=1, user_api='blas'):
        _drive(forecaster, samples, on_forecast)


def _drive(forecaster, samples, on_forecast):
    rates = {}
    if 'roll_rate' in forecaster.inputs and 'roll_rate' in samples:
        rates = dict(zip(map(float, samples['roll_rate'][0]), map(float, samples['roll_rate'][1])))
    events = []
    for order, channel in enumerate(forecaster.inputs):
        if channel == 'roll_rate' or channel not in samples:
            continue
        stamps, values = samples[channel]
        events += [(float(s), order, channel, float(v)) for s, v in zip(stamps, values)]
    events.sort(key=lambda event: (event[0], event[1]))
    for stamp, _, channel, value in events:
        if channel == 'roll':
            push, args = forecaster.push_roll, (stamp, value, rates.get(stamp))
        else:
            push, args = forecaster.push_gauge, (channel, stamp, value)
        if forecaster.hold(channel, stamp, push, *args):
            continue  # it completes no window: pushed with the sample that does, as live
        forecaster.release(channel, push, *args)
        _publish_due(forecaster, on_forecast)
    forecaster.release()
    _publish_due(forecaster, on_forecast)


def _publish_due(forecaster, on_forecast):
    """Take the forecasts the samples in allow, with ``learn`` after each, as the node does."""
    for _ in range(TICKS_PER_SAMPLE):
        if forecaster.forecast() is None:
            break
        if on_forecast is not None:
            on_forecast(forecaster)
        forecaster.learn()  # as the node does after publishing
