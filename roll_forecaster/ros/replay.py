"""
Play a rosbag2 (MCAP) bag into the ROS graph, optionally recording the node's answers.

Messages go out as the recorded CDR bytes (never decoded) with their original spacing in log
time, scaled by ``--rate`` (0: as fast as possible), on publishers with the recorded QoS. With
``--clock`` the bag time is published on ``/clock`` before every message, so nodes running with
``use_sim_time`` follow the bag. ``--record OUT`` writes an MCAP bag of the played messages (log
time = wall-clock publish time) and of ``--record-topics`` (log time = wall-clock receive time),
which is what ``evaluate live`` scores and what the publish-to-forecast latency is measured on.
The recording is flushed to disk at least once a second and its metadata.yaml kept current, so
a replay killed at any moment leaves a bag every reader opens (``data.bagwrite``);
``--reindex DIR`` makes such a bag whole again (like ``ros2 bag reindex``). A bag whose
metadata.yaml is missing or stale, or whose MCAP was cut off, is played from the MCAP itself.

Nothing is lost at the start: before the first message replay waits, bounded, until every
played topic that has a subscriber in the ROS graph is matched by its publisher, and says on
stderr what it waited for and how long (``roll_forecaster.ros.matching``).
``--wait-for-subscribers S`` waits up to S seconds for a subscriber on every played topic (a node
started at the same time); ``--wait-for-subscribers 0`` does not wait.
"""

import importlib
import sys
import threading
import time

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from roll_forecaster import cli, threads
from roll_forecaster.data import bagread, bagwrite
from roll_forecaster.ros.matching import GRAPH_WINDOW, wait_for_subscribers
from rosbags.typesys import get_typestore, Stores
from tqdm import tqdm

CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
RECORD_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
DEFAULT_RECORD_TOPICS = ('roll_forecast', 'roll_forecast/trajectory', 'roll_forecast/interval',
                         'roll_forecast/exceedance', 'roll_forecast/expert_weights')
DISCOVERY_PERIOD = 0.5  # s between looks for record topics that appeared in the graph
DEFAULT_WAIT = 5.0  # s: the default bound of the wait for the subscribers
ACK_WAIT = 5.0  # s: at the end, the longest wait for the reliable subscribers' acknowledgements


def message_class(msgtype):
    """Import the rclpy message class of ``pkg/msg/Name``."""
    package, _, name = msgtype.partition('/msg/')
    try:
        return getattr(importlib.import_module(f'{package}.msg'), name)
    except (ImportError, AttributeError):
        raise cli.UserError(f'message type {msgtype} is not installed') from None


def _policy(enum, recorded, default):
    """Map a recorded rosbags QoS policy onto rclpy (same rmw numbering); unknown -> default."""
    try:
        policy = enum(recorded.value)
    except ValueError:
        return default
    return default if policy.name in ('UNKNOWN', 'BEST_AVAILABLE') else policy


def recorded_qos(connection):
    """Return the QoS the topic was recorded with (first offered profile), else reliable."""
    profiles = getattr(connection.ext, 'offered_qos_profiles', None) or []
    if not profiles:
        return QoSProfile(depth=10)
    offered = profiles[0]
    return QoSProfile(
        history=_policy(HistoryPolicy, offered.history, HistoryPolicy.KEEP_LAST),
        depth=int(offered.depth) or 10,
        reliability=_policy(ReliabilityPolicy, offered.reliability, ReliabilityPolicy.RELIABLE),
        durability=_policy(DurabilityPolicy, offered.durability, DurabilityPolicy.VOLATILE))


def _parse_remaps(pairs):
    remaps = {}
    for pair in pairs:
        source, sep, target = pair.partition(':=')
        if not sep or not source or not target:
            raise cli.UserError(f'--remap {pair!r} is not FROM:=TO')
        remaps['/' + source.lstrip('/')] = '/' + target.lstrip('/')
    return remaps


class Recorder:
    """Write played and received messages to a crash-safe MCAP bag (``bagwrite.BagWriter``)."""

    def __init__(self, node, path, topics, custom_data=None):
        self.node = node
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.lock = threading.Lock()
        try:
            self.writer = bagwrite.BagWriter(path, custom_data=custom_data)
        except FileExistsError:
            raise cli.UserError(f'--record {path}: exists already, not overwriting') from None
        except OSError as error:
            raise cli.UserError(f'--record {path}: cannot write bag ({error.strerror})') from None
        self.writer.start_flushing()
        self.connections = {}
        self.wanted = {node.resolve_topic_name(t) for t in topics}
        self.subscriptions = {}

    def connection(self, topic, msgtype):
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msgtype, self.typestore)
        return self.connections[topic]

    def write(self, topic, msgtype, data):
        with self.lock:
            if self.writer is not None:
                self.writer.write(self.connection(topic, msgtype), time.time_ns(), data)

    def subscribe_new(self):
        """Subscribe to the wanted topics that have appeared in the graph since the last look."""
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.wanted and topic not in self.subscriptions:
                msgtype = types[0]

                def on_message(data, topic=topic, msgtype=msgtype):
                    self.write(topic, msgtype, data)
                self.subscriptions[topic] = self.node.create_subscription(
                    message_class(msgtype), topic, on_message, RECORD_QOS, raw=True)

    def close(self):
        with self.lock:
            writer, self.writer = self.writer, None
        writer.close()


def _reason(error):
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def _open_bag(path):
    """Open the bag to play from its MCAP itself; what was recovered is one warning line each."""
    return bagread.open_bag(path)


def reindex(path):
    """``--reindex DIR``: rewrite a cut-off MCAP whole, then metadata.yaml; print one line."""
    info = bagwrite.reindex(path)
    meta = info['rosbag2_bagfile_information']
    repaired = ''.join(f'; {name} was cut off: rewritten whole, the original kept as '
                       f'{name}{bagwrite.CUT_SUFFIX}' for name in info['repaired'])
    print(f'replay: reindexed {path}: {meta["message_count"]} messages on '
          f'{len(meta["topics_with_message_count"])} topic(s) in '
          f'{len(meta["relative_file_paths"])} file(s), metadata.yaml written{repaired}')
    return 0


def _messages(reader, connections, start):
    """Yield the bag's messages; a truncated or corrupt file ends in one UserError line."""
    messages = reader.messages(connections=connections, start=start)
    while True:
        try:
            message = next(messages)
        except StopIteration:
            return
        except Exception as error:  # rosbags and mcap raise their own errors for bad bytes
            raise cli.UserError(f'{reader.path}: cannot read bag ({_reason(error)})') from None
        yield message


def _acknowledged(publishers, seconds):
    """
    Wait up to ``seconds`` in all until the reliable subscribers acknowledged every message.

    A subscriber's reader can match the replay's writer after the writer matched it (discovery
    is not symmetric): the last messages reach it by the reliable protocol's retransmission,
    which needs the writer alive. Ending at once could lose them; best-effort topics return at
    once. Returns whether everything was acknowledged in time.
    """
    end = time.monotonic() + seconds
    acked = True
    for publisher in publishers:
        left = max(0.0, end - time.monotonic())
        acked &= publisher.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
    return acked


def _wait(seconds, interval=0.05):
    """Sleep up to ``seconds`` in small steps; return False once ROS is shut down."""
    end = time.monotonic() + seconds
    while rclpy.ok():
        left = end - time.monotonic()
        if left <= 0:
            return True
        time.sleep(min(left, interval))
    return False


def play(node, reader, connections, publishers, args, recorder, clock_pub):
    """Publish the bag once; return False if interrupted."""
    begin = reader.start_time + round(args.start_offset * 1e9)
    total = sum(c.msgcount for c in connections)
    wall_start, bag_start = None, None
    next_look = time.monotonic()
    with tqdm(total=total, unit='msg', file=sys.stderr, mininterval=1.0,
              desc='replay') as progress:
        for connection, stamp, data in _messages(reader, connections, begin):
            if wall_start is None:
                wall_start, bag_start = time.monotonic(), stamp
            if args.rate > 0:
                due = wall_start + (stamp - bag_start) * 1e-9 / args.rate
                if not _wait(due - time.monotonic()):
                    return False
            elif not rclpy.ok():
                return False
            if clock_pub is not None:
                clock = clock_pub.msg_type()
                clock.clock.sec, clock.clock.nanosec = divmod(stamp, 10**9)
                clock_pub.publish(clock)
            topic, publisher = publishers[connection.topic]
            data = bytes(data)
            publisher.publish(data)
            if recorder is not None:
                recorder.write(topic, connection.msgtype, data)
                if time.monotonic() >= next_look:
                    recorder.subscribe_new()
                    next_look = time.monotonic() + DISCOVERY_PERIOD
            progress.update()
    return True


@cli.run_main
def main(argv=None):
    """Replay a bag; exit 0 at its end (or on SIGINT with --loop)."""
    argv = sys.argv if argv is None else ['replay', *argv]
    parser = cli.parser(__doc__.strip().splitlines()[0])
    parser.add_argument('bag', nargs='?',
                        help='rosbag2 directory (metadata.yaml + .mcap; metadata.yaml may be '
                        'missing or stale) or one .mcap file')
    parser.add_argument('--reindex', metavar='DIR',
                        help='only rewrite DIR/metadata.yaml from its MCAP (a cut-off MCAP is '
                        'rewritten whole first) and exit')
    parser.add_argument('--rate', type=float, default=1.0,
                        help='playback speed factor; 0 plays as fast as possible')
    parser.add_argument('--loop', action='store_true', help='play again and again until SIGINT')
    parser.add_argument('--start-offset', type=float, default=0.0, metavar='S',
                        help='skip the first S seconds of the bag')
    parser.add_argument('--clock', action='store_true', help='publish the bag time on /clock')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC',
                        help='play only these topics (default: all)')
    parser.add_argument('--remap', nargs='+', default=[], metavar='FROM:=TO',
                        help='publish a recorded topic under another name')
    parser.add_argument('--record', metavar='OUT', help='record to this new MCAP bag directory')
    parser.add_argument('--record-topics', nargs='+', default=list(DEFAULT_RECORD_TOPICS),
                        metavar='TOPIC', help='topics to record (besides the played ones)')
    parser.add_argument('--wait-for-subscribers', type=float, default=None, metavar='S',
                        help='before the first message, wait up to S seconds until every played '
                        'topic is matched by a subscriber (for a node started at the same time); '
                        f'default: up to {DEFAULT_WAIT:g} s for the subscribers the graph shows '
                        f'(up to {GRAPH_WINDOW:g} s for it to show one); 0: no wait')
    parser.add_argument('--linger', type=float, default=1.0, metavar='S',
                        help='with --record: keep recording S seconds after the last message')
    # FROM:=TO outside --ros-args would be taken by rcl as a (deprecated) remap: split by hand.
    ros_start = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    args = parser.parse_args(argv[1:ros_start])
    threads.limit()  # one BLAS/OpenMP thread, also without the entry module
    if args.reindex is not None:
        if args.bag is not None:
            parser.error('--reindex DIR takes no bag to play')
        return reindex(args.reindex)
    if args.bag is None:
        parser.error('the following arguments are required: bag')
    if args.rate < 0 or args.start_offset < 0 or (args.wait_for_subscribers or 0) < 0:
        raise cli.UserError('--rate, --start-offset and --wait-for-subscribers must be >= 0')
    remaps = _parse_remaps(args.remap)
    reader = _open_bag(args.bag)
    try:
        connections = reader.connections
        if args.topics:
            wanted = {'/' + t.lstrip('/') for t in args.topics}
            unknown = wanted - {c.topic for c in connections}
            if unknown:
                raise cli.UserError(f'{args.bag}: bag has no topic(s) {sorted(unknown)}')
            connections = [c for c in connections if c.topic in wanted]
        if not sum(c.msgcount for c in connections):
            cut = [s.path.name for s in reader.sources if s.recovered]
            if cut and not reader.message_count:
                raise cli.UserError(f'{args.bag}: cannot read bag ({", ".join(cut)} ends without '
                                    'its summary and holds no complete message)')
            raise cli.UserError(f'{args.bag}: bag holds no messages'
                                + (' on the selected topics' if args.topics else ''))
        for connection in connections:
            try:
                message_class(connection.msgtype)
            except cli.UserError as error:
                raise cli.UserError(f'{args.bag}: topic {connection.topic}: {error} (leave it '
                                    'out with --topics)') from None
        return _run([argv[0], *argv[ros_start:]], args, reader, connections, remaps)
    finally:
        reader.close()


def _run(argv, args, reader, connections, remaps):
    started = time.monotonic()  # the DDS participant's discovery starts with rclpy.init
    rclpy.init(args=argv)
    node = rclpy.create_node('replay')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=_spin, args=(executor,), daemon=True)
    recorder = None
    try:
        publishers, played = {}, {}
        for connection in connections:
            topic = remaps.get(connection.topic, connection.topic)
            publisher = node.create_publisher(
                message_class(connection.msgtype), topic, recorded_qos(connection))
            publishers[connection.topic] = (topic, publisher)
            played[publisher.topic_name] = (publisher, connection.msgtype, True)
        clock_pub = None
        if args.clock:
            clock_pub = node.create_publisher(message_class(CLOCK_TYPE), '/clock', CLOCK_QOS)
            played[clock_pub.topic_name] = (clock_pub, CLOCK_TYPE, False)
        if args.record:
            recorder = Recorder(node, args.record, args.record_topics,
                                {'recorded_by': 'roll_forecaster replay', 'played': args.bag})
        spinner.start()
        bound = DEFAULT_WAIT if args.wait_for_subscribers is None else args.wait_for_subscribers
        if bound > 0:
            line = wait_for_subscribers(
                node, [(topic, *played[topic]) for topic in sorted(played)], bound,
                args.wait_for_subscribers is not None, started)
            if line is not None:
                print(line, file=sys.stderr, flush=True)
        if recorder is not None:
            recorder.subscribe_new()
        while play(node, reader, connections, publishers, args, recorder, clock_pub):
            if not args.loop:
                break
        _acknowledged([publisher for _, publisher in publishers.values()], ACK_WAIT)
        if recorder is not None:
            _wait(args.linger)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except _rclpy.RCLError:  # SIGINT shut the context down between a check and a publish
        if rclpy.ok():
            raise
    finally:
        if recorder is not None:
            recorder.close()
        executor.shutdown(timeout_sec=1.0)
        if spinner.is_alive():
            spinner.join()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _spin(executor):
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


if __name__ == '__main__':
    sys.exit(main())
