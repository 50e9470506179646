"""The wire contract: keys, the msgpack codec (round trips and every rejection), the session config."""

from __future__ import annotations

import json
import socket
import time

import msgpack
import numpy as np
import pytest

from protocol import messages as m
from protocol.keys import Keys, agent_name, check_run_id, parse_agent
from protocol.session import (Outlets, SessionError, check_endpoint, default_listen, free_port, make_config,
                              open_session)

CTX = m.Context(n_agents=3, obs_dim=28, n_mines=5, size=16)
RNG = np.random.default_rng(0)


def f32(n: int) -> np.ndarray:
    return RNG.random(n, dtype=np.float32)


def samples() -> list[m.Message]:
    """One valid message of every type, with awkward float values (subnormal, negative zero, 1/3)."""
    obs = f32(28)
    obs[0], obs[1], obs[2] = np.float32(1e-45), np.float32(-0.0), np.float32(1 / 3)
    feas = np.array([True, True, False, True, False])
    return [
        m.Observation(4, 7, 2, obs, feas.copy(), feas, True, False, np.float32(1 / 7), 0, np.array([1, 0, 2]),
                      np.array([True, False, True])),
        m.Observation(4, 9, 1, obs, np.zeros(5, bool), feas, False, True, np.float32(0.0), 4, np.zeros(3, np.int64),
                      np.array([True, True, False])),
        m.Action(4, 7, 2, 3, 1),
        m.EnvState(1, 3, np.array([[0, 1], [15, 15], [3, 4]]), np.array([0, 7, 2]), np.array([0, 1, 3]),
                   np.array([0.5, 1.0, 0.0], np.float32), np.array([5, 6]), RNG.integers(0, 16, (5, 2)), False),
        m.Experience(4, 7, 1, obs, 2, np.float32(1 / 3), f32(28), feas, False, 0.123456789012345678),
        m.Skip(4, 7, 0),
        m.AdviceQuery(4, 7, 2, "kt", obs, feas, 12, 0.987654321),
        m.AdviceReply(4, 7, 0, 2, 4, 13, 1.0),
        m.Ready(1, "3a5m", "kt-hybrid", 10, 100, -5, 1234, "host-a"),
        m.Ready(2, "3a5m", "idqn", None, 100, 0, 1, "h"),
        m.Progress(9, 30, np.array([1, 2, 4]), 300, 1.5),
        m.EvalObservation(100, 2, 5, 1, obs, feas.copy()),
        m.EvalAction(100, 2, 5, 1, 4),
        m.Error(2, "ready", "ready: schema version 1, expected 2", True),
        m.Report(0, 2, np.zeros(3, np.int64), np.zeros((2, 3), np.int64), np.zeros(3, np.int64), {}, 0, 0, {}, 1,
                 0.5, 4, 0.0, 0.5, {}, True, 1),  # --switch-episode auto: switched at episode 1
        m.Report(0, 2, np.zeros(3, np.int64), np.zeros((2, 3), np.int64), np.zeros(3, np.int64), {}, 0, 0, {}, 1,
                 0.5, 4, 0.0, 0.5, {}, True, None),  # --switch-episode auto: never switched
        m.Report(1, 2, np.array([3, 2, 1]), np.array([[1, 1, 0], [2, 1, 1]]), np.array([4, 0, 5]),
                 {"exp": 2}, 0, 1, {"obs_rx": 10, "act_tx": 9}, 250_000, 3.25, 40, 1.5, 2.75,
                 {"get_rtt_ms_p50": 0.4}),
        m.Stop(False, "agent_1 left the run"),
    ]


def fields_equal(a: m.Message, b: m.Message) -> bool:
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            if x.dtype.kind == "f":
                if x.dtype != np.float32 and y.dtype != np.float32:
                    return False
                if x.tobytes() != y.astype(x.dtype).tobytes():  # bit for bit, -0.0 and subnormals included
                    return False
            elif not np.array_equal(x, y):
                return False
        elif isinstance(x, (float, np.floating)):
            if np.float64(x).tobytes() != np.float64(y).tobytes():
                return False
        elif x != y:
            return False
    return True


def raw(msg: m.Message) -> dict:
    return msgpack.unpackb(m.encode(msg), raw=False)


def pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


# ------------------------------------------------------------------------------ codec
@pytest.mark.parametrize("msg", samples(), ids=lambda s: s.TYPE)
def test_round_trip_is_exact(msg):
    out = m.decode(m.encode(msg), CTX)
    assert type(out) is type(msg)
    assert fields_equal(msg, out)
    assert m.decode(m.encode(msg), CTX, type(msg)) is not None


def test_float32_arrays_travel_as_little_endian_bytes():
    msg = samples()[0]
    d = raw(msg)
    assert d["v"] == m.SCHEMA_VERSION and d["t"] == "obs"
    assert d["obs"] == msg.obs.astype("<f4").tobytes()
    out = m.decode(m.encode(msg), CTX, m.Observation)
    assert out.obs.dtype == np.float32 and out.obs.tobytes() == msg.obs.tobytes()


def test_every_type_has_a_sample():
    assert {s.TYPE for s in samples()} == set(m.MESSAGE_TYPES)


def mutated(msg: m.Message, **changes) -> bytes:
    d = raw(msg)
    for k, v in changes.items():
        if v is KeyError:
            del d[k]
        else:
            d[k] = v
    return pack(d)


OBS, ACT, STATE, EXP, QUERY, REPLY = (samples()[i] for i in (0, 2, 3, 4, 6, 7))
EVAL_OBS, EVAL_ACT, SKIP = (s for s in samples() if s.TYPE in ("eval_obs", "eval_act", "skip"))

REJECTIONS = {
    "not msgpack": b"\xc1\xff\x00garbage",
    "truncated msgpack": m.encode(OBS)[:-3],
    "trailing bytes": m.encode(OBS) + b"\x00",
    "not a map": pack([1, 2, 3]),
    "empty payload": b"",
    "no version": mutated(OBS, v=KeyError),
    "newer version": mutated(OBS, v=m.SCHEMA_VERSION + 1),
    "version as string": mutated(OBS, v="1"),
    "version as bool": mutated(OBS, v=True),
    "unknown type": mutated(OBS, t="teleport"),
    "type not a string": mutated(OBS, t=3),
    "missing field": mutated(OBS, reward=KeyError),
    "extra field": mutated(OBS, colour="red"),
    "int as float": mutated(OBS, step=7.0),
    "bool as int": mutated(OBS, active=1),
    "int as bool": mutated(ACT, action=True),
    "string as int": mutated(ACT, agent="agent_2"),
    "negative step": mutated(ACT, step=-1),
    "action out of range": mutated(ACT, action=5),
    "unknown agent": mutated(ACT, agent=3),
    "unknown sender": mutated(EXP, sender=7),
    "unknown advisee": mutated(QUERY, advisee=-1),
    "obs too short": mutated(OBS, obs=b"\x00" * (4 * 27)),
    "obs not bytes": mutated(OBS, obs=[0.0] * 28),
    "obs with NaN": mutated(OBS, obs=np.full(28, np.nan, "<f4").tobytes()),
    "obs with inf": mutated(EXP, next_obs=np.full(28, np.inf, "<f4").tobytes()),
    "obs with one inf": mutated(OBS, obs=np.r_[np.zeros(27), np.inf].astype("<f4").tobytes()),
    "obs with a signalling NaN": mutated(OBS, obs=b"\x01\x00\x80\x7f" + b"\x00" * (4 * 27)),
    "mask with one int": mutated(OBS, mask=[True, True, 1, True, True]),
    "shared with one bool": mutated(OBS, shared=[0, True, 0]),
    "shared above the cap": mutated(OBS, shared=[0, 1025, 0]),
    "field name as bytes": pack({**{k: v for k, v in raw(ACT).items() if k != "shared"}, b"shared": 0}),
    "done agent with a mask": mutated(samples()[1], mask=[True] * 5),
    "mask too long": mutated(OBS, mask=[True] * 6),
    "mask of ints": mutated(OBS, mask=[1, 1, 0, 1, 0]),
    "mask not feasible and active": mutated(OBS, mask=[True] * 5),
    "active with an outcome": mutated(OBS, outcome=1),
    "final and active": mutated(OBS, final=True),
    "outcome out of range": mutated(samples()[1], outcome=5),
    "reward NaN": mutated(OBS, reward=float("nan")),
    "reward not a float32": mutated(OBS, reward=0.1),
    "reward as int": mutated(OBS, reward=0),
    "q infinite": mutated(EXP, q=float("inf")),
    "significance NaN": mutated(QUERY, significance=float("nan")),
    "unknown advice kind": mutated(QUERY, kind="oracle"),
    "self advice": mutated(REPLY, advisor=2),
    "shared of too few agents": mutated(OBS, shared=[0, 0]),
    "shared negative": mutated(OBS, shared=[0, -1, 0]),
    "shared as bools": mutated(OBS, shared=[False, False, True]),
    "shared before step 0": mutated(OBS, step=0, shared=[0, 1, 0]),
    "acted before step 0": mutated(OBS, step=0, shared=[0, 0, 0]),
    "shared by an agent that did not act": mutated(OBS, shared=[1, 1, 2]),
    "acted of too few agents": mutated(OBS, acted=[True, True]),
    "acted as ints": mutated(OBS, acted=[1, 0, 1]),
    "skip of no agent": mutated(SKIP, sender=3),
    "skip with a shared count": mutated(SKIP, shared=0),
    "action shared negative": mutated(ACT, shared=-1),
    "action shared as float": mutated(ACT, shared=1.0),
    "position off the field": mutated(STATE, positions=[[0, 1], [16, 15], [3, 4]]),
    "wrong number of mines": mutated(STATE, mines=[[1, 1]] * 4),
    "bearing out of range": mutated(STATE, bearings=[0, 8, 2]),
    "evaluation before any training": mutated(EVAL_OBS, after=0),
    "evaluation obs with a training field": mutated(EVAL_OBS, shared=[0, 0, 0]),
    "evaluation action out of range": mutated(EVAL_ACT, action=5),
    "evaluation action of no agent": mutated(EVAL_ACT, agent=3),
}


@pytest.mark.parametrize("payload", list(REJECTIONS.values()), ids=list(REJECTIONS))
def test_rejects(payload):
    with pytest.raises(m.MessageError):
        m.decode(payload, CTX)


def test_rejects_another_type_than_expected():
    with pytest.raises(m.MessageError, match="expected"):
        m.decode(m.encode(ACT), CTX, m.Observation)


def test_rejects_shapes_of_another_field():
    small = m.Context(n_agents=2, obs_dim=18, n_mines=5, size=16)
    for msg in (OBS, EXP, QUERY, ACT, STATE):
        with pytest.raises(m.MessageError):
            m.decode(m.encode(msg), small)


def test_report_counters_are_checked():
    rep = samples()[-2]
    with pytest.raises(m.MessageError):
        m.decode(mutated(rep, sent_per_episode=b"\x00" * 8), CTX)
    with pytest.raises(m.MessageError):
        m.decode(mutated(rep, sent_per_episode=np.array([[-1, 0, 0], [0, 0, 0]], "<i8").tobytes()), CTX)
    with pytest.raises(m.MessageError):
        m.decode(mutated(rep, rejected={"exp": -1}), CTX)
    with pytest.raises(m.MessageError):
        m.decode(mutated(rep, rejected={3: 1}), CTX)
    with pytest.raises(m.MessageError):
        m.decode(mutated(rep, timings={"x": float("nan")}), CTX)


@pytest.mark.parametrize("change,needle", [
    ({"env_messages": {"obs_rx": 10, "act_sent": 9}}, "env_messages key 'act_sent'"),
    ({"env_messages": {"state_rx": 1}}, "env_messages key 'state_rx'"),  # agents do not receive the state
    ({"env_messages": {"obs_rx": 1.0}}, "env_messages\\[obs_rx\\] must be an integer"),
    ({"env_messages": {b"obs_rx": 1}}, "env_messages key b.obs_rx."),
    ({"env_messages": []}, "env_messages must be a map"),
    ({"timings": {"get_rtt_ms_p50": 1}}, "timings\\[get_rtt_ms_p50\\] must be a float"),
    ({"timings": {"get_rtt_ms_p99": 1.0}}, "timings key 'get_rtt_ms_p99'"),
    ({"timings": {"answer_ms_max": -1.0}}, "negative"),
    ({"timings": {"answer_ms_max": float("inf")}}, "finite"),
    ({"timings": [0.4]}, "timings must be a map"),
    ({"rejected": {"act": 1}}, "rejected key 'act'"),  # agents never receive actions
    ({"sent": [3, 2, 0]}, "not the sum of sent_per_episode"),
    ({"wall_s": -0.5}, "wall_s = -0.5 is negative"),
    ({"switch_episode": 2}, "switch_episode = 2 is outside 0..1"),  # the first Boosting episode of a 2-episode run
    ({"switch_episode": 1.0}, "switch_episode must be an integer"),
])
def test_report_fields_are_checked_one_by_one(change, needle):
    """A report's maps have a fixed key scheme and its numbers agree with each other (protocol/README.md)."""
    rep = samples()[-2]
    assert m.decode(mutated(rep), CTX) is not None
    with pytest.raises(m.MessageError, match=needle):
        m.decode(mutated(rep, **change), CTX)


def test_error_messages_name_the_problem():
    with pytest.raises(m.MessageError, match="schema version 2, expected 3"):  # a node of before the skips
        m.decode(mutated(OBS, v=2), CTX)
    with pytest.raises(m.MessageError, match="agent_|agent = 3"):
        m.decode(mutated(ACT, agent=3), CTX)
    with pytest.raises(m.MessageError, match="missing field.*reward"):
        m.decode(mutated(OBS, reward=KeyError), CTX)
    with pytest.raises(m.MessageError, match="not msgpack"):
        m.decode(b"\xc1", CTX)


# ------------------------------------------------------------------------------- keys
def test_key_layout():
    k = Keys("run-1")
    assert k.obs(2) == "kth/run-1/env/obs/agent_2"
    assert k.act() == "kth/run-1/env/act/*"
    assert k.state == "kth/run-1/env/state"
    assert (k.eval_obs(1), k.eval_act()) == ("kth/run-1/env/eval_obs/agent_1", "kth/run-1/env/eval_act/*")
    assert k.exp(0) == "kth/run-1/exp/agent_0"
    assert k.advice() == "kth/run-1/advice/*"
    assert k.alive("env") == "kth/run-1/ctl/alive/env"
    assert k.ready(0) == "kth/run-1/ctl/ready/agent_0" and k.report() == "kth/run-1/ctl/report/*"
    assert (k.progress, k.stop) == ("kth/run-1/ctl/progress", "kth/run-1/ctl/stop")
    assert k.error(1) == "kth/run-1/ctl/error/agent_1"
    assert k.last_chunk(k.exp(12)) == "agent_12"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "x?y", "run id", "-lead", "a" * 200, "**"])
def test_bad_run_ids(bad):
    with pytest.raises(ValueError):
        check_run_id(bad)
    with pytest.raises(ValueError):
        Keys(bad)


def test_agent_names():
    assert agent_name(0) == "agent_0" and parse_agent("agent_14") == 14
    for bad in ("agent_01", "agent_-1", "env", "agent_", "agent_1x", "Agent_1"):
        assert parse_agent(bad) is None
    with pytest.raises(ValueError):
        agent_name(True)
    with pytest.raises(ValueError):
        Keys("r").exp("agent_x")


# ---------------------------------------------------------------------------- session
def test_config_scouting_off_and_endpoints():
    cfg = make_config("peer", listen=["tcp/127.0.0.1:7447"])
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    cfg = make_config("client", connect=["tcp/10.0.0.2:7447"])
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/10.0.0.2:7447"]


@pytest.mark.parametrize("bad", ["bogus", "tcp/127.0.0.1", "tcp/127.0.0.1:0", "tcp/127.0.0.1:99999", "127.0.0.1:7447",
                                 "tcp//127.0.0.1:7447", "serial/dev:1"])
def test_bad_endpoints(bad):
    with pytest.raises(SessionError):
        check_endpoint(bad)


def test_client_needs_an_endpoint():
    with pytest.raises(SessionError):
        make_config("client")
    with pytest.raises(SessionError):
        make_config("router", listen=["tcp/127.0.0.1:7447"])


def test_port_in_use_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(SessionError, match="address already in use"):
            open_session("peer", listen=[f"tcp/127.0.0.1:{port}"])


def test_nothing_to_connect_to_is_a_clear_error():
    with pytest.raises(SessionError, match="cannot open"):
        open_session("client", connect=[f"tcp/127.0.0.1:{free_port()}"])


def test_outlets_know_whether_a_subscriber_listens():
    """The env server builds an EnvState only when this says a subscriber (a viewer) takes it."""
    listen = default_listen()
    with open_session("peer", listen=[listen]) as router, open_session("client", connect=[listen]) as viewer:
        out = Outlets(router, ["t/state", "t/other"])
        assert not out.listened("t/state")
        sub = viewer.declare_subscriber("t/state", lambda sample: None)
        deadline = time.monotonic() + 10
        while not out.listened("t/state") and time.monotonic() < deadline:
            time.sleep(0.01)
        assert out.listened("t/state")
        assert not out.listened("t/other")
        sub.undeclare()
