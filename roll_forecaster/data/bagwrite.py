"""
Write rosbag2 MCAP bags that a killed process leaves readable, and make cut-off ones whole again.

``BagWriter`` (``replay --record``) writes with the ``mcap`` library: the chunk in progress is
closed and handed to the OS at least once every ``flush_period`` (1 s), and ``metadata.yaml`` is
written at the start and rewritten after each flush, so a process killed at any moment leaves a
bag every reader (``bagread.open_bag``) opens, missing at most the last second. ``reindex``
(``replay --reindex DIR``) rewrites a cut-off MCAP whole and ``metadata.yaml`` from the MCAP
files, like ``ros2 bag reindex``.
"""

import os
import pathlib
import threading

from roll_forecaster import __version__
from roll_forecaster.cli import UserError
from roll_forecaster.data.bagread import (_read_metadata, _RosbagsBag, CUSTOM_DATA_RECORD,
                                          MAX_TIME, METADATA, open_bag)
import yaml

FLUSH_PERIOD = 1.0  # s: the most a killed recording loses
CHUNK_SIZE = 1 << 20  # bytes: a chunk is also closed when it grows this large
CUT_SUFFIX = '.cut'  # reindex keeps a cut-off file's original bytes as NAME.mcap.cut
IDL_PREFIX = '=' * 80 + '\nIDL: '


def metadata_info(files, connections, counts, custom):
    """
    Return rosbag2 (version 9) metadata for MCAP ``files`` [(name, start ns, end ns, count)].

    ``connections`` are rosbags Connections, ``counts`` {connection id: message count}.
    """
    from rosbags.rosbag2.metadata import dump_qos_v9
    total = sum(count for *_, count in files)
    start = min((s for _, s, _, n in files if n), default=0)
    end = max((e for _, _, e, n in files if n), default=0)

    def span(first, last, count):
        return {'starting_time': {'nanoseconds_since_epoch': int(first) if count else 0},
                'duration': {'nanoseconds': int(last - first) if count else 0}}

    return {'rosbag2_bagfile_information': {
        'version': 9,
        'storage_identifier': 'mcap',
        'relative_file_paths': [name for name, *_ in files],
        **span(start, end, total),
        'message_count': total,
        'topics_with_message_count': [
            {'topic_metadata': {
                'name': c.topic, 'type': c.msgtype,
                'serialization_format': c.ext.serialization_format,
                'offered_qos_profiles': dump_qos_v9(list(c.ext.offered_qos_profiles)),
                'type_description_hash': c.digest},
             'message_count': int(counts.get(c.id, 0))}
            for c in connections],
        'compression_format': '',
        'compression_mode': '',
        'files': [{'path': name, **span(first, last, count), 'message_count': count}
                  for name, first, last, count in files],
        'custom_data': dict(custom) or None,
        'ros_distro': 'jazzy',
    }}


def write_metadata(path, info):
    """Write ``path/metadata.yaml`` atomically (a reader never sees half a file)."""
    path = pathlib.Path(path)
    tmp = path / f'{METADATA}.tmp'
    tmp.write_text(yaml.safe_dump(info, default_flow_style=False, sort_keys=False))
    os.replace(tmp, path / METADATA)


def _qos_text(profiles):
    from rosbags.rosbag2.metadata import dump_qos_v9
    dumped = dump_qos_v9(list(profiles))
    return yaml.safe_dump(dumped, default_flow_style=False).strip() if dumped else ''


class _McapFile:
    """An MCAP file being written with the ``mcap`` library (ros2 profile, zstd chunks)."""

    def __init__(self, path, custom, chunk_size=CHUNK_SIZE):
        from mcap.writer import CompressionType, Writer
        self.path = pathlib.Path(path)
        self.stream = open(self.path, 'xb')
        self.writer = Writer(self.stream, chunk_size=chunk_size,
                             compression=CompressionType.ZSTD)
        self.writer.start(profile='ros2', library=f'roll_forecaster-{__version__}')
        if custom:
            self.writer.add_metadata(CUSTOM_DATA_RECORD, dict(custom))
        self.schemas = {}
        self.counts = {}
        self.start_time, self.end_time = MAX_TIME, 0

    def add_channel(self, topic, msgtype, msgdef, offered_qos_profiles):
        if msgtype not in self.schemas:
            encoding = 'ros2idl' if msgdef.startswith(IDL_PREFIX) else 'ros2msg'
            self.schemas[msgtype] = self.writer.register_schema(msgtype, encoding,
                                                                msgdef.encode())
        channel_id = self.writer.register_channel(
            topic, 'cdr', self.schemas[msgtype],
            {'offered_qos_profiles': _qos_text(offered_qos_profiles)})
        self.counts[channel_id] = 0
        return channel_id

    def add_message(self, channel_id, log_time, data):
        self.writer.add_message(channel_id, log_time, bytes(data), log_time)
        self.counts[channel_id] += 1
        self.start_time = min(self.start_time, log_time)
        self.end_time = max(self.end_time, log_time)

    @property
    def message_count(self):
        return sum(self.counts.values())

    def flush(self):
        self.writer.flush()  # the chunk closed and written, the stream flushed to the OS

    def fsync(self):
        os.fsync(self.stream.fileno())

    def finish(self):
        self.writer.finish()
        self.stream.flush()
        os.fsync(self.stream.fileno())
        self.stream.close()

    def entry(self):
        return self.path.name, self.start_time, self.end_time, self.message_count


class BagWriter:
    """
    Write a rosbag2 directory (metadata.yaml + one .mcap) that a killed process leaves readable.

    The chunk in progress is closed, handed to the OS and fsynced, and ``metadata.yaml`` is
    rewritten, at least every ``flush_period`` seconds while messages come (a background
    thread, ``start_flushing``), so SIGKILL loses at most that much. Thread-safe.
    """

    def __init__(self, path, custom_data=None, flush_period=FLUSH_PERIOD, chunk_size=CHUNK_SIZE):
        self.path = pathlib.Path(path)
        self.flush_period = float(flush_period)
        self.custom = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self.path.mkdir(parents=True)  # FileExistsError: never write over a bag
        self.file = _McapFile(self.path / f'{self.path.name}.mcap', self.custom, chunk_size)
        self.connections = []
        self.lock = threading.Lock()
        self._flushing = threading.Lock()
        self.flushes = 0
        self._pending = False
        self._closed = False
        self._stop = threading.Event()
        self._thread = None
        self.flush(force=True)  # the header on disk, metadata.yaml from the start

    def add_connection(self, topic, msgtype, typestore, offered_qos_profiles=()):
        """Add a topic (message definition from ``typestore``); return its rosbags Connection."""
        from rosbags.interfaces import (Connection, ConnectionExtRosbag2, MessageDefinition,
                                        MessageDefinitionFormat)
        msgdef, _ = typestore.generate_msgdef(msgtype, ros_version=2)
        digest = typestore.hash_rihs01(msgtype)
        fmt = (MessageDefinitionFormat.IDL if msgdef.startswith(IDL_PREFIX)
               else MessageDefinitionFormat.MSG)
        with self.lock:
            channel_id = self.file.add_channel(topic, msgtype, msgdef, offered_qos_profiles)
            connection = Connection(
                id=channel_id, topic=topic, msgtype=msgtype, msgdef=MessageDefinition(fmt, msgdef),
                digest=digest, msgcount=0,
                ext=ConnectionExtRosbag2(serialization_format='cdr',
                                         offered_qos_profiles=list(offered_qos_profiles)),
                owner=self)
            self.connections.append(connection)
        return connection

    def write(self, connection, log_time, data):
        """Add one message (raw CDR) with its log time (ns)."""
        with self.lock:
            if self._closed:
                return
            self.file.add_message(connection.id, int(log_time), data)
            self._pending = True

    def _info(self):
        return metadata_info([self.file.entry()], self.connections, self.file.counts,
                             self.custom)

    def flush(self, force=False):
        """Close the chunk in progress, put it on disk, and rewrite metadata.yaml to match."""
        with self._flushing:  # writers wait only for the chunk, not for the disk
            with self.lock:
                if self._closed or not (self._pending or force):
                    return
                self.file.flush()
                self._pending = False
                info = self._info()
            self.file.fsync()
            write_metadata(self.path, info)  # never ahead of the MCAP on disk
            self.flushes += 1

    def start_flushing(self):
        """Flush every ``flush_period`` seconds in a daemon thread until ``close``."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._flush_loop, daemon=True,
                                            name='bag-flush')
            self._thread.start()

    def _flush_loop(self):
        while not self._stop.wait(self.flush_period):
            self.flush()

    def close(self):
        """Write the MCAP summary and the final metadata.yaml."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
        with self._flushing, self.lock:
            if self._closed:
                return
            self._closed = True
            self.file.finish()
            write_metadata(self.path, self._info())


def reindex(path, warn=None):
    """
    Make ``path`` a whole bag again: rewrite cut-off MCAP files whole, then metadata.yaml.

    A file without its summary is rewritten with every complete message it holds (its original
    bytes kept as NAME.mcap.cut); metadata.yaml then lists what the files hold. Returns the
    metadata written. Raises UserError for what ``open_bag`` cannot read, and for non-MCAP bags.
    """
    path = pathlib.Path(path)
    if not path.is_dir():
        raise UserError(f'{path}: cannot reindex (not a bag directory)')
    try:
        info = _read_metadata(path)
    except UserError:
        info = None  # the very thing reindex repairs
        stale = path / METADATA
        stale.replace(stale.with_name(f'{METADATA}{CUT_SUFFIX}'))
    bag = open_bag(path, warn=warn)
    try:
        if isinstance(bag.sources[0], _RosbagsBag):
            raise UserError(f'{path}: cannot reindex (only MCAP bags without file or message '
                            'compression are reindexed)')
        custom = bag.custom if info is None else {
            **bag.custom, **{str(k): str(v) for k, v in (info.get('custom_data') or {}).items()}}
        repaired = [source for source in bag.sources if source.recovered]
        for source in repaired:
            _rewrite_whole(source, custom)
    finally:
        bag.close()
    bag = open_bag(path, warn=None)
    try:
        files = [(s.path.name, s.start_time, s.end_time, s.message_count) for s in bag.sources]
        counts = {c.id: c.msgcount for c in bag.connections}
        info = metadata_info(files, bag.connections, counts, custom)
    finally:
        bag.close()
    write_metadata(path, info)
    info['repaired'] = [s.path.name for s in repaired]
    return info


def _rewrite_whole(source, custom):
    """Write a recovered file's messages as a complete MCAP in its place (original kept)."""
    tmp = source.path.with_name(source.path.name + '.tmp')
    tmp.unlink(missing_ok=True)
    out = _McapFile(tmp, custom)
    try:
        ids = {}
        for connection in source.connections:
            ids[connection.id] = out.add_channel(connection.topic, connection.msgtype,
                                                 connection.msgdef.data,
                                                 connection.ext.offered_qos_profiles)
        for log_time, channel_id, data in source.records:
            if channel_id in ids:
                out.add_message(ids[channel_id], log_time, data)
        out.finish()
    except BaseException:
        out.stream.close()
        tmp.unlink(missing_ok=True)
        raise
    source.path.replace(source.path.with_name(source.path.name + CUT_SUFFIX))
    os.replace(tmp, source.path)
