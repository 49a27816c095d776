"""
rosbag2 MCAP bags on disk: read in whatever state a crash left them, written so one loses little.

Every reader of the project (``bagio.read_bag``, ``scoring.read_recording``, ``replay``, and
through them ``evaluate bag|live`` and ``train --bag``) opens bags with ``open_bag``. It reads
the MCAP files themselves, never trusting ``metadata.yaml`` for what they hold: a complete file
through its summary (rosbags' indexed reader), a file without its summary (a recording whose
process died) by streaming its records with the ``mcap`` library up to the cut, which gives
every message of every complete chunk. ``metadata.yaml`` may be missing or stale; it only
contributes ``custom_data`` (else the MCAP's own metadata records do). What was recovered is
reported in ``Bag.notes`` (printed as ``<tool>: warning: ...`` lines).

``BagWriter`` (``replay --record``) writes with the ``mcap`` library: the chunk in progress is
closed and handed to the OS at least once every ``flush_period`` (1 s), and ``metadata.yaml`` is
written at the start and rewritten after each flush, so a process killed at any moment leaves a
bag every reader opens, missing at most the last second. ``reindex`` (``replay --reindex DIR``)
rewrites a cut-off MCAP whole and ``metadata.yaml`` from the MCAP files, like ``ros2 bag
reindex``.
"""

import heapq
import io
import os
import pathlib
import sys
import threading

from roll_forecaster import __version__
from roll_forecaster.cli import tool_name, UserError
import yaml

MCAP_MAGIC = b'\x89MCAP0\r\n'
METADATA = 'metadata.yaml'
FLUSH_PERIOD = 1.0  # s: the most a killed recording loses
CHUNK_SIZE = 1 << 20  # bytes: a chunk is also closed when it grows this large
CUSTOM_DATA_RECORD = 'custom_data'  # MCAP metadata record holding the bag's custom_data
CUT_SUFFIX = '.cut'  # reindex keeps a cut-off file's original bytes as NAME.mcap.cut
MAX_TIME = 2 ** 63 - 1
IDL_PREFIX = '=' * 80 + '\nIDL: '


def print_warning(text):
    """Print one ``<tool>: warning: text`` line on stderr."""
    print(f'{tool_name()}: warning: {text}', file=sys.stderr)


def _reason(error):
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def _key(connection):
    return connection.topic, connection.msgtype, connection.ext.serialization_format


def ends_complete(path):
    """Return True if the file ends with the MCAP magic (its writer finished it)."""
    with open(path, 'rb') as stream:
        if stream.seek(0, io.SEEK_END) < 2 * len(MCAP_MAGIC):
            return False
        stream.seek(-len(MCAP_MAGIC), io.SEEK_END)
        return stream.read() == MCAP_MAGIC


def _custom_from_records(records):
    """custom_data from MCAP metadata records: ours, or rosbag2's serialized metadata."""
    custom = {}
    for record in records:
        if record.name == CUSTOM_DATA_RECORD:
            custom.update(record.metadata)
        elif record.name == 'rosbag2' and 'serialized_metadata' in record.metadata:
            try:
                info = yaml.safe_load(record.metadata['serialized_metadata'])
                custom.update((info or {}).get('custom_data') or {})
            except (yaml.YAMLError, AttributeError, TypeError, ValueError):
                pass
    return custom


class _IndexedFile:
    """A complete MCAP file, read through its summary by rosbags."""

    recovered = False

    def __init__(self, path):
        from rosbags.rosbag2.storage_mcap import McapReader
        self.path = path
        self.reader = McapReader(path)
        self.reader.open()
        self.connections = list(self.reader.connections)
        meta = self.reader.metadata
        self.message_count = meta.message_count
        self.start_time = meta.start_time if meta.message_count else MAX_TIME
        self.end_time = meta.end_time - 1 if meta.message_count else 0

    def custom(self):
        from mcap.reader import make_reader
        try:
            with open(self.path, 'rb') as stream:
                return _custom_from_records(make_reader(stream).iter_metadata())
        except Exception:  # custom data is a nicety: a bag without it still reads
            return {}

    def messages(self, connections, start):
        return self.reader.messages(connections, start=start)

    def close(self):
        self.reader.close()


class _RecoveredFile:
    """An MCAP file without its summary: every complete record up to where it was cut."""

    recovered = True

    def __init__(self, path):
        from mcap.records import Channel, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader
        from rosbags.interfaces import (Connection, ConnectionExtRosbag2, MessageDefinition,
                                        MessageDefinitionFormat)
        from rosbags.rosbag2.metadata import parse_qos
        self.path = path
        self.size = path.stat().st_size
        schemas, channels, records, metadata = {}, {}, [], []
        self.cut = None
        with open(path, 'rb') as stream:
            try:
                for record in StreamReader(stream, validate_crcs=True).records:
                    if isinstance(record, Message):
                        if record.channel_id in channels:
                            records.append((record.log_time, record.channel_id, record.data))
                    elif isinstance(record, Channel) and record.schema_id in schemas:
                        channels[record.id] = record
                    elif isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, Metadata):
                        metadata.append(record)
            except Exception as error:  # the cut: a short read, or the torn record's bytes
                self.cut = _reason(error)
        records.sort(key=lambda record: record[0])
        self.records = records
        self._custom = _custom_from_records(metadata)
        counts = {}
        for _, channel_id, _ in records:
            counts[channel_id] = counts.get(channel_id, 0) + 1
        formats = {'ros2msg': MessageDefinitionFormat.MSG, 'ros2idl': MessageDefinitionFormat.IDL}
        self.connections = []
        for channel_id, channel in channels.items():
            schema = schemas[channel.schema_id]
            try:
                qos = parse_qos(channel.metadata.get('offered_qos_profiles', ''))
            except Exception:  # an unreadable QoS entry: play with the default profile
                qos = []
            self.connections.append(Connection(
                id=channel_id, topic=channel.topic, msgtype=schema.name,
                msgdef=MessageDefinition(formats.get(schema.encoding,
                                                     MessageDefinitionFormat.NONE),
                                         schema.data.decode('utf-8', 'replace')),
                digest='', msgcount=counts.get(channel_id, 0),
                ext=ConnectionExtRosbag2(serialization_format=channel.message_encoding,
                                         offered_qos_profiles=qos),
                owner=self))
        self.schemas, self.channels = schemas, channels
        self.message_count = len(records)
        self.start_time = records[0][0] if records else MAX_TIME
        self.end_time = records[-1][0] if records else 0

    def custom(self):
        return dict(self._custom)

    def messages(self, connections, start):
        wanted = {c.id: c for c in connections}
        start = -1 if start is None else start
        for log_time, channel_id, data in self.records:
            if channel_id in wanted and log_time >= start:
                yield wanted[channel_id], log_time, data

    def close(self):
        self.records = []


class _RosbagsBag:
    """A bag only rosbags reads from its metadata (sqlite3, file or message compression)."""

    recovered = False

    def __init__(self, path):
        from rosbags.rosbag2 import Reader
        self.path = path
        self.reader = Reader(path)
        self.reader.open()
        self.connections = list(self.reader.connections)
        self.message_count = self.reader.message_count
        self.start_time = self.reader.start_time if self.message_count else MAX_TIME
        self.end_time = self.reader.end_time - 1 if self.message_count else 0

    def custom(self):
        return dict(self.reader.storage.metadata.custom or {})

    def messages(self, connections, start):
        return self.reader.messages(connections, start=start)

    def close(self):
        self.reader.close()


class Bag:
    """
    One bag (a rosbag2 directory or a single .mcap file), read from its MCAP files.

    ``connections``: rosbags ``Connection`` objects, one per (topic, type, serialization) over
    all files, ``msgcount`` = what the files hold. ``start_time`` / ``end_time``: the earliest
    and latest log time (ns). ``custom``: the bag's custom_data. ``notes``: what was recovered
    (missing or stale metadata.yaml, cut-off files), one line each.
    """

    def __init__(self, path, sources, custom, notes):
        from rosbags.interfaces import Connection
        self.path = path
        self.sources = sources
        self.custom = custom
        self.notes = notes
        merged = {}
        for source in sources:
            for connection in source.connections:
                key = _key(connection)
                if key in merged:
                    merged[key]['msgcount'] += connection.msgcount
                else:
                    merged[key] = dict(connection._asdict(), id=len(merged) + 1, owner=self)
        self.connections = [Connection(**fields) for fields in merged.values()]
        self._by_key = {_key(c): c for c in self.connections}
        self.message_count = sum(source.message_count for source in sources)
        self.start_time = min((s.start_time for s in sources), default=MAX_TIME)
        self.end_time = max((s.end_time for s in sources), default=0)

    @property
    def topics(self):
        """Return {topic: message count}."""
        counts = {}
        for connection in self.connections:
            counts[connection.topic] = counts.get(connection.topic, 0) + connection.msgcount
        return counts

    def messages(self, connections=(), start=None):
        """Yield (connection, log time ns, raw CDR bytes) in log-time order, from ``start`` on."""
        wanted = {_key(c) for c in (connections or self.connections)}
        streams = []
        for source in self.sources:
            chosen = [c for c in source.connections if _key(c) in wanted]
            if chosen:
                streams.append(self._mapped(source.messages(chosen, start)))
        if len(streams) == 1:
            return streams[0]
        return heapq.merge(*streams, key=lambda message: message[1])

    def _mapped(self, messages):
        for connection, log_time, data in messages:
            yield self._by_key[_key(connection)], log_time, data

    def close(self):
        """Close every file."""
        sources, self.sources = self.sources, []
        for source in sources:
            source.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _read_metadata(path):
    """Return the rosbag2_bagfile_information of ``path/metadata.yaml``, None if it is absent."""
    metapath = path / METADATA
    if not metapath.is_file():
        return None
    hint = f'`replay --reindex {path}` writes it again from the MCAP'
    try:
        info = yaml.safe_load(metapath.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        raise UserError(f'{path}: cannot read bag ({METADATA} is not valid YAML: '
                        f'{_reason(error)}; {hint})') from None
    if not isinstance(info, dict) or not isinstance(
            info.get('rosbag2_bagfile_information'), dict):
        raise UserError(f'{path}: cannot read bag ({METADATA} holds no '
                        f'rosbag2_bagfile_information; {hint})')
    return info['rosbag2_bagfile_information']


def _mcap_files(path, info, notes):
    listed = []
    if info is not None:
        for name in info.get('relative_file_paths') or []:
            listed.append(path / pathlib.PurePath(str(name)).name)
    present = [p for p in listed if p.is_file()]
    missing = [p.name for p in listed if not p.is_file()]
    others = sorted(p for p in path.glob('*.mcap') if p not in present and p.is_file())
    if missing:
        if not present and not others:
            raise UserError(f'{path}: cannot read bag ({METADATA} names {missing}, which are '
                            'missing)')
        notes.append(f'{METADATA} names missing file(s) {missing}')
    if others and info is not None:
        notes.append(f'{METADATA} does not name {[p.name for p in others]}')
    return present + others


def _open_sources(files):
    sources = []
    try:
        for path in files:
            sources.append(_IndexedFile(path) if ends_complete(path) else _RecoveredFile(path))
    except BaseException:
        for source in sources:
            source.close()
        raise
    return sources


def open_bag(path, warn=print_warning):
    """
    Open a bag for reading: a rosbag2 directory (metadata.yaml optional) or one .mcap file.

    Raises UserError (one line ``PATH: cannot read bag (reason)``) for a missing path, a
    directory without MCAP files, an unparseable metadata.yaml, or a complete file that is
    corrupt. Each note about what was recovered goes to ``warn`` (None: keep quiet).
    """
    path = pathlib.Path(path)
    notes = []
    try:
        if not path.exists():
            raise UserError(f'{path}: cannot read bag (no such bag)')
        if path.is_dir():
            info = _read_metadata(path)
            if info is not None and (
                    str(info.get('storage_identifier', 'mcap')) != 'mcap'
                    or str(info.get('compression_mode') or '').lower() in ('file', 'message')):
                source = _RosbagsBag(path)
                return Bag(path, [source], source.custom(), notes)
            files = _mcap_files(path, info, notes)
            if not files:
                raise UserError(f'{path}: cannot read bag (not a rosbag2 directory: no '
                                f'{METADATA} and no .mcap file)' if info is None else
                                f'{path}: cannot read bag ({METADATA} names no .mcap file)')
        elif path.suffix == '.db3':
            source = _RosbagsBag(path)
            return Bag(path, [source], source.custom(), notes)
        else:
            info, files = None, [path]
        sources = _open_sources(files)
    except UserError:
        raise
    except Exception as error:  # rosbags, mcap and OS errors all mean an unreadable bag
        raise UserError(f'{path}: cannot read bag ({_reason(error)})') from None
    for source in sources:
        if source.recovered:
            notes.append(f'{source.path.name} ends without its summary (a recording cut off): '
                         f'read its {source.message_count} complete message(s) of '
                         f'{source.size} bytes')
    custom = {}
    for source in sources:
        custom.update(source.custom())
    if info is not None:
        custom.update({str(k): str(v) for k, v in (info.get('custom_data') or {}).items()})
    bag = Bag(path, sources, custom, notes)
    if path.is_dir():
        hint = f'read the MCAP itself (`replay --reindex {path}` rewrites it)'
        if info is None:
            notes.append(f'no {METADATA}: {hint}')
        elif _stale(info, bag):
            notes.append(f'{METADATA} is stale (lists {info.get("message_count")} messages, '
                         f'the MCAP holds {bag.message_count}): {hint}')
    if warn is not None:
        for note in notes:
            warn(f'{path}: {note}')
    return bag


def _stale(info, bag):
    """Return True if metadata.yaml's counts differ from what the MCAP files hold."""
    try:
        listed = {}
        for entry in info.get('topics_with_message_count') or []:
            name = entry['topic_metadata']['name']
            listed[name] = listed.get(name, 0) + int(entry['message_count'])
        total = int(info['message_count'])
    except (KeyError, TypeError, ValueError):
        return True
    held = {topic: count for topic, count in bag.topics.items() if count}
    return total != bag.message_count or {t: n for t, n in listed.items() if n} != held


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
