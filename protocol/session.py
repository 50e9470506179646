"""Zenoh sessions of a run: one config helper for every node (the facts it relies on: protocol/README.md, "Sessions").

* One process listens, the env server with ``--listen`` (``kth run`` starts it so, after a
  bind test): a ``peer`` on ``tcp/127.0.0.1:<port>`` by default. Every other node is a
  ``client`` connecting to it. Other endpoints (another host) only when the user passes them.
* Multicast and gossip scouting are off: a node talks to the endpoints it is given, nothing else.
* Everything that is counted is sent with ``CongestionControl.BLOCK`` (the default DROP lost
  messages of a burst).
* The keys a node sends on every step (observations, env state, actions,
  experience) go through publishers declared when the session opens (:class:`Outlets`); the rest
  (``ctl/...``) and advice gets are undeclared ``session.put``/``session.get``. Declared
  publishers made a bare lockstep loop of n = 3 here 1.8-2.6x faster (1,000-1,180 steps/s against
  390-640 with ``session.put``; in a real run 1.13x, median of 5 pairs). In Zenoh 1.x a client's declared publisher filters on the
  sending side, sending only once it has heard of a matching subscriber. That is safe here because
  every node declares its subscribers and publishers before its first ``ready``, the env server
  (the router) starts the run only after every ``ready``, and a router forwards declarations and
  data on each link in order: no node sends a per-step message before it has heard of every
  subscriber of the run.
* Always ``with zenoh.open(cfg) as s:``: a process with callback subscribers that exits without
  closing its session hangs. Start processes with ``spawn`` or ``subprocess``, never ``fork``.
* An optional user Zenoh config file (JSON5, e.g. TLS certificates or user/password
  authentication, ``docs/security.md``) is the base; the node's mode, endpoints and scouting are
  then set from the command line. A file that sets any of those itself is refused
  (:data:`OWNED_KEYS`), so that nothing in it is silently overridden.
"""

from __future__ import annotations

import errno
import json
import os
import queue
import re
import socket
import time
from pathlib import Path
from typing import Iterable, NamedTuple

import zenoh

CONGESTION = zenoh.CongestionControl.BLOCK
DEFAULT_HOST = "127.0.0.1"
MODES = ("peer", "client")
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):([0-9]{1,5})$")
_logging_ready = False
#: Config keys the node sets from its command line; a user config file must leave them alone.
OWNED_KEYS = ("mode", "listen/endpoints", "connect/endpoints", "scouting/multicast/enabled", "scouting/gossip/enabled")


class SessionError(RuntimeError):
    """A session that cannot be opened as configured (bad endpoint, port in use, a bad Zenoh config file)."""


class Unreachable(SessionError):
    """Nothing listened at a node's ``--connect`` endpoints within its connect timeout (a wait that timed out,
    not a bad configuration: the nodes exit 3)."""


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` if it reads ``<proto>/<host>:<port>`` with proto tcp, udp, tls, quic or ws."""
    m = _ENDPOINT.match(endpoint) if isinstance(endpoint, str) else None
    if not m:
        raise SessionError(f"bad endpoint {endpoint!r}: expected <proto>/<host>:<port>, e.g. tcp/127.0.0.1:7447")
    port = int(m.group(3))
    if not 0 < port < 65536:
        raise SessionError(f"bad endpoint {endpoint!r}: port {port} is outside 1..65535")
    return endpoint


def check_can_listen(endpoint: str) -> None:
    """Raise :class:`SessionError` when nothing could listen on ``endpoint`` now (its port is taken, say).

    A bind test with the endpoint's transport (TCP for tcp, tls and ws; UDP for udp and quic), so that a
    launcher can fail before it starts the process that will listen there.
    """
    proto, rest = check_endpoint(endpoint).split("/", 1)
    host, port = rest.rsplit(":", 1)
    host = host.strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    kind = socket.SOCK_DGRAM if proto in ("udp", "quic") else socket.SOCK_STREAM
    try:
        with socket.socket(family, kind) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a listener would: TIME_WAIT is no conflict
            s.bind((host, int(port)))
    except OSError as exc:
        what = "address already in use" if exc.errno == errno.EADDRINUSE else exc.strerror or str(exc)
        raise SessionError(f"cannot listen on {endpoint}: {what}") from None


def free_port(host: str = DEFAULT_HOST) -> int:
    """A TCP port on ``host`` that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def default_listen() -> str:
    """``tcp/127.0.0.1:<a free port>``."""
    return f"tcp/{DEFAULT_HOST}:{free_port()}"


def load_config_file(path: str | Path) -> zenoh.Config:
    """A user Zenoh config file (``.json5``, ``.json``, ``.yaml``), checked by Zenoh and against :data:`OWNED_KEYS`."""
    path = Path(path)
    if not path.is_file():
        raise SessionError(f"Zenoh config file {path}: no such file")
    try:
        cfg = zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        text = " ".join(str(exc).split(" at /", 1)[0].split())
        raise SessionError(f"Zenoh config file {path} is not valid: {text}") from None
    default = zenoh.Config()
    for key in OWNED_KEYS:
        if cfg.get_json(key) != default.get_json(key):
            raise SessionError(f"Zenoh config file {path} sets {key!r}: a node's mode, endpoints and scouting come "
                               "from --mode, --listen and --connect, not from the file")
    return cfg


class Outlets:
    """Where a node sends: a declared publisher for each of its per-step keys, ``session.put`` for any other key.

    Declare it right after the session opens, before the node's subscribers and its first ``ready``
    (see the module notes on sending-side filtering).
    """

    def __init__(self, session: zenoh.Session, per_step_keys: Iterable[str]) -> None:
        self._session = session
        self._publishers = {k: session.declare_publisher(k, congestion_control=CONGESTION) for k in per_step_keys}

    def listened(self, key: str) -> bool:
        """Whether a subscriber matches the declared publisher of ``key`` now (Zenoh's matching status)."""
        return self._publishers[key].matching_status.matching

    def put(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on ``key`` with ``CongestionControl.BLOCK``."""
        publisher = self._publishers.get(key)
        if publisher is None:
            self._session.put(key, payload, congestion_control=CONGESTION)
        else:
            publisher.put(payload)


def make_config(mode: str, listen: Iterable[str] = (), connect: Iterable[str] = (),
                config_file: str | Path | None = None) -> zenoh.Config:
    """A Zenoh config: ``mode`` peer or client, these endpoints, multicast and gossip scouting off.

    ``config_file``: a user Zenoh config (:func:`load_config_file`) to start from, e.g. for TLS or
    user/password authentication; the settings above are added to it.
    """
    if mode not in MODES:
        raise SessionError(f"mode must be one of {MODES}, got {mode!r}")
    listen, connect = [check_endpoint(e) for e in listen], [check_endpoint(e) for e in connect]
    if mode == "client" and not connect:
        raise SessionError("a client needs at least one --connect endpoint")
    if mode == "client" and listen:
        raise SessionError("a client does not listen; use --mode peer with --listen")
    ours = {"mode": mode, "listen/endpoints": listen, "connect/endpoints": connect,
            "scouting/multicast/enabled": False, "scouting/gossip/enabled": False}
    cfg = load_config_file(config_file) if config_file is not None else zenoh.Config()
    for key, value in ours.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def init_logging() -> None:
    """Zenoh's own log at ``error`` unless ``RUST_LOG`` says otherwise (timeouts are counted, not logged twice)."""
    global _logging_ready
    if not _logging_ready:
        zenoh.init_log_from_env_or("error")
        _logging_ready = True


def open_session(mode: str, listen: Iterable[str] = (), connect: Iterable[str] = (),
                 config_file: str | Path | None = None) -> zenoh.Session:
    """Open a session (use it as a context manager); a clear :class:`SessionError` if it cannot open."""
    init_logging()
    listen, connect = list(listen), list(connect)
    cfg = make_config(mode, listen, connect, config_file)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        text = str(exc).split(" at /", 1)[0]
        where = ", ".join([f"listen {e}" for e in listen] + [f"connect {e}" for e in connect])
        if "Address already in use" in text:
            text = "address already in use"
        elif "Unable to connect" in text and config_file is not None:
            text += f"(nothing listens there, or it refused the TLS or user/password settings of {config_file})"
        raise SessionError(f"cannot open a Zenoh {mode} session ({where}): {text}") from None


def node_session(listen: Iterable[str] = (), connect: Iterable[str] = (), mode: str | None = None,
                 connect_timeout: float = 30.0, config_file: str | Path | None = None) -> zenoh.Session:
    """A node's session: ``peer`` when it listens, ``client`` when it only connects (``mode`` overrides).

    A node that only connects retries for ``connect_timeout`` seconds while nothing listens yet, so
    that the processes of a run can start in any order (on several hosts). ``config_file``: see
    :func:`make_config`.
    """
    listen, connect = list(listen), list(connect)
    if not listen and not connect:
        raise SessionError("give --listen ENDPOINT (this node is the run's router) or --connect ENDPOINT")
    mode = mode or ("peer" if listen else "client")
    deadline = time.monotonic() + connect_timeout
    while True:
        try:
            return open_session(mode, listen, connect, config_file)
        except SessionError as exc:
            if listen or "Unable to connect" not in str(exc):
                raise
            if time.monotonic() > deadline:
                raise Unreachable(f"{exc} (retried for {connect_timeout:g} s)") from None
            time.sleep(0.25)


#: Run Python callbacks on Zenoh's receiving thread (False) or hand them to a Python thread (True, Zenoh's default).
CALLBACK_INDIRECT = os.environ.get("KTH_ZENOH_INDIRECT", "1") != "0"


def callback(fn, drop=None) -> zenoh.handlers.Callback:
    """A Zenoh callback handler for ``fn`` (and ``drop``, called when the subscriber, queryable or get ends)."""
    return zenoh.handlers.Callback(fn, drop, indirect=CALLBACK_INDIRECT)


class Sample(NamedTuple):
    """A publication a subscriber received (``tag``: what the subscription is for, e.g. ``obs``)."""

    tag: str
    key: str
    payload: bytes


class QueryItem(NamedTuple):
    """A query a queryable received; the main thread replies to it (or not) and drops it."""

    tag: str
    key: str
    payload: bytes
    query: zenoh.Query
    arrived: float  # time.perf_counter() when the callback saw it


class TokenChange(NamedTuple):
    """A liveliness token on a followed key appeared (``alive``) or went away."""

    tag: str
    key: str
    alive: bool


class Inbox:
    """One FIFO of everything a node's callbacks receive, drained by its main thread.

    Callbacks run on Zenoh's threads and only enqueue an item (:class:`Sample`, :class:`QueryItem`,
    :class:`TokenChange`, or a node's own kinds); all decoding, counting and answering happens in the
    main thread, which is where the node waits anyway.
    """

    def __init__(self) -> None:
        self.q: queue.SimpleQueue = queue.SimpleQueue()

    def subscribe(self, session: zenoh.Session, key: str, tag: str, remote_only: bool = False):
        """Subscribe ``key``; every sample becomes a :class:`Sample`.

        ``remote_only``: ignore this session's own publications on ``key``.
        """
        put = self.q.put

        def on_sample(sample: zenoh.Sample) -> None:
            put(Sample(tag, str(sample.key_expr), sample.payload.to_bytes()))

        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        return session.declare_subscriber(key, callback(on_sample), allowed_origin=origin)

    def queryable(self, session: zenoh.Session, key: str, tag: str):
        """Declare a queryable on ``key``; every query becomes a :class:`QueryItem`.

        The main thread must reply to (or not) and then ``drop()`` every query, or the asker
        waits for its timeout.
        """
        put = self.q.put

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload
            put(QueryItem(tag, str(query.key_expr), payload.to_bytes() if payload is not None else b"", query,
                          time.perf_counter()))

        return session.declare_queryable(key, callback(on_query))

    def liveliness(self, session: zenoh.Session, key: str, tag: str):
        """Follow liveliness tokens on ``key`` (history included): a :class:`TokenChange` each."""
        put = self.q.put

        def on_token(sample: zenoh.Sample) -> None:
            put(TokenChange(tag, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        return session.liveliness().declare_subscriber(key, on_token, history=True)

    def put(self, item) -> None:
        self.q.put(item)

    def get(self, timeout: float):
        """The next item, or None after ``timeout`` seconds."""
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return None
