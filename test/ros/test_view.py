"""
The live view and the Foxglove layout.

The installed ``view`` runs as its own process beside the installed node while the installed
replay plays a shipped bag; a WebSocket client here speaks Foxglove's protocol to it: it gets
the serverInfo and the advertised channels, subscribes, and receives the messages. The layout
(config/foxglove_layout.json) is parsed: its recorded-bag tab must name topics and message
paths that a ``replay --record`` recording holds, its live tab the view's channels and fields.
Every wait is on an event with a generous bound, never a fixed sleep.
"""
import array
import json
import math
import queue
import re
import signal
import struct
import subprocess
import threading
import time

from conftest import REPO, spinning_node
import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from roll_forecaster.data import bagio
from roll_forecaster.ros import view as view_module
from rosbags.rosbag2 import Reader
from rosbags.typesys import get_typestore, Stores
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout
from websockets.sync.client import connect

BAG = REPO / 'bags' / 'paper_150'
LAYOUT = REPO / 'config' / 'foxglove_layout.json'
TIMEOUT = 120  # s: the bound of every wait
P, DT = 20, 0.1  # the shipped experts' horizon and step
# foxglove-sdk 0.30.3 speaks the Foxglove WebSocket protocol as foxglove.sdk.v1 (it refuses a
# handshake that offers only the older name, foxglove.websocket.v1): offer both.
SUBPROTOCOLS = ['foxglove.sdk.v1', 'foxglove.websocket.v1']
FORECAST_TOPICS = ('/roll_forecast', '/roll_forecast/trajectory', '/roll_forecast/interval',
                   '/roll_forecast/expert_weights', '/roll_forecast/exceedance')
PENDING = '/roll_forecast/exceedance'  # issue 23 item 2: checked once the node publishes it
SERVING = re.compile(r'view: serving .* on ws://127\.0\.0\.1:(\d+) ')
SEQUENCES = (list, tuple, np.ndarray, array.array)  # rosbags: numpy; rclpy: array
TOKEN = re.compile(r'\.@(?P<function>\w+)|\.(?P<field>\w+)|\[(?P<index>-?\d+)\]'
                   r'|\[(?P<start>-?\d*):(?P<end>-?\d*)\]')


# ---------------------------------------------------------------- the layout and its paths

def load_layout():
    return json.loads(LAYOUT.read_text())


def leaves(mosaic):
    """Yield the panel ids of a mosaic tree (a panel id, or {first, second, direction})."""
    if isinstance(mosaic, str):
        yield mosaic
    else:
        yield from leaves(mosaic['first'])
        yield from leaves(mosaic['second'])


def tab_panels(layout):
    """Return {tab title: [panel ids]} of the layout's one Tab panel."""
    (tab,) = [k for k in layout['configById'] if k.startswith('Tab!')]
    return {t['title']: list(leaves(t['layout'])) for t in layout['configById'][tab]['tabs']}


def panel_paths(layout, panels):
    """Return the message paths of ``panels``: every Plot series, every topicPath."""
    paths = []
    for panel in panels:
        config = layout['configById'][panel]
        paths += [s['value'] for s in config.get('paths', [])]
        if 'topicPath' in config:
            paths.append(config['topicPath'])
    return paths


def split_path(path):
    """Return (topic, the rest) of a message path: the topic runs to the first '.'."""
    topic, dot, rest = path.partition('.')
    return topic, dot + rest


def _field(value, name):
    if isinstance(value, dict):
        assert name in value, f'no field {name} in {sorted(value)}'
        return value[name]
    assert hasattr(value, name), f'no field {name} in {type(value).__name__}'
    return getattr(value, name)


def _function(value, name):
    if name == 'rpy':
        q = [_field(value, axis) for axis in 'xyzw']
        return {'roll': float(bagio.roll_from_quaternion(*q)), 'pitch': 0.0, 'yaw': 0.0}
    assert name == 'degrees', f'function @{name} is not one this test evaluates'
    assert isinstance(value, (int, float)), f'@degrees of {value!r}'
    return math.degrees(value)


def evaluate(message, rest):
    """
    Evaluate the field part of a Foxglove message path on a decoded message; return the values.

    Fields, indices (negative from the end), inclusive slices ``[a:b]`` mapping what follows
    over their elements, and the functions ``@rpy`` and ``@degrees``. A path ending on an
    array gives its elements. AssertionError where the message has no such field or element.
    """
    values = [message]
    for token in TOKEN.finditer(rest):
        out = []
        for value in values:
            if token['function']:
                out.append(_function(value, token['function']))
            elif token['field']:
                out.append(_field(value, token['field']))
            else:
                assert isinstance(value, SEQUENCES), f'{value!r} is no array'
                if token['index'] is not None:
                    index = int(token['index'])
                    assert -len(value) <= index < len(value), f'[{index}] of {len(value)}'
                    out.append(value[index])
                else:
                    start = int(token['start'] or 0)
                    end = int(token['end']) if token['end'] else len(value) - 1
                    assert 0 <= start <= end < len(value), f'[{start}:{end}] of {len(value)}'
                    out.extend(value[start:end + 1])
        values = out
    assert ''.join(t[0] for t in TOKEN.finditer(rest)) == rest, f'cannot read {rest!r}'
    flat = []
    for value in values:
        flat.extend(value if isinstance(value, SEQUENCES) else [value])
    return flat


def numbers(values):
    """Assert ``values`` are finite numbers; return them."""
    assert values and all(isinstance(v, (int, float, np.floating)) and math.isfinite(v)
                          for v in values), values
    return values


def multi_array(dims, data):
    """Return a Float64MultiArray with layout ``dims`` [(label, size, stride)]."""
    layout = MultiArrayLayout(dim=[MultiArrayDimension(label=label, size=size, stride=stride)
                                   for label, size, stride in dims])
    return Float64MultiArray(layout=layout, data=[float(v) for v in data])


def exceedance_array(quiescence, p=P):
    """Return a ``roll_forecast/exceedance``: per limit, p exceedances, then quiescence."""
    n = len(quiescence)
    data = [v for i, q in enumerate(quiescence)
            for v in [(i + 1) * (k + 1) / (10 * p * n) for k in range(p)] + [q]]
    return multi_array([('limit', n, n * (p + 1)), ('horizon', p + 1, p + 1)], data)


def test_the_view_unpacks_the_layouts_into_degrees_and_nulls():
    band = view_module.band_message(multi_array(
        [('bound', 2, 6), ('horizon', 3, 3)], [-0.1, -0.2, math.nan, 0.1, 0.2, 0.3]))
    assert band['lower_deg'][:2] == pytest.approx([-5.729578, -11.459156])
    assert band['lower_deg'][2] is None and band['upper_deg'][2] == pytest.approx(17.188734)
    weights = view_module.weights_message(multi_array(
        [('expert', 2, 6), ('horizon', 3, 3)], [1.0, 0.5, 0.0, 0.0, 0.5, 1.0]))
    assert weights['mean_weight'] == [0.5, 0.5]
    assert weights['experts'][1] == {'label': 'expert 2', 'value': 0.5,
                                     'per_step': [0.0, 0.5, 1.0]}
    quiet = view_module.quiescence_message(exceedance_array([0.25, 0.75], p=3))
    assert quiet['quiescence'] == [0.25, 0.75]
    assert [e['label'] for e in quiet['limits']] == ['limit 1', 'limit 2']  # limits unknown
    labelled = view_module.quiescence_message(exceedance_array([0.25, 0.75], p=3),
                                              [math.radians(5.0), 0.25])
    assert [e['label'] for e in labelled['limits']] == ['5°', '14.32°']
    mismatched = view_module.quiescence_message(exceedance_array([0.25, 0.75], p=3), [0.1])
    assert [e['label'] for e in mismatched['limits']] == ['limit 1', 'limit 2']
    assert quiet['limits'][1]['exceedance'] == pytest.approx([1 / 30, 2 / 30, 3 / 30])
    for message in (band, weights, quiet):
        json.dumps(message, allow_nan=False)  # JSON proper: no NaN
    with pytest.raises(ValueError, match='does not describe 5 values'):
        view_module.band_message(multi_array([('bound', 2, 6), ('horizon', 3, 3)], range(5)))
    with pytest.raises(ValueError, match='3 bounds, not 2'):
        view_module.band_message(multi_array([('bound', 3, 6), ('horizon', 2, 2)], range(6)))
    assert view_module.quiescence_message(exceedance_array([])) == {'quiescence': [],
                                                                    'limits': []}


def test_the_exceedance_paths_of_both_tabs_read_the_documented_layout():
    """Until the node publishes roll_forecast/exceedance: its documented layout, p = 20."""
    layout = load_layout()
    tabs = tab_panels(layout)
    message = exceedance_array([0.25, 0.75])
    decoded = {'/roll_forecast/exceedance': message,
               '/view/quiescence': view_module.quiescence_message(message)}
    paths = [path for panels in tabs.values() for path in panel_paths(layout, panels)
             if split_path(path)[0] in decoded and split_path(path)[1]]
    assert len(paths) == 4
    values = [numbers(evaluate(decoded[split_path(path)[0]], split_path(path)[1]))
              for path in paths]
    assert values == [[0.25], [0.75]] * 2  # the first and the last limit's quiescence


def test_the_layout_is_a_foxglove_layout_with_a_tab_for_bags_and_one_for_the_view():
    layout = load_layout()
    assert {'configById', 'layout', 'globalVariables', 'userNodes'} <= set(layout)
    tabs = tab_panels(layout)
    assert len(tabs) == 2 and layout['layout'] in layout['configById']
    (bag_tab,) = [t for t in tabs if 'bag' in t]
    (live_tab,) = [t for t in tabs if 'view' in t]
    used = [p for panels in tabs.values() for p in panels]
    assert sorted(used + [layout['layout']]) == sorted(layout['configById'])  # each once
    for panel in used:
        kind = panel.split('!')[0]
        config = layout['configById'][panel]
        assert kind in ('Plot', 'RawMessages'), panel
        if kind == 'Plot':
            assert config['xAxisVal'] in ('timestamp', 'index') and config['paths'], panel
            for series in config['paths']:
                assert {'value', 'enabled', 'timestampMethod', 'label'} <= set(series)
    for tab, topics in ((bag_tab, {'/imu', *FORECAST_TOPICS}),
                        (live_tab, set(view_module.CHANNELS))):
        named = {split_path(path)[0] for path in panel_paths(layout, tabs[tab])}
        assert named <= topics, named - topics
        for path in panel_paths(layout, tabs[tab]):
            rest = split_path(path)[1]
            assert ''.join(t[0] for t in TOKEN.finditer(rest)) == rest, path
    # The same panels in both tabs: roll, band, trajectory, weights, quiescence.
    assert [p.split('_', 1)[1] for p in tabs[bag_tab] if p.startswith('Plot')] == [
        p.split('_', 1)[1] for p in tabs[live_tab] if p.startswith('Plot')]


def test_the_install_holds_the_layout(colcon_install):
    share = colcon_install['install'] / 'roll_forecaster' / 'share' / 'roll_forecaster'
    assert json.loads((share / 'config' / 'foxglove_layout.json').read_text()) == load_layout()


def test_a_bad_port_or_topic_is_one_line_and_exit_2(colcon_install):
    view = str(colcon_install['lib'] / 'view')
    for args in (['--port', '70000'], ['--port', '0', '--ros-args', '-p', 'imu_topic:=a b']):
        result = subprocess.run([view, *args], env=colcon_install['env'], capture_output=True,
                                text=True, timeout=TIMEOUT)
        assert result.returncode == 2, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert 'error:' in result.stderr and 'Traceback' not in result.stderr


# ---------------------------------------------------------------- processes

@pytest.fixture
def probe():
    with spinning_node('view_probe') as node:
        yield node


def wait_for(condition, *processes, describe=None):
    end = time.monotonic() + TIMEOUT
    while not condition():
        for process in processes:
            assert process.poll() is None, f'{process.args[0]} exited {process.returncode}'
        assert time.monotonic() < end, 'timed out' + (f': {describe()}' if describe else '')
        time.sleep(0.05)


def start(install, tool, *args):
    return subprocess.Popen([str(install['lib'] / tool), *map(str, args)], env=install['env'],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def stop(process):
    """SIGINT ``process`` (if it runs) and return (exit code, its stderr, or None if read)."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    if process.stderr is None:  # its output goes to a reader thread (``lines_of``)
        try:
            return process.wait(timeout=30), None
        except subprocess.TimeoutExpired:
            process.kill()
            return process.wait(), None
    try:
        _, err = process.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        _, err = process.communicate()
    return process.returncode, err


def start_node(install, probe):
    """Start the installed node (the shipped experts, sim time); wait until it publishes."""
    node = start(install, 'node', '--ros-args', '-p', 'use_sim_time:=true')
    wait_for(lambda: probe.count_publishers('/roll_forecast/trajectory') > 0, node)
    return node


def replay_command(install, *args):
    return [str(install['lib'] / 'replay'), str(BAG), '--clock', '--wait-for-subscribers', '30',
            *map(str, args)]


def recorded(recording):
    """Return {topic: (message type, the last message's CDR bytes)} of a recording."""
    last = {}
    with Reader(recording) as reader:
        for connection, _, data in reader.messages():
            last[connection.topic] = (connection.msgtype, bytes(data))
    return last


def test_the_bag_tab_reads_topics_and_fields_a_replay_recording_holds(
        colcon_install, probe, tmp_path):
    recording = tmp_path / 'recording'
    node = start_node(colcon_install, probe)
    try:
        result = subprocess.run(
            replay_command(colcon_install, '--rate', '4', '--record', recording,
                           '--record-topics', *FORECAST_TOPICS, '--linger', '2'),
            env=colcon_install['env'], capture_output=True, text=True, timeout=TIMEOUT)
        assert result.returncode == 0, result.stderr[-2000:]
        exceedance_published = probe.count_publishers(PENDING) > 0
    finally:
        code, err = stop(node)
    assert code == 0, err[-2000:]

    messages = recorded(recording)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    layout = load_layout()
    (bag_tab,) = [panels for title, panels in tab_panels(layout).items() if 'bag' in title]
    pending = []
    for path in panel_paths(layout, bag_tab):
        topic, rest = split_path(path)
        if topic == PENDING and not exceedance_published:
            pending.append(path)
            continue
        assert topic in messages, f'{path}: the recording holds no {topic} ({sorted(messages)})'
        msgtype, data = messages[topic]
        message = typestore.deserialize_cdr(data, msgtype)
        if rest:
            values = numbers(evaluate(message, rest))
            if '@degrees' in rest:
                assert all(abs(v) < 90 for v in values), (path, values)
    if pending:
        pytest.xfail(f'the node does not publish {PENDING} yet (issue 23 item 2); unchecked: '
                     f'{pending}')


# ---------------------------------------------------------------- the WebSocket client

class FoxgloveClient:
    """A Foxglove WebSocket client: the server's ops, its channels and the messages received."""

    def __init__(self, ws):
        self.ws = ws
        self.ops = []  # the JSON ops, in order
        self.channels = {}  # id -> advertised channel
        self.messages = {}  # topic -> [(log time ns, payload)]

    def receive(self, timeout):
        """Take one frame (an op or a message), waiting up to ``timeout`` s; False if none."""
        try:
            frame = self.ws.recv(timeout=timeout)
        except TimeoutError:
            return False
        if isinstance(frame, str):
            op = json.loads(frame)
            self.ops.append(op)
            if op['op'] == 'advertise':
                self.channels.update({c['id']: c for c in op['channels']})
        elif frame[0] == 1:  # message data: subscription id, log time, payload
            subscription, log_time = struct.unpack_from('<IQ', frame, 1)
            topic = self.channels[subscription]['topic']  # subscribed with id = channel id
            self.messages.setdefault(topic, []).append((log_time, json.loads(frame[13:])))
        return True

    def subscribe_all(self):
        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
            {'id': cid, 'channelId': cid} for cid in self.channels]}))

    def wait(self, condition, *processes, describe=None):
        end = time.monotonic() + TIMEOUT
        while not condition():
            for process in processes:
                assert process.poll() is None, f'{process.args[0]} exited {process.returncode}'
            left = end - time.monotonic()
            assert left > 0, 'timed out' + (f': {describe()}' if describe else '')
            self.receive(min(left, 0.5))


def lines_of(process):
    """
    Read the output of ``process`` in a thread; return (a queue of its lines, all its lines).

    The queue ends with None when the output ends.
    """
    lines, everything = queue.Queue(), []

    def read():
        for line in process.stdout:
            everything.append(line)
            lines.put(line)
        lines.put(None)
    threading.Thread(target=read, daemon=True).start()
    return lines, everything


def served_port(lines, process):
    end = time.monotonic() + TIMEOUT
    while time.monotonic() < end:
        try:
            line = lines.get(timeout=1.0)
        except queue.Empty:
            assert process.poll() is None, f'view exited {process.returncode}'
            continue
        assert line is not None, f'view ended its output (exit {process.poll()})'
        match = SERVING.match(line)
        if match:
            return int(match[1])
    raise AssertionError('view never said where it serves')


DEGREES = ['5°', '10°']  # the labels of the node's default roll_limits


def labels(quiescence):
    """Return the row labels of a ``/view/quiescence`` message."""
    return [entry['label'] for entry in quiescence['limits']]


def bag_rolls():
    """Return {IMU header stamp (ns): roll (rad)} of the played bag."""
    typestore = get_typestore(Stores.ROS2_JAZZY)
    rolls = {}
    with Reader(BAG) as reader:
        connections = [c for c in reader.connections if c.topic == '/imu']
        for _, _, data in reader.messages(connections=connections):
            msg = typestore.deserialize_cdr(data, bagio.IMU_TYPE)
            q = msg.orientation
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            rolls[stamp] = float(bagio.roll_from_quaternion(q.x, q.y, q.z, q.w))
    return rolls


def test_a_websocket_client_sees_the_channels_and_receives_messages_while_a_replay_runs(
        colcon_install, probe):
    node = view = replay = client = None
    output = []
    expected = ('/view/roll', '/view/forecast', '/view/trajectory', '/view/band',
                '/view/weights', '/view/quiescence')
    try:
        node = start_node(colcon_install, probe)
        view = subprocess.Popen(
            [str(colcon_install['lib'] / 'view'), '--port', '0', '--ros-args', '-p',
             'use_sim_time:=true'], env=colcon_install['env'], stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True)
        lines, output = lines_of(view)
        port = served_port(lines, view)
        # The view's subscriptions are in the graph beside the node's.
        wait_for(lambda: probe.count_subscribers('/imu') >= 2 and all(
            probe.count_subscribers(t) >= 1 for t in (
                *FORECAST_TOPICS, '/roll_forecast/exceedance_limits')), node, view)

        with connect(f'ws://127.0.0.1:{port}', subprotocols=SUBPROTOCOLS, proxy=None,
                     open_timeout=TIMEOUT, max_size=None) as ws:
            client = FoxgloveClient(ws)
            assert ws.subprotocol in SUBPROTOCOLS
            client.wait(lambda: len(client.channels) == len(view_module.CHANNELS), view,
                        describe=lambda: client.ops)
            assert client.ops[0]['op'] == 'serverInfo'
            assert client.ops[0]['name'] == 'roll_forecaster view'
            topics = {c['topic']: c for c in client.channels.values()}
            assert set(topics) == set(view_module.CHANNELS)
            for topic, channel in topics.items():
                assert channel['encoding'] == 'json'
                assert channel['schemaEncoding'] == 'jsonschema'
                assert json.loads(channel['schema']) == view_module.CHANNELS[topic][1]
            client.subscribe_all()
            # Until the node publishes roll_forecast/exceedance (issue 23 item 2), and beside
            # it then: one message in its documented layout, which the view must unpack.
            exceedance = probe.create_publisher(
                Float64MultiArray, '/roll_forecast/exceedance',
                QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
            wait_for(lambda: exceedance.get_subscription_count() >= 1, view)
            exceedance.publish(exceedance_array([0.25, 0.75]))

            replay = subprocess.Popen(replay_command(colcon_install, '--rate', '2'),
                                      env=colcon_install['env'], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE, text=True)
            # Every channel, and a quiescence row labelled by the node's latched limits: the
            # probe's message may reach the view before the node's latched one does.
            client.wait(lambda: all(t in client.messages for t in expected) and any(
                labels(m) == DEGREES for _, m in client.messages['/view/quiescence']),
                node, view, describe=lambda: {t: len(m) for t, m in client.messages.items()})
    finally:
        results = {name: stop(process) for name, process in
                   (('replay', replay), ('view', view), ('node', node)) if process is not None}
    for name, (code, err) in results.items():
        assert code == 0, f'{name} exited {code}: {(err or "".join(output))[-2000:]}'

    got = client.messages
    rolls = bag_rolls()
    stamps = np.array(sorted(rolls))
    start_ns, end_ns = stamps[0], stamps[-1]
    for log_time, roll in got['/view/roll']:
        nearest = stamps[np.argmin(np.abs(stamps - roll['stamp'] * 1e9))]
        assert abs(nearest - roll['stamp'] * 1e9) < 1e3  # the float's resolution, ~0.2 µs
        assert roll['roll_deg'] == pytest.approx(math.degrees(rolls[nearest]), abs=1e-9)
    # use_sim_time: the log time is the bag's clock (once the first /clock has come).
    assert start_ns <= got['/view/roll'][-1][0] <= end_ns + 10**9
    for _, forecast in got['/view/forecast']:
        assert len(numbers(forecast['forecast_deg'])) == P
        assert max(map(abs, forecast['forecast_deg'])) < 45
    for _, trajectory in got['/view/trajectory']:
        np.testing.assert_allclose(trajectory['ahead_s'], DT * np.arange(1, P + 1), atol=1e-9)
        assert len(numbers(trajectory['roll_deg'])) == P
        assert start_ns * 1e-9 <= trajectory['stamp'] <= end_ns * 1e-9 + 1
    for _, band in got['/view/band']:
        assert len(numbers(band['lower_deg'])) == len(numbers(band['upper_deg'])) == P
        assert all(lo <= hi for lo, hi in zip(band['lower_deg'], band['upper_deg']))
    for _, weights in got['/view/weights']:
        means = numbers(weights['mean_weight'])
        assert sum(means) == pytest.approx(1.0, abs=1e-6)
        assert [e['value'] for e in weights['experts']] == means
        assert all(len(e['per_step']) == P for e in weights['experts'])
    # The probe's message, labelled by the node's limits or by their order (whichever came).
    probe_message = view_module.quiescence_message(exceedance_array([0.25, 0.75]))
    assert probe_message['quiescence'] in [m['quiescence'] for _, m in got['/view/quiescence']]
    # The node's latched roll_forecast/exceedance_limits label its rows in degrees, from the
    # first message that came after them on.
    labelled = [labels(m) == DEGREES for _, m in got['/view/quiescence']]
    assert labelled[labelled.index(True):] == [True] * (len(labelled) - labelled.index(True))

    # The live tab of the layout reads these channels and fields.
    layout = load_layout()
    (live_tab,) = [panels for title, panels in tab_panels(layout).items() if 'view' in title]
    for path in panel_paths(layout, live_tab):
        topic, rest = split_path(path)
        assert topic in topics, path
        if rest:
            numbers(evaluate(got[topic][-1][1], rest))
