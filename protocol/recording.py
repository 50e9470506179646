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

The writer is :mod:`protocol.recording_writer`, the reader :mod:`protocol.recording_reader`; this module
names both, so that ``from protocol.recording import ...`` is all a caller needs.

Reading: :func:`open_record` takes a run directory (its ``record/*.mcap``, or the ``*.mcap`` in the
directory itself) or one file. Counts come from each file's summary statistics; a file without a
summary (its writer was killed) is scanned with :class:`mcap.stream_reader.StreamReader` up to the
cut, and the record says so. Files that cannot be read at all (not MCAP, not a kth record, a newer
record or wire version) raise :class:`RecordError` for a single file and are listed in
``problems`` for a directory; the processes of ``processes.json`` without a file are ``missing``.
"""

from protocol.constants import TRANSFER_KINDS
from protocol.recording_reader import (CONTROL_KINDS, ENVIRONMENT_KINDS, Channel, FileRecord,
                                       Message, Record, RecordError, kind_name, open_record, read_file, record_files)
from protocol.recording_writer import (CLOSE_TIMEOUT_S, ENCODING, LATE, MAGIC, OK, PROFILE, RECORD_VERSION, REJECTED, RX,
                                       TX, ChunkWriter, NullRecorder, Recorder, field_of, open_recorder)

__all__ = ["CONTROL_KINDS", "ENVIRONMENT_KINDS", "TRANSFER_KINDS", "Channel", "FileRecord", "Message",
           "Record", "RecordError", "kind_name", "open_record", "read_file", "record_files", "CLOSE_TIMEOUT_S",
           "ENCODING", "LATE", "MAGIC", "OK", "PROFILE", "RECORD_VERSION", "REJECTED", "RX", "TX", "ChunkWriter",
           "NullRecorder", "Recorder", "field_of", "open_recorder"]
