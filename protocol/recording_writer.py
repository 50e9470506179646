"""The writing half of :mod:`protocol.recording`: each process's MCAP file of every message it sends and receives.

The format is described in :mod:`protocol.recording` (and protocol/README.md, "Recording").
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
import zlib
from collections import deque
from pathlib import Path
from typing import Any

from protocol.versions import versions

#: Layout of a kth record (profile, channel metadata, metadata records). A reader refuses newer ones.
RECORD_VERSION = 1
PROFILE = "kth"
ENCODING = "msgpack"
MAGIC = b"\x89MCAP0\r\n"
TX, RX = "tx", "rx"
OK, REJECTED, LATE = "ok", "rejected", "late"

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
