"""Every message a process sends and receives, in MCAP; and the reader that takes a run's files as one record.

Recording: each process of a run writes its own file, ``<run_dir>/record/<node>.mcap`` (``node`` is
the process name of ``processes.json``: ``env_server``, ``agent_<i>``). Queries and replies are
invisible to a passive subscriber, so every node records what it sends (``tx``) and what it
receives (``rx``) itself:

* profile ``kth``; one channel per (key, direction) and message type: the topic is the Zenoh key
  expression as sent or received (an advice query's is the get's selector ``kth/<run>/advice/*``,
  a reply's the advisor's key ``kth/<run>/advice/agent_<j>``), message encoding ``msgpack``,
  schema id 0, channel metadata ``direction`` (``tx``/``rx``), ``node``, ``type`` (the message
  type tag, ``obs`` ... ``stop``) and ``status``;
* ``status`` marks received messages the node dropped: ``ok``, ``rejected`` (it did not decode, or
  it was out of place when it arrived: counted in ``rejected_messages``) or ``late`` (an advice
  reply that came after its get was over). A rejected message lies on its own channel beside the
  ``ok`` one of the same key, so the summary statistics count both without a scan;
* the data is the payload exactly as sent or received (also the rejected ones), the sequence a
  per-channel counter; ``log_time`` is ``time.time_ns()`` when the node sent the message or took
  it from its inbox, ``publish_time`` the same (Zenoh samples carry no timestamp in this
  configuration; MCAP asks for the log time then);
* metadata records ``kth.record`` (record and wire schema versions, node, run id, the field's
  sizes), ``kth.config`` (the node's configuration, values as JSON) and ``kth.versions`` at the
  start, ``kth.recorder`` (messages, CPU seconds spent packing and writing) at the end;
* the node's threads only queue a message (a time stamp and a deque append); a thread writes the
  queue out as MCAP records, in chunks of at most ``chunk_size`` bytes, every ``flush_interval``
  (0.5) seconds, so a killed writer loses at most the last ``flush_interval`` seconds (and the
  chunk it was writing, if the kill comes in the middle of it).

Liveliness tokens (``ctl/alive``), Zenoh's error replies (a get's timeout) and the end of a get are
not messages of the wire contract and are not recorded; the launcher's own router session (it
only listens to ``ctl/progress``) records nothing.

Reading: :func:`open_record` takes a run directory (its ``record/*.mcap``, or the ``*.mcap`` in the
directory itself) or one file. Counts come from each file's summary statistics; a file without a
summary (its writer was killed) is scanned with :class:`mcap.stream_reader.StreamReader` up to the
cut, and the record says so. Files that cannot be read at all (not MCAP, not a kth record, a newer
record or wire version) raise :class:`RecordError` for a single file and are listed in
``problems`` for a directory; the processes of ``processes.json`` without a file are ``missing``.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
import zlib
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from protocol.constants import TRANSFER_KIND_OF
from protocol.versions import versions

#: Layout of a kth record (profile, channel metadata, metadata records). A reader refuses newer ones.
RECORD_VERSION = 1
PROFILE = "kth"
ENCODING = "msgpack"
MAGIC = b"\x89MCAP0\r\n"
TX, RX = "tx", "rx"
OK, REJECTED, LATE = "ok", "rejected", "late"
#: The name of a message type in counts: the transfer kinds by their counter names, the others by their tag.
ENVIRONMENT_KINDS = ("obs", "act", "state")
CONTROL_KINDS = ("ready", "report", "progress", "stop")


def kind_name(msg_type: str) -> str:
    """``experience``, ``advice_query``, ``advice_reply`` for transfer messages; the type tag otherwise."""
    return TRANSFER_KIND_OF.get(msg_type, msg_type)


# =============================================================================== recording
class NullRecorder:
    """What a node records with when recording is off: nothing, at the cost of a method call."""

    path = None
    failed = None

    def tx(self, key, msg_type: str, payload: bytes) -> None:
        pass

    def rx(self, key, msg_type: str, payload: bytes, status: str = OK) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ChunkWriter:
    """An MCAP writer whose hot path packs message records straight into the chunk buffer.

    ``mcap.writer.Writer`` spends 20-50 us of Python per message (a record object, a record builder,
    a message index object); a node sends and receives about ten messages per step, so here a
    message is one ``struct.pack`` and two ``bytearray`` appends (about 1-2 us), and every other
    record (header, metadata, channels, chunks, indexes, statistics, summary offsets, footer) is
    written by the mcap package's own record classes. Files read back with ``mcap.reader`` and
    ``mcap.stream_reader`` (tests/test_recording.py). Not thread-safe: :class:`Recorder` locks.
    """

    _MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time

    def __init__(self, stream, chunk_size: int = 64 * 1024, compression: str = "zstd") -> None:
        if compression == "zstd":
            import zstandard

            self._compress = zstandard.ZstdCompressor().compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        elif compression == "none":
            compression, self._compress = "", None
        else:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self.compression = compression
        self.stream = stream
        self.chunk_size = chunk_size
        self.pos = 0
        self.channels: dict[int, object] = {}
        self.message_counts: dict[int, int] = {}
        self.message_count = 0
        self.start_time = self.end_time = 0
        self._chunk = bytearray()
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0
        self._index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_indexes: list = []
        self._metadata_indexes: list = []

    def _emit(self, record) -> int:
        from mcap.data_stream import RecordBuilder

        b = RecordBuilder()
        record.write(b)
        data = b.end()
        self.stream.write(data)
        self.pos += len(data)
        return len(data)

    def start(self, profile: str, library: str) -> None:
        from mcap.records import Header

        self.stream.write(MAGIC)
        self.pos = len(MAGIC)
        self._emit(Header(profile=profile, library=library))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        from mcap.records import Metadata, MetadataIndex

        self.flush_chunk()
        offset = self.pos
        length = self._emit(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        """A channel record in the chunk in progress (before its first message, in the same or an earlier chunk)."""
        from mcap.data_stream import RecordBuilder
        from mcap.records import Channel as ChannelRecord

        cid = len(self.channels) + 1
        ch = ChannelRecord(id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                           metadata=dict(metadata))
        self.channels[cid] = ch
        self.message_counts[cid] = 0
        b = RecordBuilder()
        ch.write(b)
        self._chunk += b.end()
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        chunk = self._chunk
        if self._chunk_messages:
            if log_time < self._chunk_start:
                self._chunk_start = log_time
            if log_time > self._chunk_end:
                self._chunk_end = log_time
        else:
            self._chunk_start = self._chunk_end = log_time
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = []
        idx += (log_time, len(chunk))  # flat (time, offset) pairs of the message index
        chunk += self._MESSAGE.pack(0x05, 22 + len(data), channel_id, sequence, log_time, publish_time)
        chunk += data
        self._chunk_messages += 1
        self.message_counts[channel_id] += 1
        if len(chunk) >= self.chunk_size:
            self.flush_chunk()

    def flush_chunk(self) -> None:
        """Write the chunk in progress (if it holds a message) and its message indexes."""
        from mcap.records import Chunk, ChunkIndex

        if not self._chunk_messages:
            return
        data = bytes(self._chunk)
        packed = self._compress(data) if self._compress is not None else data
        start = self.pos
        length = self._emit(Chunk(compression=self.compression, data=packed, message_start_time=self._chunk_start,
                                  message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(data),
                                  uncompressed_size=len(data)))
        index_start, offsets = self.pos, {}
        for cid, flat in self._index.items():  # message index records: channel id, then (time, offset) pairs
            offsets[cid] = self.pos
            k = len(flat)
            rec = struct.pack(f"<BQHI{k}Q", 0x07, 6 + 8 * k, cid, 8 * k, *flat)
            self.stream.write(rec)
            self.pos += len(rec)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end, chunk_start_offset=start,
            chunk_length=length, message_index_offsets=offsets, message_index_length=self.pos - index_start,
            compression=self.compression, compressed_size=len(packed), uncompressed_size=len(data)))
        if self.message_count:
            self.start_time = min(self.start_time, self._chunk_start)
        else:
            self.start_time = self._chunk_start
        self.end_time = max(self.end_time, self._chunk_end)
        self.message_count += self._chunk_messages
        self._chunk = bytearray()
        self._chunk_messages = 0
        self._index = {}

    def flush(self) -> None:
        """Write the chunk in progress and flush the stream (to the OS: a killed process loses nothing more)."""
        self.flush_chunk()
        self.stream.flush()

    def finish(self) -> None:
        """The last chunk, the data end, the summary (channels, statistics, metadata and chunk indexes), the footer."""
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        self.flush_chunk()
        self._emit(DataEnd(data_section_crc=0))
        summary_start = self.pos
        offsets = []

        def group(opcode, records) -> None:
            start = self.pos
            for r in records:
                self._emit(r)
            if self.pos > start:
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=start, group_length=self.pos - start))

        group(Opcode.CHANNEL, self.channels.values())
        group(Opcode.STATISTICS, [Statistics(
            message_count=self.message_count, schema_count=0, channel_count=len(self.channels), attachment_count=0,
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self.start_time, message_end_time=self.end_time,
            channel_message_counts=dict(self.message_counts))])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        summary_offset_start = self.pos
        for o in offsets:
            self._emit(o)
        self._emit(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=0))
        self.stream.write(MAGIC)
        self.stream.flush()


CLOSE_TIMEOUT_S = 30.0  # how long close() waits for the writer thread's last disk write


class Recorder(NullRecorder):
    """One process's MCAP file.

    The hot path (:meth:`tx`, :meth:`rx`, from any thread) only stamps the time and appends to a
    deque (atomic under the GIL: no lock); a thread turns the queued messages into MCAP records and
    writes a chunk every ``flush_interval`` seconds (and when a chunk reaches ``chunk_size``), in
    slices that give the GIL back between them, so that the node's own thread, which waits on
    its peers in lockstep, is not held up by the recording. A killed process loses what is queued
    or in the chunk in progress: at most the last ``flush_interval`` seconds.

    A write error (disk full) is logged once and ends the recording; the node goes on, and the file
    is left without a summary, which the reader reports. Messages recorded after :meth:`close` are
    dropped.
    """

    #: Messages packed between two short sleeps of the writing thread: a sleep gives the GIL (and the core)
    #: to the node's own threads at once, where a bare release would let this thread take it straight back.
    _SLICE = 16
    _PAUSE_S = 0.0002

    def __init__(self, path: str | os.PathLike, node: str, run_id: str, config: dict[str, Any] | None = None,
                 field: dict[str, int] | None = None, *, chunk_size: int = 64 * 1024, flush_interval: float = 0.5,
                 compression: str = "zstd", log=None) -> None:
        from protocol.messages import SCHEMA_VERSION

        if not flush_interval > 0:
            raise ValueError(f"flush_interval must be > 0, got {flush_interval}")
        self.path = Path(path)
        self.node = node
        self.log = log
        self.failed: str | None = None
        self.flush_interval = flush_interval
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = ChunkWriter(self._file, chunk_size, compression)
        self._lock = threading.Lock()  # the writer: the flushing thread, flush() and close()
        self._queue: deque = deque()
        self._channels: dict[tuple, list[int]] = {}  # (key object, direction, type, status) -> [channel id, sequence]
        self._topics: dict[tuple[str, str, str, str], list[int]] = {}  # the same by topic string
        self.messages = 0
        self.write_cpu_s = 0.0  # CPU time of the thread(s) packing and writing (thread_time), for kth.recorder
        import mcap

        self._writer.start(profile=PROFILE, library=f"kth recording {RECORD_VERSION}; mcap {mcap.__version__}")
        rec = {"record_version": str(RECORD_VERSION), "schema_version": str(SCHEMA_VERSION), "node": node,
               "run_id": run_id, "started_ns": str(time.time_ns()), "pid": str(os.getpid())}
        rec |= {k: str(int(v)) for k, v in (field or {}).items()}
        self._writer.add_metadata("kth.record", rec)
        self._writer.add_metadata("kth.config", {str(k): json.dumps(_jsonable(v)) for k, v in (config or {}).items()})
        self._writer.add_metadata("kth.versions", versions())
        self._writer.flush()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flush_loop, name=f"mcap-flush-{node}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ hot path
    def tx(self, key, msg_type: str, payload: bytes) -> None:
        """Record a message this node sent on ``key`` (a str or a declared Zenoh key expression)."""
        self._queue.append((time.time_ns(), key, TX, msg_type, OK, payload))

    def rx(self, key, msg_type: str, payload: bytes, status: str = OK) -> None:
        """Record a message this node received on ``key`` (``status``: ``ok``, ``rejected``, ``late``)."""
        self._queue.append((time.time_ns(), key, RX, msg_type, status, payload))

    # ------------------------------------------------------------------ writing
    def _drain(self) -> None:
        """With the lock held: queued messages to MCAP records."""
        q, w = self._queue, self._writer
        pop, channels = q.popleft, self._channels
        k = 0
        while q:
            t, key, direction, msg_type, status, payload = pop()
            if w is None:
                continue
            ck = (key, direction, msg_type, status)
            ch = channels.get(ck)
            if ch is None:
                ch = channels[ck] = self._channel(str(key), direction, msg_type, status)
            ch[1] = (ch[1] + 1) & 0xFFFFFFFF
            w.add_message(ch[0], t, payload, t, ch[1])
            self.messages += 1
            k += 1
            if k % self._SLICE == 0:
                time.sleep(self._PAUSE_S)

    def _channel(self, topic: str, direction: str, msg_type: str, status: str) -> list[int]:
        tk = (topic, direction, msg_type, status)
        ch = self._topics.get(tk)
        if ch is None:
            cid = self._writer.register_channel(topic, ENCODING, 0, {
                "direction": direction, "node": self.node, "type": msg_type, "status": status})
            ch = self._topics[tk] = [cid, 0]
        return ch

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval):
            self.flush()

    def flush(self) -> None:
        """Write everything recorded so far to the file now (the thread does it every ``flush_interval``)."""
        with self._lock:
            if self._writer is None:
                self._queue.clear()
                return
            c0 = time.thread_time()
            try:
                self._drain()
                self._writer.flush()
            except (OSError, ValueError) as exc:
                self._fail(exc)
            self.write_cpu_s += time.thread_time() - c0

    def _fail(self, exc: Exception) -> None:
        """Called with the lock held: stop recording, leave the file as it is (no summary)."""
        self.failed = f"{type(exc).__name__}: {exc}"
        self._writer = None
        self._queue.clear()
        try:
            self._file.close()
        except OSError:
            pass
        if self.log is not None:
            self.log.error("recording to %s stopped: %s; the file has no summary (the reader scans it)",
                           self.path, self.failed)

    def close(self) -> None:
        """Write what is queued, the last chunk, the summary (channels, statistics, indexes) and the footer."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(CLOSE_TIMEOUT_S)
            if self._thread.is_alive():  # a hung disk: leave the file without its summary (the reader scans it)
                if self.log is not None:
                    self.log.error("recording to %s: the writer thread did not finish within %g s; closing without "
                                   "the summary", self.path, CLOSE_TIMEOUT_S)
                return
        with self._lock:
            if self._writer is None:
                return
            try:
                c0 = time.thread_time()
                self._drain()
                self.write_cpu_s += time.thread_time() - c0
                self._writer.add_metadata("kth.recorder", {
                    "messages": str(self.messages), "write_cpu_s": f"{self.write_cpu_s:.6f}",
                    "closed_ns": str(time.time_ns())})
                self._writer.finish()
                self._file.close()
            except (OSError, ValueError) as exc:
                self._fail(exc)
            self._writer = None


def _jsonable(v: Any) -> Any:
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return str(v)


def field_of(mnt) -> dict[str, int]:
    """The sizes of an :class:`env_server.mnt_core.MNTConfig` field, for ``kth.record`` (a reader decodes with them)."""
    return {"n_agents": mnt.n_agents, "obs_dim": mnt.obs_dim, "n_mines": mnt.n_mines, "size": mnt.size,
            "max_steps": mnt.max_steps}


def open_recorder(path, node: str, run_id: str, config=None, field=None, log=None) -> NullRecorder:
    """A :class:`Recorder` writing ``path``, or a :class:`NullRecorder` when ``path`` is None."""
    if path is None:
        return NullRecorder()
    return Recorder(path, node, run_id, config, field, log=log)


# ================================================================================= reading
class RecordError(Exception):
    """Nothing sound can be read: not an MCAP file, not a kth record, a newer version, no files."""


@dataclass
class Channel:
    """One recorded channel and how many messages it holds (bytes: known after a scan)."""

    node: str
    topic: str
    direction: str
    type: str
    status: str
    messages: int = 0
    bytes: int | None = None

    @property
    def kind(self) -> str:
        return kind_name(self.type)


@dataclass
class FileRecord:
    """One process's file."""

    path: Path
    node: str
    run_id: str | None
    metadata: dict[str, dict[str, str]]
    channels: dict[int, Channel]
    source: str  # "summary": counts from the summary statistics; "scan": a stream scan (no usable summary)
    complete: bool  # every message the writer wrote is counted
    note: str = ""

    @property
    def messages(self) -> int:
        return sum(c.messages for c in self.channels.values())

    @property
    def config(self) -> dict[str, Any]:
        return {k: json.loads(v) for k, v in self.metadata.get("kth.config", {}).items()}

    @property
    def field(self) -> dict[str, int]:
        rec = self.metadata.get("kth.record", {})
        return {k: int(rec[k]) for k in ("n_agents", "obs_dim", "n_mines", "size", "max_steps") if k in rec}


@dataclass
class Message:
    """A recorded message, as :meth:`Record.messages` yields them."""

    node: str
    channel: Channel
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


def _check_metadata(path: Path, name: str, data: dict[str, str]) -> None:
    from protocol.messages import SCHEMA_VERSION

    if name != "kth.record":
        return
    try:
        rv, sv = int(data.get("record_version", "0")), int(data.get("schema_version", "0"))
    except ValueError:
        raise RecordError(f"{path}: its kth.record metadata is malformed: {data}") from None
    if rv > RECORD_VERSION:
        raise RecordError(f"{path}: written by a newer kth (record version {rv}; this kth reads up to "
                          f"{RECORD_VERSION}): upgrade kth to read it")
    if sv > SCHEMA_VERSION:
        raise RecordError(f"{path}: its messages use wire schema version {sv}, newer than this kth's "
                          f"{SCHEMA_VERSION}: upgrade kth to read it")


def _channel_of(ch, node_default: str) -> Channel:
    md = ch.metadata or {}
    return Channel(md.get("node", node_default), ch.topic, md.get("direction", "?"), md.get("type", "?"),
                   md.get("status", OK))


def _check_magic(path: Path) -> None:
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as exc:
        raise RecordError(f"{path}: cannot read it: {exc.strerror}") from None
    if len(head) < len(MAGIC):
        raise RecordError(f"{path}: not an MCAP file ({len(head)} bytes: empty or cut before the magic)")
    if head != MAGIC:
        raise RecordError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")


def read_file(path: str | os.PathLike, scan: bool = False) -> FileRecord:
    """One process's file: counts per channel from its summary, or from a stream scan when it has none
    (``scan=True`` always scans, which also counts bytes). Raises :class:`RecordError` when nothing in
    it can be read."""
    from mcap.reader import make_reader

    path = Path(path)
    _check_magic(path)
    if not scan:
        try:
            with open(path, "rb") as f:
                reader = make_reader(f)
                header = reader.get_header()
                summary = reader.get_summary()
                if summary is not None and summary.statistics is not None:
                    meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                    rec = _kth_metadata(path, header.profile, meta)
                    chans = {cid: _channel_of(ch, rec.get("node", path.stem)) for cid, ch in summary.channels.items()}
                    for cid, n in summary.statistics.channel_message_counts.items():
                        if cid in chans:
                            chans[cid].messages = int(n)
                    return FileRecord(path, rec.get("node", path.stem), rec.get("run_id"), meta, chans, "summary", True)
        except RecordError:
            raise
        except Exception as exc:  # McapError, struct.error on a cut record, a bad offset, ...: scan instead
            reason = f"its summary cannot be read ({type(exc).__name__})"
        else:
            reason = "it has no summary"
    else:
        reason = "scan asked for"
    return _scan_file(path, reason)


def _kth_metadata(path: Path, profile: str, meta: dict[str, dict[str, str]]) -> dict[str, str]:
    rec = meta.get("kth.record")
    if rec is None:
        raise RecordError(f"{path}: an MCAP file but not a kth record (profile {profile!r}, no kth.record metadata)")
    _check_metadata(path, "kth.record", rec)
    return rec


def _iter_stream(path: Path):
    """(record, offset) of every record up to the end or the cut; the last item is (None, reason) on a cut."""
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True)
        it = iter(reader.records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except Exception as exc:  # a cut record: EndOfFile (an McapError), struct.error, a bad CRC, ...
                yield None, f"{type(exc).__name__}{': ' + str(exc) if str(exc) else ''}"
                return
            yield rec, f.tell()


def _scan_file(path: Path, reason: str) -> FileRecord:
    from mcap.records import Channel as ChannelRecord
    from mcap.records import DataEnd, Header
    from mcap.records import Message as MessageRecord
    from mcap.records import Metadata

    meta: dict[str, dict[str, str]] = {}
    chans: dict[int, Channel] = {}
    profile, node = None, path.stem
    data_end = False
    cut = None
    last_offset = 0
    for rec, where in _iter_stream(path):
        if rec is None:
            cut = where
            break
        last_offset = where
        if isinstance(rec, MessageRecord):
            ch = chans.get(rec.channel_id)
            if ch is None:  # a message before its channel: not written by this writer, count it apart
                ch = chans[rec.channel_id] = Channel(node, f"<channel {rec.channel_id}>", "?", "?", "?")
            ch.messages += 1
            ch.bytes = (ch.bytes or 0) + len(rec.data)
        elif isinstance(rec, ChannelRecord):
            if rec.id not in chans:
                chans[rec.id] = _channel_of(rec, node)
                chans[rec.id].bytes = 0
        elif isinstance(rec, Metadata):
            meta[rec.name] = dict(rec.metadata)
            if rec.name == "kth.record":
                _kth_metadata(path, profile or "", meta)
                node = meta["kth.record"].get("node", node)
        elif isinstance(rec, Header):
            profile = rec.profile
        elif isinstance(rec, DataEnd):
            data_end = True
    if "kth.record" not in meta:
        if profile is None:
            raise RecordError(f"{path}: an MCAP file cut before its header: nothing to read")
        if profile != PROFILE or cut is None:
            _kth_metadata(path, profile, meta)
        raise RecordError(f"{path}: a kth record cut before its metadata: nothing to read")
    n = sum(c.messages for c in chans.values())
    if data_end:
        note = f"stream scan ({reason}); every message is in (the data section is whole)"
        complete = True
    elif cut is not None:
        note = (f"stream scan ({reason}): the file is cut at byte {os.path.getsize(path)} (the writer did not "
                f"finish: killed?); {n} messages up to its last whole chunk (byte {last_offset}) are read, "
                f"later ones are lost")
        complete = False
    else:
        note = f"stream scan ({reason}): the file ends without its data end; {n} messages read"
        complete = False
    return FileRecord(path, node, meta["kth.record"].get("run_id"), meta, chans, "scan", complete, note)


@dataclass
class Record:
    """A run's files taken as one record."""

    root: Path
    files: list[FileRecord]
    missing: list[str] = field(default_factory=list)  # processes of processes.json without a file
    problems: list[str] = field(default_factory=list)  # files that cannot be read, other inconsistencies

    @property
    def complete(self) -> bool:
        """Every process's file is there and every message it wrote is counted."""
        return not self.missing and not self.problems and all(f.complete for f in self.files)

    @property
    def nodes(self) -> list[str]:
        return [f.node for f in self.files]

    @property
    def run_id(self) -> str | None:
        ids = {f.run_id for f in self.files}
        return ids.pop() if len(ids) == 1 else None

    def channels(self) -> Iterator[Channel]:
        for f in self.files:
            yield from f.channels.values()

    def counts(self, direction: str = TX, status: str | None = OK, node: str | None = None) -> dict[str, int]:
        """Messages by kind (``experience``, ``advice_query``, ``advice_reply``, ``obs``, ...) in ``direction``
        (``status`` None: every status). ``counts()`` is what was sent: one per broadcast, get and reply."""
        out: Counter[str] = Counter()
        for c in self.channels():
            if c.direction == direction and (status is None or c.status == status) and (node is None or c.node == node):
                out[c.kind] += c.messages
        return dict(out)

    def by_node(self) -> dict[str, dict[str, int]]:
        """``<type>_tx`` / ``<type>_rx`` per node, as the nodes' own counters (``environment_messages``) name
        them; rejected and late messages are counted under ``<type>_rx_rejected`` / ``<type>_rx_late``."""
        out: dict[str, Counter[str]] = {}
        for c in self.channels():
            name = f"{c.type}_{c.direction}" + ("" if c.status == OK else f"_{c.status}")
            out.setdefault(c.node, Counter())[name] += c.messages
        return {k: dict(sorted(v.items())) for k, v in out.items()}

    def messages(self, types: Iterable[str] | None = None, direction: str | None = None,
                 node: str | None = None, status: str | None = None) -> Iterator[Message]:
        """Every recorded message (file by file, in file order), filtered; a cut file up to the cut."""
        from mcap.records import Channel as ChannelRecord
        from mcap.records import Message as MessageRecord

        types = set(types) if types is not None else None
        for f in self.files:
            if node is not None and f.node != node:
                continue
            chans: dict[int, Channel] = {}
            for rec, _ in _iter_stream(f.path):
                if rec is None:
                    break
                if isinstance(rec, ChannelRecord):
                    chans.setdefault(rec.id, _channel_of(rec, f.node))
                elif isinstance(rec, MessageRecord):
                    ch = chans.get(rec.channel_id)
                    if ch is None:
                        continue
                    if ((types is None or ch.type in types) and (direction is None or ch.direction == direction)
                            and (status is None or ch.status == status)):
                        yield Message(f.node, ch, rec.log_time, rec.publish_time, rec.sequence, rec.data)

    def describe(self) -> list[str]:
        """One line per file and per problem."""
        lines = []
        for f in self.files:
            how = "summary" if f.source == "summary" else f.note
            lines.append(f"{f.path.name}: {f.node}, {f.messages} messages; {how}")
        lines += [f"missing: {name} (listed in processes.json, no record file)" for name in self.missing]
        lines += [f"problem: {p}" for p in self.problems]
        return lines


def record_files(path: Path) -> tuple[list[Path], Path | None]:
    """The ``*.mcap`` files of a run dir (``record/`` or the dir itself) and the run dir (for processes.json)."""
    if (path / "record").is_dir():
        return sorted((path / "record").glob("*.mcap")), path
    files = sorted(path.glob("*.mcap"))
    run_dir = path.parent if path.name == "record" else path
    return files, run_dir


def open_record(path: str | os.PathLike, scan: bool = False) -> Record:
    """A run dir or one file as a record; raises :class:`RecordError` when nothing can be read."""
    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path} does not exist")
    if path.is_file():
        return Record(path, [read_file(path, scan)])
    files, run_dir = record_files(path)
    summary = run_dir / "summary.json" if run_dir else None
    if not files:
        if summary is not None and summary.exists():
            try:
                cfg = json.loads(summary.read_text()).get("config", {})
            except (OSError, ValueError):
                cfg = {}
            if cfg.get("record") is False:
                raise RecordError(f"{path}: this run was not recorded (kth run --no-record)")
        raise RecordError(f"{path}: no *.mcap files in it or in {path / 'record'}")
    rec = Record(path, [])
    for p in files:
        try:
            rec.files.append(read_file(p, scan))
        except RecordError as exc:
            rec.problems.append(str(exc))
    if not rec.files:
        raise RecordError(f"{path}: none of its {len(files)} record files can be read:\n  " + "\n  ".join(rec.problems))
    procs = run_dir / "processes.json" if run_dir else None
    if procs is not None and procs.exists():
        try:
            expected = [p["name"] for p in json.loads(procs.read_text())]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            rec.problems.append(f"{procs} cannot be read ({type(exc).__name__}): cannot tell whether files are missing")
        else:
            have = set(rec.nodes) | {p.stem for p in files}
            rec.missing = [name for name in expected if name not in have]
    seen = Counter(rec.nodes)
    rec.problems += [f"{n} files are from node {node}" for node, n in seen.items() if n > 1]
    ids = {f.run_id for f in rec.files}
    if len(ids) > 1:
        rec.problems.append(f"the files come from different runs: {', '.join(sorted(map(str, ids)))}")
    return rec
