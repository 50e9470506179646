"""The reading half of :mod:`protocol.recording`: a run's files (or one file) as one record.

The format is described in :mod:`protocol.recording`; the constants of the format are the writer's.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from protocol.constants import TRANSFER_KIND_OF
from protocol.recording_writer import MAGIC, OK, PROFILE, RECORD_VERSION, TX

#: The name of a message type in counts: the transfer kinds by their counter names, the others by their tag.
ENVIRONMENT_KINDS = ("obs", "act", "state")
CONTROL_KINDS = ("skip", "ready", "report", "progress", "stop", "error")


def kind_name(msg_type: str) -> str:
    """``experience``, ``advice_query``, ``advice_reply`` for transfer messages; the type tag otherwise."""
    return TRANSFER_KIND_OF.get(msg_type, msg_type)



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
