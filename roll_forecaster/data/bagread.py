"""
Read rosbag2 bags from their MCAP files, in whatever state a crash left them.

Every reader of the project (``bagio.read_bag``, ``recording.read_recording``, ``replay``, and
through them ``evaluate bag|live`` and ``train --bag``) opens bags with ``open_bag``. It reads
the MCAP files themselves, never trusting ``metadata.yaml`` for what they hold: a complete file
through its summary (rosbags' indexed reader), a file without its summary (a recording whose
process died) by streaming its records with the ``mcap`` library up to the cut, which gives
every message of every complete chunk. ``metadata.yaml`` may be missing or stale; it only
contributes ``custom_data`` (else the MCAP's own metadata records do). What was recovered is
reported in ``Bag.notes`` (printed as ``<tool>: warning: ...`` lines). Writing bags, and making a
cut-off one whole again, is ``bagwrite``.
"""

import heapq
import io
import pathlib
import sys

from roll_forecaster.cli import tool_name, UserError
import yaml

MCAP_MAGIC = b'\x89MCAP0\r\n'
METADATA = 'metadata.yaml'
CUSTOM_DATA_RECORD = 'custom_data'  # MCAP metadata record holding the bag's custom_data
MAX_TIME = 2 ** 63 - 1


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
