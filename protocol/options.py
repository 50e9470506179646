"""One definition per option: a dataclass field holds its name, type, default, bounds and help.

A config dataclass declares each option once with :func:`option`; everything else is made
from that declaration:

* :func:`add_options` adds the fields of a dataclass to an ``argparse`` parser (the flag is the
  field name with dashes, the help is the sentence and the default, shown once);
* :func:`check` enforces the bounds (``min``, ``above``, ``max``, ``below``, ``choices``, ``finite``), called
  from the dataclass's ``__post_init__``, so a config built in code is checked as one from the CLI;
* :func:`given` picks the fields a parsed command line set (for override dicts);
* :func:`to_argv` turns a config back into the arguments that parse to it (the launcher's child
  commands).

Adding an option is one line in its dataclass plus its use::

    boost_window: int = option(1000, "own transitions the Boosting window holds", min=1)

Nothing here imports torch or numpy: ``kth --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import math
import typing
from dataclasses import MISSING, Field, field, fields
from pathlib import Path
from typing import Any, Iterable

#: A field of this default must be given (an argparse ``required`` option).
REQUIRED = MISSING


def option(default: Any = REQUIRED, help: str = "", *, choices: Iterable | None = None, min: float | None = None,
           above: float | None = None, max: float | None = None, below: float | None = None, finite: bool = False,
           default_text: str | None = None,
           metavar: str | None = None, cli: bool = True, repeat: bool = False, factory: Any = None,
           parse: Any = None) -> Any:
    """A dataclass field that is also a command-line option.

    ``min``/``max`` are inclusive bounds, ``above``/``below`` exclusive ones, ``finite`` rejects inf
    and nan; ``default_text`` replaces the default in the help (e.g. "the scenario's"); ``cli=False``
    keeps a field out of the parsers (state, not an option); ``repeat`` makes a list option that may
    be given several times; ``factory`` is a ``default_factory``; ``parse`` turns the command-line text
    into the value (argparse ``type``) where the field's type does not say how.
    """
    meta = {"help": help, "choices": tuple(choices) if choices is not None else None, "min": min, "above": above,
            "max": max, "below": below, "finite": finite, "default_text": default_text, "metavar": metavar, "cli": cli,
            "repeat": repeat, "parse": parse}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def flag(name: str) -> str:
    """``--name-with-dashes`` of a field name."""
    return "--" + name.replace("_", "-")


def options_of(cls) -> list[Field]:
    """The fields of ``cls`` that are command-line options."""
    return [f for f in fields(cls) if f.metadata.get("cli")]


def _base_type(cls, f: Field) -> type:
    """int, float, str, bool, Path, dict or list of a field, without ``| None``."""
    hint = typing.get_type_hints(cls)[f.name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (list, dict):
        return typing.get_origin(hint)
    if args and typing.get_origin(hint) is not None:
        hint = args[0]
        if typing.get_origin(hint) in (list, dict):
            return typing.get_origin(hint)
    return hint


def _default(f: Field) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return REQUIRED


def _shown(value: Any) -> str:
    if isinstance(value, float):
        return repr(value) if value != int(value) or abs(value) >= 1e16 else f"{value:g}"
    return str(value)


def json_object(text: str) -> dict:
    """A JSON object from the command line (argparse type)."""
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value


def add_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls, *, only: Iterable[str] | None = None,
                exclude: Iterable[str] = (), suppress: bool = False) -> None:
    """Add the options of dataclass ``cls`` to ``parser``, each with its help and its default shown once.

    ``suppress``: an option not given is left out of the namespace (``argparse.SUPPRESS``), so that only
    what the user set becomes an override (see :func:`given`).
    """
    only = set(only) if only is not None else None
    for f in options_of(cls):
        if f.name in exclude or (only is not None and f.name not in only):
            continue
        meta, default, kind = f.metadata, _default(f), _base_type(cls, f)
        text = meta["help"]
        kw: dict[str, Any] = {"dest": f.name}
        if suppress:
            kw["default"] = argparse.SUPPRESS
        elif default is not REQUIRED:
            kw["default"] = default
        if kind is bool:
            name = flag(f.name) if not default else "--no-" + f.name.replace("_", "-")
            kw["action"] = "store_const"
            kw["const"] = not default
            parser.add_argument(name, help=text, **kw)
            continue
        if default is REQUIRED:
            kw["required"] = True
        else:
            shown = meta["default_text"] or ("none" if default is None else ",".join(map(str, default))
                                              if isinstance(default, list) else _shown(default))
            text = f"{text} (default: {shown})" if not meta["repeat"] else text
        if meta["choices"] is not None:  # shown here, checked by check(): a bad value is a one-line error
            kw["metavar"] = "{" + ",".join(map(str, meta["choices"])) + "}"
        if meta["metavar"] is not None:
            kw["metavar"] = meta["metavar"]
        if meta["parse"] is not None:
            kw["type"] = meta["parse"]
        elif meta["repeat"]:
            kw["action"] = "append"
            if not suppress:
                kw["default"] = []
            kw["type"] = str
        elif kind is dict:
            kw["type"] = json_object
            kw.setdefault("metavar", "JSON")
        elif kind in (int, float, str, Path):
            kw["type"] = kind
        parser.add_argument(flag(f.name), help=text.replace("%", "%%"), **kw)


def given(args: argparse.Namespace, cls) -> dict:
    """The options of ``cls`` present in ``args`` (with ``add_options(suppress=True)``: the ones the user set)."""
    return {f.name: getattr(args, f.name) for f in options_of(cls) if hasattr(args, f.name)}


def check(obj) -> None:
    """Raise ValueError (TypeError for a wrong type) naming the option of the first field outside its bounds."""
    for f in fields(obj):
        meta = f.metadata
        if not meta:
            continue
        value, name = getattr(obj, f.name), flag(f.name)
        if value is None or isinstance(value, (list, dict, Path)):
            continue
        if meta["choices"] is not None and value not in meta["choices"]:
            raise ValueError(f"{name} must be one of {', '.join(map(str, meta['choices']))}, got {value!r}")
        bounded = any(meta[k] is not None for k in ("min", "above", "max", "below")) or meta["finite"]
        if not bounded:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"{name} must be a number, got {value!r}")
        if meta["finite"] and not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
        if meta["min"] is not None and not value >= meta["min"]:
            raise ValueError(f"{name} must be >= {_shown(meta['min'])}, got {_shown(value)}")
        if meta["above"] is not None and not value > meta["above"]:
            raise ValueError(f"{name} must be > {_shown(meta['above'])}, got {_shown(value)}")
        if meta["max"] is not None and not value <= meta["max"]:
            raise ValueError(f"{name} must be <= {_shown(meta['max'])}, got {_shown(value)}")
        if meta["below"] is not None and not value < meta["below"]:
            raise ValueError(f"{name} must be < {_shown(meta['below'])}, got {_shown(value)}")


def to_argv(obj, exclude: Iterable[str] = ()) -> list[str]:
    """The command-line arguments that :func:`add_options` parses back into ``obj``'s options (defaults left out)."""
    cls, argv = type(obj), []
    for f in options_of(cls):
        if f.name in exclude:
            continue
        value, default = getattr(obj, f.name), _default(f)
        if value == default and default is not REQUIRED:
            continue
        if _base_type(cls, f) is bool:
            argv.append(flag(f.name) if not default else "--no-" + f.name.replace("_", "-"))
        elif f.metadata["repeat"]:
            for v in value:
                argv += [flag(f.name), str(v)]
        elif value is None:
            continue
        elif isinstance(value, dict):
            argv += [flag(f.name), json.dumps(value, sort_keys=True)]
        else:
            argv += [flag(f.name), repr(value) if isinstance(value, float) else str(value)]
    return argv
