"""Config helpers shared by every entry point (DESIGN §7).

Each entry point owns one dataclass (fields documented by docstrings, validated in
``__post_init__``) and a dict of presets, plain functions such as ``tiny()`` and ``full()``.
:func:`cli` turns them into a command line: ``--preset NAME`` picks the defaults, every field can
then be overridden (tyro generates the flags from the dataclass).
"""

from __future__ import annotations

import math
import random
import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np

from coworld_rl.integrity import check_device, flag_name, nonfinite_fields

C = TypeVar("C")


def cli(
    presets: dict[str, Callable[[], C]],
    argv: Sequence[str] | None = None,
    prog: str | None = None,
    description: str | None = None,
    default_preset: str = "tiny",
) -> C:
    """Parse ``--preset NAME`` plus field overrides into a config dataclass.

    The preset builds the defaults; ``tyro`` parses the remaining flags against them, so
    ``--help`` shows the preset's values.
    """
    import tyro

    args = list(sys.argv[1:] if argv is None else argv)
    name = default_preset
    for i, a in enumerate(args):
        if a == "--preset" and i + 1 < len(args):
            name = args[i + 1]
            del args[i : i + 2]
            break
        if a.startswith("--preset="):
            name = a.split("=", 1)[1]
            del args[i]
            break
    if name not in presets:
        raise SystemExit(f"{prog or 'coworld-rl'}: unknown --preset {name!r}; choose from {sorted(presets)}")
    default = presets[name]()
    desc = (description or "") + f"\n\nPreset: {name} (choose with --preset {{{','.join(presets)}}})."
    args = bool_values_to_flags(args, bool_flags(type(default)))
    cfg = tyro.cli(type(default), default=default, args=args, prog=prog, description=desc.strip())
    check_parsed(cfg, prog or "coworld-rl")
    return cfg


def check_parsed(cfg: object, prog: str = "coworld-rl") -> None:
    """What every command line refuses before any work starts, over every field of the (nested)
    config at once: a float that is NaN or inf (naming its flag), and a ``device`` this torch
    cannot use (:func:`coworld_rl.integrity.check_device`). Raises ``SystemExit`` with one line."""
    import dataclasses

    bad = nonfinite_fields(cfg)
    if bad:
        shown = ", ".join(f"{flag_name(k)} {v!r}" for k, v in bad)
        raise SystemExit(f"{prog}: {shown}: float options must be finite numbers (no NaN or inf)")

    def devices(node, prefix=""):
        for f in dataclasses.fields(node):
            v = getattr(node, f.name, None)
            if dataclasses.is_dataclass(v) and not isinstance(v, type):
                yield from devices(v, prefix + f.name + ".")
            elif f.name == "device" and isinstance(v, str):
                yield prefix + f.name, v

    if dataclasses.is_dataclass(cfg):
        for name, value in devices(cfg):
            try:
                check_device(value, flag_name(name))
            except ValueError as e:
                raise SystemExit(f"{prog}: {e}") from None


_TRUE, _FALSE = {"true", "1", "yes", "on"}, {"false", "0", "no", "off"}


def bool_flags(cls: type, prefix: str = "") -> set[str]:
    """The ``--flag`` names (``a.b-c`` form, nested dataclasses included) of ``cls``'s bool fields."""
    import dataclasses
    import typing

    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # an unresolvable annotation: no bool rewriting for this class
        return set()
    out: set[str] = set()
    for f in dataclasses.fields(cls):
        t, name = hints.get(f.name), prefix + f.name.replace("_", "-")
        if t is bool:
            out.add(name)
        elif isinstance(t, type) and dataclasses.is_dataclass(t):
            out |= bool_flags(t, name + ".")
    return out


def bool_values_to_flags(args: list[str], flags: set[str]) -> list[str]:
    """Accept ``--flag True|False`` (and ``=``) for bool fields as well as tyro's ``--flag`` /
    ``--no-flag``: ``--reward.use-dac False`` becomes ``--reward.no-use-dac``."""
    out, i = [], 0
    while i < len(args):
        a = args[i]
        name, eq, value = a[2:].partition("=") if a.startswith("--") else ("", "", "")
        key = name.replace("_", "-")
        if key in flags:
            if not eq and i + 1 < len(args) and args[i + 1].lower() in _TRUE | _FALSE:
                value, i = args[i + 1], i + 1
            elif eq and value.lower() not in _TRUE | _FALSE:
                raise SystemExit(f"--{name}: expected True or False, got {value!r}")
            if value.lower() in _FALSE:
                head, _, last = key.rpartition(".")
                a = f"--{head + '.' if head else ''}no-{last}"
            else:
                a = f"--{key}"
        out.append(a)
        i += 1
    return out


def apply_overrides(obj: C, text: str, where: str = "overrides", frozen: Sequence[str] = ()) -> C:
    """A copy of the dataclass ``obj`` with ``field=value`` overrides applied, e.g.
    ``"sde.noise_level=0.5, grpo.train_steps=3, lr=3e-4"`` (dots reach nested dataclasses, dashes
    read as underscores). Values are parsed as the field's current type (int, float, bool, str,
    path), never evaluated. ``frozen`` names fields that may not be overridden. An unknown field
    or a bad value raises ``ValueError`` naming ``where``, the field and the value."""
    import dataclasses
    from pathlib import Path

    def parse(old, value: str, name: str):
        if isinstance(old, bool):
            if value.lower() not in _TRUE | _FALSE:
                raise ValueError(f"{where}: {name} expects True or False, got {value!r}")
            return value.lower() in _TRUE
        if isinstance(old, (int, float)):
            try:
                out = type(old)(value)
            except ValueError:
                raise ValueError(f"{where}: {name} expects {type(old).__name__}, got {value!r}") from None
            if isinstance(out, float) and not math.isfinite(out):
                raise ValueError(f"{where}: {name} must be a finite number, got {value!r}")
            return out
        if isinstance(old, Path):
            return Path(value)
        if isinstance(old, str) or old is None:
            return value
        raise ValueError(f"{where}: {name} ({type(old).__name__}) cannot be set from text")

    def set_path(node, parts: list[str], value: str, name: str):
        if not dataclasses.is_dataclass(node) or parts[0] not in {f.name for f in dataclasses.fields(node)}:
            raise ValueError(f"{where}: {type(node).__name__} has no field {parts[0]!r} (in {name!r})")
        old = getattr(node, parts[0])
        new = set_path(old, parts[1:], value, name) if len(parts) > 1 else parse(old, value, name)
        return dataclasses.replace(node, **{parts[0]: new})

    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        name, eq, value = item.partition("=")
        name = name.strip().replace("-", "_")
        if not eq or not name:
            raise ValueError(f"{where}: expected field=value, got {item!r}")
        if name.split(".")[0] in frozen:
            raise ValueError(f"{where}: {name} is set by the job itself and cannot be overridden")
        obj = set_path(obj, name.split("."), value.strip(), name)
    return obj


def replace_fields(obj: C, values: dict[str, Any]) -> C:
    """A copy of the dataclass ``obj`` with ``values`` set, by field name (dots reach nested
    dataclasses: ``{"optim.seed": 1}``). A value given as text for a ``Path`` field becomes a Path, as
    the command line would make it; ``__post_init__`` runs again. How the workflows (quickstart,
    sweep, ablate) set up the jobs they run, instead of building argv lists."""
    import dataclasses
    import typing
    from pathlib import Path

    out = obj
    for name, value in values.items():
        head, _, rest = name.partition(".")
        if not dataclasses.is_dataclass(out) or head not in {f.name for f in dataclasses.fields(out)}:
            raise ValueError(f"replace_fields: {type(out).__name__} has no field {head!r} (in {name!r})")
        old = getattr(out, head)
        if rest:
            value = replace_fields(old, {rest: value})
        elif isinstance(value, str) and not isinstance(old, str):
            hint = typing.get_type_hints(type(out)).get(head)
            if hint is Path or Path in typing.get_args(hint):  # Path, Path | None
                value = Path(value)
        out = dataclasses.replace(out, **{head: value})
    return out


def parse_onto(default: C, argv: Sequence[str], prog: str | None = None) -> C:
    """``argv`` flags (e.g. a quickstart step's ``extra``) parsed as overrides of the config ``default``."""
    import tyro

    args = bool_values_to_flags(list(argv), bool_flags(type(default)))
    return tyro.cli(type(default), default=default, args=args, prog=prog)


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch."""
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
