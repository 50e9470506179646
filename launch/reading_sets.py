"""Named sets of the readings of docs/spec.md section 6: one name for the readings a study runs under.

A set fixes some readings, each an option of :class:`MNTConfig`, :class:`LearnerConfig` or
:class:`TransferConfig`. ``--reading-set NAME`` (``kth sweep``, ``grid``, ``run``, ``scale``) puts the set's
values under every such option the command line does not give; an option given beside a set that fixes it
wins, and the command says so on stderr (:func:`replaced`). Configs hold the set's name and its values
written out (``config.json`` names every reading), and reports name a result by its set
(:func:`describe`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from agent_node.config import LearnerConfig, TransferConfig, readings
from env_server.mnt_core import MNTConfig, scenario_config
from protocol.options import option


@dataclass(frozen=True)
class ReadingSet:
    """A named set of readings: field name -> value, each a field of one of the three configs."""

    name: str
    about: str
    values: dict[str, Any]


#: The sets, the default first (its values are the configs' own defaults: tests/test_readings.py).
SETS: tuple[ReadingSet, ...] = (
    ReadingSet("reference", "the reference simulator's where the paper is silent (sparse reward, gamma 0.9, its "
               "collision rule), the paper's literal Eq. 21 where it speaks (online Boosting)",
               {"reward_mode": "sparse", "gamma": 0.9, "collision": "reference", "boost_learning": "online"}),
    ReadingSet("immediate", "the immediate reward with gamma 0.5 and terminal collisions, online Boosting (the "
               "project's defaults until 2026-12-21; the 'defaults' of the published study)",
               {"reward_mode": "immediate", "gamma": 0.5, "collision": "terminal", "boost_learning": "online"}),
    ReadingSet("sparse-combination", "the screening's favoured combination: the reference set with the Boosting "
               "phase learning by replay",
               {"reward_mode": "sparse", "gamma": 0.9, "collision": "reference", "boost_learning": "replay"}),
)
NAMES = tuple(s.name for s in SETS)
DEFAULT = SETS[0].name

#: The config each reading belongs to, by the key of its override dict in a sweep or run config.
_GROUPS = {"env_overrides": MNTConfig, "learner": LearnerConfig, "transfer": TransferConfig}


def get(name: str) -> ReadingSet:
    """The set called ``name``; ValueError listing the known ones."""
    for s in SETS:
        if s.name == name:
            return s
    raise ValueError(f"--reading-set: unknown reading set {name!r}; known: {', '.join(NAMES)}")


def help_text() -> str:
    """The ``--reading-set`` help: every set and what it fixes."""
    return "named set of readings (docs/spec.md section 6): " + "; ".join(
        f"'{s.name}': {s.about}" for s in SETS) + ". An option given beside it wins (said on stderr)"


def _group(field_name: str) -> str:
    for key, cls in _GROUPS.items():
        if field_name in {f.name for f in fields(cls)}:
            return key
    raise KeyError(field_name)


def apply(name: str, overrides: dict[str, dict]) -> dict[str, dict]:
    """``overrides`` (``env_overrides``, ``learner``, ``transfer``) with the set's values under every one not given."""
    out = {key: dict(overrides.get(key, {})) for key in _GROUPS}
    for field_name, value in get(name).values.items():
        out[_group(field_name)].setdefault(field_name, value)
    return out


def beyond(name: str, overrides: dict) -> dict:
    """The entries of one override dict that set ``name`` does not fix to the same value (what the user chose)."""
    fixed = get(name).values
    return {k: v for k, v in overrides.items() if k not in fixed or fixed[k] != v}


def replaced(name: str, overrides: dict[str, dict]) -> list[str]:
    """One line for each option of ``overrides`` that differs from what set ``name`` fixes (the option wins)."""
    lines = []
    for field_name, value in get(name).values.items():
        given = overrides.get(_group(field_name), {})
        if field_name in given and given[field_name] != value:
            lines.append(f"--{field_name.replace('_', '-')} {given[field_name]} is used, not {value} of the "
                         f"reading set '{name}'")
    return lines


def resolved(name: str, scenario: str = "3a5m") -> dict:
    """Every reading (``agent_node.config.readings``) of set ``name`` with nothing else given."""
    o = apply(name, {})
    return readings(scenario_config(scenario, **o["env_overrides"]), LearnerConfig(**o["learner"]),
                    TransferConfig(**o["transfer"]))


def _off(name: str, got: dict, scenario: str) -> dict:
    base = resolved(name, scenario)
    return {k: v for k, v in got.items() if k in base and v != base[k]}


def closest(got: dict, scenario: str = "3a5m") -> str:
    """The set that leaves the fewest of the readings ``got`` off (the first such in :data:`SETS`)."""
    return min(NAMES, key=lambda n: len(_off(n, got, scenario)))


def describe(got: dict, name: str | None = None, scenario: str = "3a5m") -> str:
    """A result's readings by set: ``name`` (or, when none was recorded, the :func:`closest` set), followed by
    each reading off the set, e.g. ``immediate + reward_mode sparse``."""
    name = name or closest(got, scenario)
    return name + "".join(f" + {k} {v}" for k, v in _off(name, got, scenario).items())


def option_field():
    """The ``--reading-set NAME`` field of a sweep's or a run's config (checked by :func:`get`)."""
    return option(DEFAULT, help_text(), metavar="{" + ",".join(NAMES) + "}")


def fill(cfg) -> None:
    """Write set ``cfg.reading_set``'s values into ``cfg``'s override dicts where they are not given (idempotent)."""
    o = apply(cfg.reading_set, {key: getattr(cfg, key) for key in _GROUPS})
    for key, value in o.items():
        setattr(cfg, key, value)
