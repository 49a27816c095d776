"""
What ``replay --record`` wrote of a node's run: its forecasts, band, probabilities and inputs.

``read_recording`` returns the forecasts (from ``roll_forecast/trajectory``, stamped with their
tick) with their receive times, and the inputs' stamps and publish times;
``read_live_intervals`` and ``read_live_exceedance`` pair the unstamped ``roll_forecast/interval``
and ``roll_forecast/exceedance`` messages with those forecasts; ``publish_to_forecast_latency``
measures the time from the input that completed a tick to its forecast. ``scoring`` and the
demo read recordings through these.
"""

import numpy as np
from roll_forecaster.cli import UserError
from roll_forecaster.data import bagio, bagread
from rosbags.typesys import get_typestore, Stores


def _channel_of(topic):
    """Return the input channel a recorded topic carries (namespaced too), or None."""
    if topic.endswith(bagio.IMU_TOPIC):
        return 'roll'
    for gauge, gauge_topic in bagio.GAUGE_TOPICS.items():
        if topic.endswith(gauge_topic):
            return f'wave_{gauge}'
    return None


def read_recording(recorded_bag, dt):
    """
    Read what ``replay --record`` wrote, also when the recording process was killed.

    Returns ({tick: live forecast [p]}, {tick: receive time ns}, {channel: (stamps_s,
    publish times ns)}) from the ``roll_forecast/trajectory`` and input topics.
    """
    typestore = get_typestore(Stores.ROS2_JAZZY)
    forecasts, received, inputs = {}, {}, {}
    with bagread.open_bag(recorded_bag) as reader:
        try:
            for connection, log_time, data in reader.messages():
                topic, msgtype = connection.topic, connection.msgtype
                if topic.endswith('roll_forecast/trajectory'):
                    msg = typestore.deserialize_cdr(data, msgtype)
                    tick = int(round((msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
                                     / dt))
                    forecasts[tick] = np.array([point.positions[0] for point in msg.points])
                    received[tick] = log_time
                    continue
                channel = _channel_of(topic)
                if channel is not None:
                    msg = typestore.deserialize_cdr(data, msgtype)
                    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                    inputs.setdefault(channel, ([], []))
                    inputs[channel][0].append(stamp)
                    inputs[channel][1].append(log_time)
        except Exception as error:
            reason = (str(error).strip().splitlines()[0] if str(error).strip()
                      else type(error).__name__)
            raise UserError(f'{recorded_bag}: cannot read recording ({reason})') from None
    if not forecasts:
        raise UserError(f'{recorded_bag}: holds no roll_forecast/trajectory messages')
    inputs = {c: (np.array(s), np.array(t)) for c, (s, t) in inputs.items()}
    return forecasts, received, inputs


def publish_to_forecast_latency(received, inputs, channels, dt):
    """
    Return seconds from the publish of the input that completed each tick to its forecast.

    Tick k is complete once every channel has a sample stamped at or after k*dt.
    """
    if any(c not in inputs for c in channels):
        return np.array([])
    latencies = []
    for tick, receive_ns in received.items():
        completed = []
        for channel in channels:
            stamps, published = inputs[channel]
            index = np.searchsorted(stamps, tick * dt, side='left')
            if index == len(stamps):
                break
            completed.append(published[index])
        else:
            latencies.append((receive_ns - max(completed)) * 1e-9)
    return np.array(latencies)


def read_live_exceedance(recorded_bag, forecasts, received):
    """
    Pair the recorded ``roll_forecast/exceedance`` messages with the trajectories, in order.

    As ``read_live_intervals``: published just before its trajectory, from some forecast on
    (once the predictive distribution serves) for every forecast after it. Returns {tick:
    [limits, p + 1]}, or None without them (or with more of them than trajectories).
    """
    typestore = get_typestore(Stores.ROS2_JAZZY)
    tables = []
    with bagread.open_bag(recorded_bag) as reader:
        for connection, _, data in reader.messages():
            if connection.topic.endswith('roll_forecast/exceedance'):
                message = typestore.deserialize_cdr(data, connection.msgtype)
                shape = [dimension.size for dimension in message.layout.dim]
                tables.append(np.asarray(message.data).reshape(shape))
    ticks = sorted(forecasts, key=lambda tick: received[tick])
    if not tables or len(tables) > len(ticks):
        return None
    return dict(zip(ticks[len(ticks) - len(tables):], tables))


def read_live_intervals(recorded_bag, forecasts, received):
    """
    Pair the recorded ``roll_forecast/interval`` messages with the trajectories, in order.

    The node publishes a tick's interval just before its trajectory, on reliable topics; an
    interval message carries no stamp. Intervals are published from some forecast on (from the
    first, with a calibration; without one, once enough errors matured) for every forecast
    after it, so the last k intervals belong to the last k trajectories. Returns {tick: (lower
    [p], upper [p])}, or None when there are more intervals than trajectories.
    """
    typestore = get_typestore(Stores.ROS2_JAZZY)
    bounds = []
    with bagread.open_bag(recorded_bag) as reader:
        for connection, _, data in reader.messages():
            if connection.topic.endswith('roll_forecast/interval'):
                values = np.array(typestore.deserialize_cdr(data, connection.msgtype).data)
                bounds.append((values[:len(values) // 2], values[len(values) // 2:]))
    ticks = sorted(forecasts, key=lambda tick: received[tick])
    if not bounds or len(bounds) > len(ticks):
        return None
    return dict(zip(ticks[len(ticks) - len(bounds):], bounds))
