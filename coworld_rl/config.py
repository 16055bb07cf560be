"""Config helpers shared by every entry point (DESIGN §7).

Each entry point owns one dataclass (fields documented by docstrings, validated in
``__post_init__``) and a dict of presets, plain functions such as ``tiny()`` and ``full()``.
:func:`cli` turns them into a command line: ``--preset NAME`` picks the defaults, every field can
then be overridden (tyro generates the flags from the dataclass).
"""

from __future__ import annotations

import random
import sys
from typing import Callable, Sequence, TypeVar

import numpy as np

C = TypeVar("C")


def cli(presets: dict[str, Callable[[], C]], argv: Sequence[str] | None = None, prog: str | None = None,
        description: str | None = None, default_preset: str = "tiny") -> C:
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
            del args[i:i + 2]
            break
        if a.startswith("--preset="):
            name = a.split("=", 1)[1]
            del args[i]
            break
    if name not in presets:
        raise SystemExit(f"{prog or 'coworld-rl'}: unknown --preset {name!r}; choose from {sorted(presets)}")
    default = presets[name]()
    desc = (description or "") + f"\n\nPreset: {name} (choose with --preset {{{','.join(presets)}}})."
    return tyro.cli(type(default), default=default, args=args, prog=prog, description=desc.strip())


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch."""
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
