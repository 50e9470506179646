"""Typed messages of a run and their msgpack codec (wire contract: ``protocol/README.md``).

Every message is a msgpack map ``{"v": SCHEMA_VERSION, "t": <type>, <field>: <value>, ...}``
with exactly the fields of its type. Decoding is strict: a payload that is not msgpack, has
another schema version, an unknown type, a missing or extra field, a value of the wrong
type, shape or range, a non-finite float or an unknown agent id raises
:class:`MessageError`; the caller drops the message and counts it. Never pickle.

Value encodings:

* integers are msgpack integers (never booleans), booleans are msgpack booleans;
* ``f32`` scalars are msgpack floats whose value is exactly a float32 (so a float32 survives
  bit for bit), ``f64`` scalars are msgpack floats; both must be finite;
* float32 vectors are msgpack ``bin``: the little-endian IEEE-754 bytes, ``4 * len`` of them;
* boolean vectors are msgpack arrays of booleans, small integer vectors arrays of integers;
* per-episode counters are ``bin`` of little-endian int64.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import msgpack
import numpy as np

from protocol.constants import N_ACTIONS, N_OUTCOMES, TRANSFER_KINDS

#: 2: an agent's count of experiences per step rides in its ``act`` and is relayed by the env server in
#: every ``obs`` of the next step (``shared``), instead of a ``step`` announcement from every agent to
#: every other (version 1). The greedy evaluation's ``eval_obs`` and ``eval_act`` are two more types of
#: version 2, on keys of their own: the other types are unchanged, so a node that never evaluates
#: never sees them. 3: a rule that decides to share once the transition is complete (SUPER) announces its
#: decision after the observation instead: every agent that acted in step t - 1 sends its ``exp`` or a ``skip``
#: for it (``obs`` says who acted: ``acted``), and its ``act`` announces nothing (``shared`` 0).
SCHEMA_VERSION = 3
_MAX_SHARED = 1024
N_BEARINGS = 8
ADVICE_KINDS = ("kt", "adhoc-td", "adhoc-visit")
#: The message types an agent sends and receives: the only ones its report may count.
AGENT_SENDS = ("ready", "act", "exp", "skip", "query", "reply", "report", "eval_act")
AGENT_RECEIVES = ("obs", "exp", "skip", "query", "reply", "stop", "error", "eval_obs")
#: ``env_messages`` keys of a report: ``<type>_tx`` of what an agent sends, ``<type>_rx`` of what it receives.
REPORT_MESSAGE_KEYS = frozenset([f"{t}_tx" for t in AGENT_SENDS] + [f"{t}_rx" for t in AGENT_RECEIVES])
#: ``timings`` keys of a report: ``<latency>_<statistic>``, in ms.
REPORT_TIMING_KEYS = frozenset(f"{lat}_{stat}" for lat in ("get_rtt_ms", "answer_ms") for stat in ("p50", "p90", "max"))
#: The messages of an agent to the env server, each answered with an :class:`Error` when the env server rejects it.
ANSWERED = ("ready", "report", "act", "eval_act")
_MAX_REASON = 512  # characters of a rejection reason that an Error carries
_MAX_INT = 2**63 - 1
_MAX_STEP = 2**31 - 1
_MAX_STR = 4096


class MessageError(ValueError):
    """A payload that is not a valid message of the expected kind."""


@dataclass(frozen=True)
class Context:
    """What a decoder must know to check shapes and ids: the run's field."""

    n_agents: int
    obs_dim: int
    n_mines: int
    size: int

    @staticmethod
    def of(cfg) -> "Context":
        """From an :class:`env_server.mnt_core.MNTConfig`."""
        return Context(cfg.n_agents, cfg.obs_dim, cfg.n_mines, cfg.size)


# ------------------------------------------------------------------------ field checks
def _int(v: Any, name: str, lo: int = 0, hi: int = _MAX_INT) -> int:
    if type(v) is not int:
        raise MessageError(f"{name} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise MessageError(f"{name} = {v} is outside {lo}..{hi}")
    return v


def _bool(v: Any, name: str) -> bool:
    if type(v) is not bool:
        raise MessageError(f"{name} must be a boolean, got {type(v).__name__}")
    return v


def _f64(v: Any, name: str) -> float:
    if type(v) is not float:
        raise MessageError(f"{name} must be a float, got {type(v).__name__}")
    if not math.isfinite(v):
        raise MessageError(f"{name} must be finite, got {v}")
    return v


def _f32(v: Any, name: str) -> np.float32:
    x = _f64(v, name)
    f = np.float32(x)
    if float(f) != x:  # (comparing f with x directly would round x to float32 first)
        raise MessageError(f"{name} = {x!r} is not a float32 value")
    return f


def _str(v: Any, name: str, choices: tuple[str, ...] | None = None) -> str:
    if type(v) is not str:
        raise MessageError(f"{name} must be a string, got {type(v).__name__}")
    if len(v) > _MAX_STR:
        raise MessageError(f"{name} is longer than {_MAX_STR} characters")
    if choices is not None and v not in choices:
        raise MessageError(f"{name} = {v!r} is not one of {', '.join(choices)}")
    return v


_F32 = np.dtype("<f4")
_BOOL_TYPES = {bool}
_NO_ACTION = [False] * N_ACTIONS  # the mask of an agent that is done
_INT_TYPES = {int}


def _f32vec(v: Any, name: str, n: int) -> np.ndarray:
    if type(v) is not bytes:
        raise MessageError(f"{name} must be bin (little-endian float32), got {type(v).__name__}")
    if len(v) != 4 * n:
        raise MessageError(f"{name} must hold {n} float32 ({4 * n} bytes), got {len(v)} bytes")
    a = np.frombuffer(v, dtype=_F32)
    if not np.isfinite(a).all():  # inf or NaN (quiet or signalling)
        raise MessageError(f"{name} holds a non-finite value")
    return a.astype(np.float32)


def _boolvec(v: Any, name: str, n: int) -> np.ndarray:
    if type(v) is not list or len(v) != n or not set(map(type, v)) <= _BOOL_TYPES:
        raise MessageError(f"{name} must be an array of {n} booleans")
    return np.array(v, dtype=bool)


def _intvec(v: Any, name: str, n: int, lo: int, hi: int) -> np.ndarray:
    if type(v) is not list or len(v) != n:
        raise MessageError(f"{name} must be an array of {n} integers")
    if not (set(map(type, v)) <= _INT_TYPES and (not v or lo <= min(v) and max(v) <= hi)):
        for x in v:  # the first bad element, named
            _int(x, name + "[]", lo, hi)
    return np.array(v, dtype=np.int64)


def _cells(v: Any, name: str, n: int, size: int) -> np.ndarray:
    if type(v) is not list or len(v) != n:
        raise MessageError(f"{name} must be an array of {n} [x, y] cells")
    return np.array([_intvec(c, name + "[]", 2, 0, size - 1) for c in v], dtype=np.int64).reshape(n, 2)


def _keyed_map(v: Any, name: str, keys: frozenset[str] | tuple[str, ...], value, what: str) -> dict:
    """A map whose keys are among ``keys`` and whose values pass ``value(x, name)``."""
    if type(v) is not dict or len(v) > len(keys):
        raise MessageError(f"{name} must be a map of string -> {what}, keys among {', '.join(sorted(keys))}")
    out = {}
    for k, x in v.items():
        if type(k) is not str or k not in keys:
            shown = repr(k)[:40]
            raise MessageError(f"{name} key {shown} is not one of {', '.join(sorted(keys))}")
        out[k] = value(x, f"{name}[{k}]")
    return out


def _nonneg_f64(v: Any, name: str) -> float:
    x = _f64(v, name)
    if x < 0:
        raise MessageError(f"{name} = {x} is negative")
    return x


def _f32bytes(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


def _bools(a) -> list[bool]:
    return np.asarray(a, dtype=bool).reshape(-1).tolist()


def _ints(a) -> list[int]:
    return np.asarray(a, dtype=np.int64).reshape(-1).tolist()


def _pairs(a) -> list[list[int]]:
    return np.asarray(a, dtype=np.int64).reshape(-1, 2).tolist()


# ----------------------------------------------------------------------------- messages
class Message:
    """Base of every message: ``TYPE`` is the wire tag; fields are the dataclass fields."""

    TYPE: ClassVar[str] = ""

    def wire(self) -> dict[str, Any]:
        """The fields as msgpack-ready values."""
        raise NotImplementedError

    @classmethod
    def parse(cls, d: dict[str, Any], ctx: Context) -> "Message":
        """Build from a wire map whose field set was already checked."""
        raise NotImplementedError


def _agent(v: Any, name: str, ctx: Context) -> int:
    if type(v) is not int:
        raise MessageError(f"{name} must be an integer, got {type(v).__name__}")
    if not 0 <= v < ctx.n_agents:
        raise MessageError(f"{name} = {v} is not an agent of this run (0..{ctx.n_agents - 1})")
    return v


@dataclass(eq=False)
class Observation(Message):
    """Env server -> agent, once per step (also to agents that are done, so they learn the step exists).

    ``step`` t is the step about to be played. ``reward``, ``outcome`` and ``feasible`` describe the
    agent's previous move (step t - 1): its reward, its status after it, and the geometric action mask
    of ``obs`` (the next mask of that transition); at t = 0 they are 0, 0 (active) and the mask of ``obs``.
    ``mask`` = ``feasible`` and ``active``. ``final``: the field is done, no action is expected.
    ``shared[j]``: the experiences agent j broadcast for step t - 1, as its action said (0 for an agent
    that did not act; all 0 at t = 0). It is every agent's announcement of docs/spec.md section 4, relayed.
    ``acted[j]``: agent j acted in step t - 1 (all False at t = 0); with a sharing rule that decides after the
    transition, each of them announces its decision itself (an ``exp`` or a :class:`Skip`).
    """

    TYPE: ClassVar[str] = "obs"
    episode: int
    step: int
    agent: int
    obs: np.ndarray  # (D,) float32
    mask: np.ndarray  # (5,) bool: actions the agent may take now
    feasible: np.ndarray  # (5,) bool: geometric mask of obs
    active: bool
    final: bool
    reward: float  # float32 value
    outcome: int
    shared: np.ndarray  # (n,) int64
    acted: np.ndarray  # (n,) bool

    def wire(self):
        return {"episode": int(self.episode), "step": int(self.step), "agent": int(self.agent),
                "obs": _f32bytes(self.obs), "mask": _bools(self.mask), "feasible": _bools(self.feasible),
                "active": bool(self.active), "final": bool(self.final), "reward": float(np.float32(self.reward)),
                "outcome": int(self.outcome), "shared": _ints(self.shared), "acted": _bools(self.acted)}

    @classmethod
    def parse(cls, d, ctx):
        m = cls(_int(d["episode"], "episode", 0, _MAX_STEP), _int(d["step"], "step", 0, _MAX_STEP),
                _agent(d["agent"], "agent", ctx), _f32vec(d["obs"], "obs", ctx.obs_dim),
                _boolvec(d["mask"], "mask", N_ACTIONS), _boolvec(d["feasible"], "feasible", N_ACTIONS),
                _bool(d["active"], "active"), _bool(d["final"], "final"), _f32(d["reward"], "reward"),
                _int(d["outcome"], "outcome", 0, N_OUTCOMES - 1),
                _intvec(d["shared"], "shared", ctx.n_agents, 0, _MAX_SHARED),
                _boolvec(d["acted"], "acted", ctx.n_agents))
        if d["mask"] != (d["feasible"] if m.active else _NO_ACTION):
            raise MessageError("mask must equal feasible AND active")
        if m.step == 0 and (any(d["shared"]) or any(d["acted"])):
            raise MessageError("no agent acted or shared before step 0")
        if (m.shared[~m.acted] > 0).any():
            raise MessageError("an agent that did not act shares nothing")
        if m.active and m.outcome != 0:
            raise MessageError("an active agent has outcome 0 (active)")
        if m.final and m.active:
            raise MessageError("a final observation has no active agent")
        return m


@dataclass(eq=False)
class Action(Message):
    """Agent -> env server: its action in step ``step`` (only agents that are active send one).

    ``shared``: how many experiences of this step the agent broadcasts (0 in a phase that does not
    share, and in one whose rule decides after the transition: :class:`Skip`); the env server relays it
    to every agent in the next observation.
    """

    TYPE: ClassVar[str] = "act"
    episode: int
    step: int
    agent: int
    action: int
    shared: int = 0

    def wire(self):
        return {"episode": int(self.episode), "step": int(self.step), "agent": int(self.agent),
                "action": int(self.action), "shared": int(self.shared)}

    @classmethod
    def parse(cls, d, ctx):
        return cls(_int(d["episode"], "episode", 0, _MAX_STEP), _int(d["step"], "step", 0, _MAX_STEP),
                   _agent(d["agent"], "agent", ctx), _int(d["action"], "action", 0, N_ACTIONS - 1),
                   _int(d["shared"], "shared", 0, _MAX_SHARED))


@dataclass(eq=False)
class EvalObservation(Message):
    """Env server -> agent, in every step of a greedy evaluation episode in which the agent is active.

    ``after``: the training episodes played before this evaluation (the agent answers with its learner as
    it stood after training episode ``after - 1``); ``episode``: the evaluation episode, 0 .. M - 1;
    ``step``: the step about to be played. The agent answers with an :class:`EvalAction`: its greedy
    action (epsilon 0) over ``mask``; it learns nothing and sends no transfer message. An agent that is
    done gets no message (it has nothing to learn from the episode), so every one sent is answered.
    """

    TYPE: ClassVar[str] = "eval_obs"
    after: int
    episode: int
    step: int
    agent: int
    obs: np.ndarray  # (D,) float32
    mask: np.ndarray  # (5,) bool: the feasible actions of obs

    def wire(self):
        return {"after": int(self.after), "episode": int(self.episode), "step": int(self.step),
                "agent": int(self.agent), "obs": _f32bytes(self.obs), "mask": _bools(self.mask)}

    @classmethod
    def parse(cls, d, ctx):
        return cls(_int(d["after"], "after", 1, _MAX_STEP), _int(d["episode"], "episode", 0, _MAX_STEP),
                   _int(d["step"], "step", 0, _MAX_STEP), _agent(d["agent"], "agent", ctx),
                   _f32vec(d["obs"], "obs", ctx.obs_dim), _boolvec(d["mask"], "mask", N_ACTIONS))


@dataclass(eq=False)
class EvalAction(Message):
    """Agent -> env server: its greedy action in step ``step`` of evaluation episode ``episode`` after ``after``."""

    TYPE: ClassVar[str] = "eval_act"
    after: int
    episode: int
    step: int
    agent: int
    action: int

    def wire(self):
        return {"after": int(self.after), "episode": int(self.episode), "step": int(self.step),
                "agent": int(self.agent), "action": int(self.action)}

    @classmethod
    def parse(cls, d, ctx):
        return cls(_int(d["after"], "after", 1, _MAX_STEP), _int(d["episode"], "episode", 0, _MAX_STEP),
                   _int(d["step"], "step", 0, _MAX_STEP), _agent(d["agent"], "agent", ctx),
                   _int(d["action"], "action", 0, N_ACTIONS - 1))


@dataclass(eq=False)
class EnvState(Message):
    """Env server -> viewers: the field at the start of step ``step`` (after the previous moves)."""

    TYPE: ClassVar[str] = "state"
    episode: int
    step: int
    positions: np.ndarray  # (n, 2) int (x, y)
    bearings: np.ndarray  # (n,) int 0..7
    status: np.ndarray  # (n,) int Outcome
    rewards: np.ndarray  # (n,) float32 of the previous move
    target: np.ndarray  # (2,) int
    mines: np.ndarray  # (m, 2) int
    final: bool

    def wire(self):
        return {"episode": int(self.episode), "step": int(self.step),
                "positions": _pairs(self.positions),
                "bearings": _ints(self.bearings), "status": _ints(self.status),
                "rewards": _f32bytes(self.rewards), "target": _ints(self.target),
                "mines": _pairs(self.mines), "final": bool(self.final)}

    @classmethod
    def parse(cls, d, ctx):
        n = ctx.n_agents
        return cls(_int(d["episode"], "episode", 0, _MAX_STEP), _int(d["step"], "step", 0, _MAX_STEP),
                   _cells(d["positions"], "positions", n, ctx.size),
                   _intvec(d["bearings"], "bearings", n, 0, N_BEARINGS - 1),
                   _intvec(d["status"], "status", n, 0, N_OUTCOMES - 1), _f32vec(d["rewards"], "rewards", n),
                   _intvec(d["target"], "target", 2, 0, ctx.size - 1), _cells(d["mines"], "mines", ctx.n_mines, ctx.size),
                   _bool(d["final"], "final"))


@dataclass(eq=False)
class Experience(Message):
    """Agent -> other agents: the sender's transition of step ``step`` and the Q it attaches (Eq. 12)."""

    TYPE: ClassVar[str] = "exp"
    episode: int
    step: int
    sender: int
    obs: np.ndarray
    action: int
    reward: float
    next_obs: np.ndarray
    next_mask: np.ndarray
    terminal: bool
    q: float  # float64

    def wire(self):
        return {"episode": int(self.episode), "step": int(self.step), "sender": int(self.sender),
                "obs": _f32bytes(self.obs), "action": int(self.action), "reward": float(np.float32(self.reward)),
                "next_obs": _f32bytes(self.next_obs), "next_mask": _bools(self.next_mask),
                "terminal": bool(self.terminal), "q": float(self.q)}

    @classmethod
    def parse(cls, d, ctx):
        return cls(_int(d["episode"], "episode", 0, _MAX_STEP), _int(d["step"], "step", 0, _MAX_STEP),
                   _agent(d["sender"], "sender", ctx), _f32vec(d["obs"], "obs", ctx.obs_dim),
                   _int(d["action"], "action", 0, N_ACTIONS - 1), _f32(d["reward"], "reward"),
                   _f32vec(d["next_obs"], "next_obs", ctx.obs_dim), _boolvec(d["next_mask"], "next_mask", N_ACTIONS),
                   _bool(d["terminal"], "terminal"), _f64(d["q"], "q"))


@dataclass(eq=False)
class Skip(Message):
    """Agent -> other agents, in a phase whose sharing rule decides after the transition: the sender, which acted
    in step ``step``, broadcasts no experience for it (else it sends its :class:`Experience`)."""

    TYPE: ClassVar[str] = "skip"
    episode: int
    step: int
    sender: int

    def wire(self):
        return {"episode": int(self.episode), "step": int(self.step), "sender": int(self.sender)}

    @classmethod
    def parse(cls, d, ctx):
        return cls(_int(d["episode"], "episode", 0, _MAX_STEP), _int(d["step"], "step", 0, _MAX_STEP),
                   _agent(d["sender"], "sender", ctx))


@dataclass(eq=False)
class AdviceQuery(Message):
    """Advisee -> every other agent's queryable: ``(o_i, mask_i, l_i, h_i)`` of step ``step``."""

    TYPE: ClassVar[str] = "query"
    episode: int
    step: int
    advisee: int
    kind: str
    obs: np.ndarray
    mask: np.ndarray
    successes: int
    significance: float

    def wire(self):
        return {"episode": int(self.episode), "step": int(self.step), "advisee": int(self.advisee),
                "kind": self.kind, "obs": _f32bytes(self.obs), "mask": _bools(self.mask),
                "successes": int(self.successes), "significance": float(self.significance)}

    @classmethod
    def parse(cls, d, ctx):
        return cls(_int(d["episode"], "episode", 0, _MAX_STEP), _int(d["step"], "step", 0, _MAX_STEP),
                   _agent(d["advisee"], "advisee", ctx), _str(d["kind"], "kind", ADVICE_KINDS),
                   _f32vec(d["obs"], "obs", ctx.obs_dim), _boolvec(d["mask"], "mask", N_ACTIONS),
                   _int(d["successes"], "successes"), _f64(d["significance"], "significance"))


@dataclass(eq=False)
class AdviceReply(Message):
    """Advisor -> advisee, on the advisor's own key: its advice ``(a_ij, l_j, h_j)`` (0, 0.0 for AdHoc)."""

    TYPE: ClassVar[str] = "reply"
    episode: int
    step: int
    advisor: int
    advisee: int
    action: int
    successes: int
    significance: float

    def wire(self):
        return {"episode": int(self.episode), "step": int(self.step), "advisor": int(self.advisor),
                "advisee": int(self.advisee), "action": int(self.action), "successes": int(self.successes),
                "significance": float(self.significance)}

    @classmethod
    def parse(cls, d, ctx):
        m = cls(_int(d["episode"], "episode", 0, _MAX_STEP), _int(d["step"], "step", 0, _MAX_STEP),
                _agent(d["advisor"], "advisor", ctx), _agent(d["advisee"], "advisee", ctx),
                _int(d["action"], "action", 0, N_ACTIONS - 1), _int(d["successes"], "successes"),
                _f64(d["significance"], "significance"))
        if m.advisor == m.advisee:
            raise MessageError("an agent does not advise itself")
        return m


@dataclass(eq=False)
class Ready(Message):
    """Agent -> env server: its subscriptions and queryable are declared; its configuration to check."""

    TYPE: ClassVar[str] = "ready"
    agent: int
    scenario: str
    method: str
    switch_episode: int | None
    episodes: int
    seed: int
    pid: int
    host: str
    start_episode: int = 0  # > 0 when the node resumed from the checkpoint taken after episode start_episode - 1
    stop_episode: int | None = None  # the node stops before this episode (None: ``episodes``); optional on the wire

    def wire(self):
        d = {"agent": int(self.agent), "scenario": self.scenario, "method": self.method,
             "switch_episode": None if self.switch_episode is None else int(self.switch_episode),
             "episodes": int(self.episodes), "seed": int(self.seed), "pid": int(self.pid), "host": self.host,
             "start_episode": int(self.start_episode)}
        if self.stop_episode is not None:
            d["stop_episode"] = int(self.stop_episode)
        return d

    @classmethod
    def parse(cls, d, ctx):
        sw = d["switch_episode"]
        return cls(_agent(d["agent"], "agent", ctx), _str(d["scenario"], "scenario"), _str(d["method"], "method"),
                   None if sw is None else _int(sw, "switch_episode", 0, _MAX_STEP),
                   _int(d["episodes"], "episodes", 1, _MAX_STEP), _int(d["seed"], "seed", -(2**63), _MAX_INT),
                   _int(d["pid"], "pid"), _str(d["host"], "host"),
                   _int(d["start_episode"], "start_episode", 0, _MAX_STEP),
                   None if d.get("stop_episode") is None else _int(d["stop_episode"], "stop_episode", 1, _MAX_STEP))


@dataclass(eq=False)
class Progress(Message):
    """Env server -> launcher: episode ``episode`` finished after ``steps`` steps with these outcomes."""

    TYPE: ClassVar[str] = "progress"
    episode: int
    steps: int
    outcomes: np.ndarray  # (n,) int Outcome
    env_steps: int  # steps of all episodes so far
    elapsed_s: float

    def wire(self):
        return {"episode": int(self.episode), "steps": int(self.steps), "outcomes": _ints(self.outcomes),
                "env_steps": int(self.env_steps), "elapsed_s": float(self.elapsed_s)}

    @classmethod
    def parse(cls, d, ctx):
        return cls(_int(d["episode"], "episode", 0, _MAX_STEP), _int(d["steps"], "steps", 0, _MAX_STEP),
                   _intvec(d["outcomes"], "outcomes", ctx.n_agents, 0, N_OUTCOMES - 1),
                   _int(d["env_steps"], "env_steps"), _f64(d["elapsed_s"], "elapsed_s"))


@dataclass(eq=False)
class Report(Message):
    """Agent -> env server, after its last step: what it sent, received, rejected, and its footprint."""

    TYPE: ClassVar[str] = "report"
    agent: int
    episodes: int
    sent: np.ndarray  # (3,) int64 transfer messages sent, TRANSFER_KINDS order
    sent_per_episode: np.ndarray  # (episodes, 3) int64
    received: np.ndarray  # (3,) int64 transfer messages received (and accepted)
    rejected: dict[str, int]  # messages dropped by the decoder or as out of place, by message type
    advice_timeouts: int
    late_replies: int
    env_messages: dict[str, int]  # environment and control messages sent and received, by type
    peak_rss_kib: int
    wall_s: float
    agent_steps: int
    learner_s: float  # CPU time of the node's main thread inside the learner's calls (its own compute)
    cpu_s: float  # user + system CPU time of the process from its first observation to the report
    timings: dict[str, float]  # latency percentiles in ms (advice get round trip, query arrival to answer)
    # --switch-episode auto: ``switch_episode`` is on the wire (nil: it never switched); not a field of its own
    auto_switch: bool = field(default=False, metadata={"wire": False})
    switch_episode: int | None = None  # with ``auto_switch``: the agent's first episode of the Boosting phase

    def wire(self):
        d = {"agent": int(self.agent), "episodes": int(self.episodes), "sent": _ints(self.sent),
                "sent_per_episode": np.ascontiguousarray(self.sent_per_episode, dtype="<i8").tobytes(),
                "received": _ints(self.received), "rejected": {str(k): int(v) for k, v in self.rejected.items()},
                "advice_timeouts": int(self.advice_timeouts), "late_replies": int(self.late_replies),
                "env_messages": {str(k): int(v) for k, v in self.env_messages.items()},
                "peak_rss_kib": int(self.peak_rss_kib), "wall_s": float(self.wall_s),
                "agent_steps": int(self.agent_steps), "learner_s": float(self.learner_s),
                "cpu_s": float(self.cpu_s), "timings": {str(k): float(v) for k, v in self.timings.items()}}
        if self.auto_switch:
            d["switch_episode"] = None if self.switch_episode is None else int(self.switch_episode)
        return d

    @classmethod
    def parse(cls, d, ctx):
        episodes = _int(d["episodes"], "episodes", 0, _MAX_STEP)
        per = d["sent_per_episode"]
        k = len(TRANSFER_KINDS)
        if type(per) is not bytes:
            raise MessageError(f"sent_per_episode must be bin (little-endian int64), got {type(per).__name__}")
        if len(per) != 8 * k * episodes:
            raise MessageError(f"sent_per_episode holds {len(per)} bytes, {len(per) / (8 * k):g} rows of {k} int64; "
                               f"episodes = {episodes} needs {episodes} rows ({8 * k * episodes} bytes)")
        per_ep = np.frombuffer(per, dtype="<i8").astype(np.int64).reshape(episodes, k)
        if (per_ep < 0).any():
            raise MessageError("sent_per_episode holds a negative count")
        sent = _intvec(d["sent"], "sent", k, 0, _MAX_INT)
        if not np.array_equal(sent, per_ep.sum(0)):
            raise MessageError(f"sent {sent.tolist()} is not the sum of sent_per_episode {per_ep.sum(0).tolist()}")
        return cls(_agent(d["agent"], "agent", ctx), episodes, sent, per_ep,
                   _intvec(d["received"], "received", k, 0, _MAX_INT),
                   _keyed_map(d["rejected"], "rejected", AGENT_RECEIVES, _int, "integer"),
                   _int(d["advice_timeouts"], "advice_timeouts"), _int(d["late_replies"], "late_replies"),
                   _keyed_map(d["env_messages"], "env_messages", REPORT_MESSAGE_KEYS, _int, "integer"),
                   _int(d["peak_rss_kib"], "peak_rss_kib"), _nonneg_f64(d["wall_s"], "wall_s"),
                   _int(d["agent_steps"], "agent_steps"), _nonneg_f64(d["learner_s"], "learner_s"),
                   _nonneg_f64(d["cpu_s"], "cpu_s"),
                   _keyed_map(d["timings"], "timings", REPORT_TIMING_KEYS, _nonneg_f64, "float (ms)"),
                   "switch_episode" in d,
                   None if d.get("switch_episode") is None else _int(d["switch_episode"], "switch_episode", 0,
                                                                      episodes - 1))


def rejection(kind: str, agent: int, reason: str) -> str:
    """The reason of a ``stop`` after a fatal ``error`` to ``agent`` about its ``kind`` (protocol/README.md)."""
    return f"the {kind} of agent_{agent} was rejected: {reason}"


_REJECTION = re.compile(r"^the (ready|report) of agent_(0|[1-9][0-9]{0,5}) was rejected: ")


def rejected_agent(reason: str) -> int | None:
    """The agent whose fatally rejected message a ``stop``'s ``reason`` names (:func:`rejection`), or None."""
    hit = _REJECTION.match(reason)
    return int(hit.group(2)) if hit else None


@dataclass(eq=False)
class Stop(Message):
    """Env server -> everyone: the run is over (``ok``) or aborted, with the reason (:func:`rejection`'s when a
    fatal ``error`` to an agent caused it)."""

    TYPE: ClassVar[str] = "stop"
    ok: bool
    reason: str

    def wire(self):
        return {"ok": bool(self.ok), "reason": self.reason}

    @classmethod
    def parse(cls, d, ctx):
        return cls(_bool(d["ok"], "ok"), _str(d["reason"], "reason"))


@dataclass(eq=False)
class Error(Message):
    """Env server -> agent ``agent``: a message on that agent's key (``about``: its type) was rejected.

    ``fatal``: the env server aborts the run because of it (it also publishes a ``stop`` with ``ok`` false,
    on another key: the two may arrive in either order); the agent then exits. Otherwise the run goes on (the
    message was out of place, e.g. not the agent's own, or an action the env server waits out).
    """

    TYPE: ClassVar[str] = "error"
    agent: int
    about: str
    reason: str
    fatal: bool

    def wire(self):
        return {"agent": int(self.agent), "about": self.about, "reason": self.reason[:_MAX_REASON],
                "fatal": bool(self.fatal)}

    @classmethod
    def parse(cls, d, ctx):
        return cls(_agent(d["agent"], "agent", ctx), _str(d["about"], "about", ANSWERED),
                   _str(d["reason"], "reason"), _bool(d["fatal"], "fatal"))


MESSAGE_TYPES: dict[str, type[Message]] = {
    m.TYPE: m for m in (Observation, Action, EvalObservation, EvalAction, EnvState, Experience, Skip, AdviceQuery,
                        AdviceReply, Ready, Progress, Report, Stop, Error)
}
_FIELDS = {t: frozenset(f.name for f in fields(m) if f.metadata.get("wire", True)) for t, m in MESSAGE_TYPES.items()}
_KEYS = {t: names | {"v", "t"} for t, names in _FIELDS.items()}  # a map's keys when every field is there
#: Fields a sender may leave out (later additions: an older or outside implementation does not send them).
_OPTIONAL = {"ready": frozenset({"stop_episode"}), "report": frozenset({"switch_episode"})}


def encode(msg: Message) -> bytes:
    """The msgpack payload of ``msg``."""
    return msgpack.packb({"v": SCHEMA_VERSION, "t": msg.TYPE, **msg.wire()}, use_bin_type=True)


def decode(payload: bytes, ctx: Context, expect: type[Message] | None = None) -> Message:
    """The message in ``payload``; raises :class:`MessageError` for anything but a valid message (of type ``expect``)."""
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise MessageError(f"not msgpack ({type(exc).__name__})") from None
    if type(d) is not dict:
        raise MessageError(f"not a msgpack map (got {type(d).__name__})")
    version = d.get("v")
    if version != SCHEMA_VERSION or type(version) is not int:
        raise MessageError(f"schema version {version!r}, expected {SCHEMA_VERSION}")
    tag = d.get("t")
    cls = MESSAGE_TYPES.get(tag) if type(tag) is str else None
    if cls is None:
        raise MessageError(f"unknown message type {tag!r}")
    if expect is not None and cls is not expect:
        raise MessageError(f"message type {tag!r} where {expect.TYPE!r} was expected")
    if d.keys() != _KEYS[tag]:
        _check_fields(tag, d)
    try:
        return cls.parse(d, ctx)
    except MessageError as exc:
        raise MessageError(f"{tag}: {exc}") from None


def _check_fields(tag: str, d: dict) -> None:
    """Raise :class:`MessageError` unless ``d`` holds the fields of ``tag``, the optional ones aside."""
    got = set(d) - {"v", "t"}
    want = _FIELDS[tag]
    if got != want and not (got <= want and want - got <= _OPTIONAL.get(tag, frozenset())):
        missing, extra = sorted(want - got - _OPTIONAL.get(tag, frozenset())), sorted(got - want)
        raise MessageError(f"{tag}: " + "; ".join(
            ([f"missing field(s) {', '.join(missing)}"] if missing else [])
            + ([f"unknown field(s) {', '.join(map(str, extra))}"] if extra else [])))
