"""A run's record as an MCAP file for Foxglove: the field per step and the transfer messages per step.

``kth replay RUN --export-foxglove OUT.mcap [--episode K]`` writes two JSON-encoded channels, each
with a JSON Schema (schema encoding ``jsonschema``), at the log time of the env server's recorded
``env/state`` message of each step (the run's real time line):

* ``/mnt/scene`` (schema ``foxglove.SceneUpdate``, for the 3D panel, fixed frame ``mnt``): the floor,
  the target, the mines and every agent (a sphere in its colour, an arrow for its heading, a label with
  its outcome; done agents drawn faded), and a caption with episode and step. Field cell (x, y), y
  down as in ``kth show``, is drawn at (x + 0.5, size - y - 0.5, 0), so the view from above is the
  PNG's; each entity keeps its id, so every step replaces the last.
* ``/kth/messages`` (schema ``kth.StepMessages``, for the Plot panel): per step the transfer messages
  sent in it (as the record's senders logged them: one ``experience`` per broadcast, one
  ``advice_query`` per get, one ``advice_reply`` per reply) by kind, and their total.

The schemas are written out here, not fetched: ``foxglove.SceneUpdate``'s is the part of Foxglove's
published schema that this export uses (the same field names and types; every field it writes is
required, no other is allowed), so a message valid under it is a valid ``foxglove.SceneUpdate``.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import msgpack

from protocol import messages as m
from protocol.recording import TRANSFER_KINDS, TX, Record, RecordError

SCENE_TOPIC, MESSAGES_TOPIC = "/mnt/scene", "/kth/messages"
FRAME = "mnt"
_TRANSFER_TYPES = ("exp", "query", "reply")


# ============================================================================ schemas
def _obj(props: dict, title: str | None = None) -> dict:
    """A closed object schema: every property required, no other allowed."""
    out = {"type": "object", "properties": props, "required": list(props), "additionalProperties": False}
    return {"title": title, **out} if title else out


def _array(items: dict) -> dict:
    return {"type": "array", "items": items}


_NUM, _STR, _BOOL = {"type": "number"}, {"type": "string"}, {"type": "boolean"}
_UINT = {"type": "integer", "minimum": 0}
_TIME = _obj({"sec": _UINT, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}, "time")
_DURATION = _obj({"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
                 "duration")
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, "foxglove.Vector3")
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, "foxglove.Quaternion")
_UNIT = {"type": "number", "minimum": 0, "maximum": 1}
_COLOR = _obj({"r": _UNIT, "g": _UNIT, "b": _UNIT, "a": _UNIT}, "foxglove.Color")
_POSE = _obj({"position": _VEC3, "orientation": _QUAT}, "foxglove.Pose")


def scene_update_schema() -> dict:
    """The JSON Schema of the ``foxglove.SceneUpdate`` messages this export writes (inlined, no ``$ref``)."""
    shape = _obj({"pose": _POSE, "size": _VEC3, "color": _COLOR})
    arrow = _obj({"pose": _POSE, "shaft_length": _NUM, "shaft_diameter": _NUM, "head_length": _NUM,
                  "head_diameter": _NUM, "color": _COLOR}, "foxglove.ArrowPrimitive")
    text = _obj({"pose": _POSE, "billboard": _BOOL, "font_size": _NUM, "scale_invariant": _BOOL, "color": _COLOR,
                 "text": _STR}, "foxglove.TextPrimitive")
    unused = {"type": "array", "maxItems": 0}  # primitives this export does not draw
    entity = _obj({
        "timestamp": _TIME, "frame_id": _STR, "id": _STR, "lifetime": _DURATION, "frame_locked": _BOOL,
        "metadata": _array(_obj({"key": _STR, "value": _STR}, "foxglove.KeyValuePair")),
        "arrows": _array(arrow), "cubes": _array({"title": "foxglove.CubePrimitive", **shape}),
        "spheres": _array({"title": "foxglove.SpherePrimitive", **shape}), "cylinders": unused, "lines": unused,
        "triangles": unused, "texts": _array(text), "models": unused,
    }, "foxglove.SceneEntity")
    deletion = _obj({"timestamp": _TIME, "type": {"enum": [0, 1]}, "id": _STR}, "foxglove.SceneEntityDeletion")
    return {"description": "An update to the entities displayed in a 3D scene (the MNT field at one step)",
            **_obj({"deletions": _array(deletion), "entities": _array(entity)}, "foxglove.SceneUpdate")}


def step_messages_schema() -> dict:
    """The JSON Schema of ``kth.StepMessages``: the transfer messages sent in one step, by kind."""
    counts = {k: _UINT for k in (*TRANSFER_KINDS, "total")}
    return {"description": "Transfer messages sent in one step of an MNT episode, by kind",
            **_obj({"timestamp": _TIME, "episode": _UINT, "step": _UINT, **counts}, "kth.StepMessages")}


# ============================================================================ messages
def _time(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _color(rgb: tuple[int, int, int], a: float = 1.0) -> dict:
    return {"r": rgb[0] / 255, "g": rgb[1] / 255, "b": rgb[2] / 255, "a": a}


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _entity(ns: int, eid: str, metadata: dict[str, str] | None = None, **primitives: list) -> dict:
    out = {"timestamp": _time(ns), "frame_id": FRAME, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": False, "metadata": [{"key": k, "value": v} for k, v in (metadata or {}).items()]}
    for name in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        out[name] = primitives.get(name, [])
    return out


def _text(x: float, y: float, z: float, text: str, size: float, rgb=(0, 0, 0)) -> dict:
    return {"pose": _pose(x, y, z), "billboard": True, "font_size": size, "scale_invariant": False,
            "color": _color(rgb), "text": text}


def scene_update(st: m.EnvState, config, ns: int) -> dict:
    """One step's field as a ``foxglove.SceneUpdate``."""
    from env_server.mnt_core import DIRECTIONS, OUTCOME_NAMES, Outcome
    from env_server.render import BEARING_NAMES, PALETTE, TARGET_FILL, agent_label

    size = config.size
    at = lambda x, y: (x + 0.5, size - y - 0.5)  # noqa: E731  (cell centre; y down on the grid, up in the scene)
    half = size / 2
    entities = [
        _entity(ns, "floor", cubes=[{"pose": _pose(half, half, -0.03), "size": {"x": size, "y": size, "z": 0.05},
                                     "color": _color((235, 235, 230))}]),
        _entity(ns, "caption", texts=[_text(half, size + 0.8, 0.5, f"{config.name}  episode {st.episode}  step "
                                              f"{st.step}/{config.max_steps}", 0.8)]),
        _entity(ns, "target", cubes=[{"pose": _pose(*at(*map(int, st.target)), 0.2),
                                      "size": {"x": 0.8, "y": 0.8, "z": 0.4}, "color": _color(TARGET_FILL)}]),
        _entity(ns, "mines", spheres=[{"pose": _pose(*at(int(x), int(y)), 0.3), "size": {"x": 0.6, "y": 0.6, "z": 0.6},
                                       "color": _color((40, 40, 40))} for x, y in st.mines]),
    ]
    for i, ((x, y), b, s) in enumerate(zip(st.positions.tolist(), st.bearings.tolist(), st.status.tolist())):
        rgb, done = PALETTE[i % len(PALETTE)], s != Outcome.ACTIVE
        dx, dy = DIRECTIONS[b]
        yaw = math.atan2(-float(dy), float(dx))  # the heading in scene coordinates (y up)
        cx, cy = at(x, y)
        alpha = 0.35 if done else 1.0
        entities.append(_entity(
            ns, f"agent_{i}", {"outcome": OUTCOME_NAMES[s], "bearing": BEARING_NAMES[b], "cell": f"{x},{y}",
                               "reward": f"{float(st.rewards[i]):g}"},
            spheres=[{"pose": _pose(cx, cy, 0.35), "size": {"x": 0.7, "y": 0.7, "z": 0.7}, "color": _color(rgb, alpha)}],
            arrows=[{"pose": _pose(cx, cy, 0.75, yaw), "shaft_length": 0.45, "shaft_diameter": 0.1, "head_length": 0.3,
                     "head_diameter": 0.25, "color": _color(rgb, alpha)}],
            texts=[_text(cx, cy, 1.3, f"{agent_label(i)} {OUTCOME_NAMES[s]}", 0.45, rgb)]))
    return {"deletions": [], "entities": entities}


def _step_of(data: bytes) -> tuple[int, int] | None:
    try:
        d = msgpack.unpackb(data, raw=False)
    except Exception:
        return None
    if type(d) is not dict or type(d.get("episode")) is not int or type(d.get("step")) is not int:
        return None
    return d["episode"], d["step"]


def transfer_per_step(rec: Record) -> Counter:
    """(episode, step, kind) -> transfer messages sent in that step, from every file of the record."""
    out: Counter = Counter()
    for msg in rec.messages(types=_TRANSFER_TYPES, direction=TX):
        at = _step_of(msg.data)
        if at is not None:
            out[(*at, msg.channel.kind)] += 1
    return out


# ============================================================================ the file
def export(rec: Record, path: Path, episode: int | None = None) -> dict:
    """Write the record (every episode, or only ``episode``) to ``path`` for Foxglove; what was written."""
    from mcap.writer import CompressionType, Writer

    from launch.record.analysis import ENV_SERVER, _decode, env_file, mnt_config

    env_file(rec)  # a clear RecordError when the env server's file (the field) is not in the record
    config = mnt_config(rec)
    ctx = m.Context.of(config)
    counts = transfer_per_step(rec)
    written = {"scene_updates": 0, "step_messages": 0, "episodes": set()}
    with open(path, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="kth")
        ids = {}
        for topic, schema in ((SCENE_TOPIC, scene_update_schema()), (MESSAGES_TOPIC, step_messages_schema())):
            sid = writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            ids[topic] = writer.register_channel(topic, "json", sid)
        writer.add_metadata("kth", {"run_id": str(rec.run_id), "scenario": config.name, "source": str(rec.root)})
        seq = 0
        for msg in rec.messages(types=("state",), direction=TX, node=ENV_SERVER):
            at = _step_of(msg.data)
            if at is None or (episode is not None and at[0] != episode):
                continue
            st = _decode(msg.data, ctx, m.EnvState)
            ns = msg.log_time
            per_kind = {k: counts.get((st.episode, st.step, k), 0) for k in TRANSFER_KINDS}
            row = {"timestamp": _time(ns), "episode": st.episode, "step": st.step, **per_kind,
                   "total": sum(per_kind.values())}
            for topic, body in ((SCENE_TOPIC, scene_update(st, config, ns)), (MESSAGES_TOPIC, row)):
                writer.add_message(ids[topic], log_time=ns, data=json.dumps(body).encode(), publish_time=ns,
                                   sequence=seq)
                seq += 1
            written["scene_updates"] += 1
            written["step_messages"] += 1
            written["episodes"].add(st.episode)
        writer.finish()
    eps = sorted(written["episodes"])
    if not eps:
        Path(path).unlink()
        what = f"episode {episode} is" if episode is not None else "no env/state message is"
        raise RecordError(f"{rec.root}: {what} not in the record; nothing to export")
    return {**written, "episodes": eps, "path": str(path)}
