"""The ``coworld-rl`` command line.

Each subcommand lives in the module that owns it; this file only maps names to
``module:function`` (imported lazily, so ``coworld-rl collect`` never imports the models).
Every target is ``main(argv: list[str]) -> int | None``: it parses its own dataclass config
(``XConfig``, with tyro, :func:`coworld_rl.config.cli`) and calls the job's ``run(cfg)``.

Jobs with variants are two words: ``rl grpo`` / ``rl ppo``, ``eval open-loop`` / ``eval closed-loop``,
``pretrain STAGE``, ``baseline sb3``. The older spellings stay as aliases (:func:`resolve`):
``rl`` alone or ``rl --mode open-loop`` is ``rl grpo``, ``rl --mode closed-loop`` is ``rl ppo``;
``eval`` alone is ``eval open-loop``, ``eval --closed-loop`` is ``eval closed-loop``.

Errors: the library's own (bad checkpoint, bad shard, a refused resume, a diverged run) and
``OSError`` / ``ValueError`` from bad input print ONE line naming the file, field or flag and exit
with status 2; ``--debug`` (anywhere on the line) shows the full traceback instead.
"""

from __future__ import annotations

import importlib
import os
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("coworld_rl.envs.collect:main", "collect highway-env scenes into shards (+ the scene filter)"),
    "eval open-loop": (
        "coworld_rl.eval.evaluate:main",
        "score a planner on a split: per-scene CSV, summary.json, PDMS tables (alias: eval)",
    ),
    "eval closed-loop": (
        "coworld_rl.eval.closed_loop:main",
        "drive planners in PlanningEnv on held-out seeds: CL score table (alias: eval --closed-loop)",
    ),
    "score": ("coworld_rl.eval.score:main", "score stored trajectories (npz: scene_ids, trajectories) like eval"),
    "check-centreline": ("coworld_rl.rewards.centerline:main", "check every scene's centreline in a collection"),
    "pretrain vae": ("coworld_rl.pretrain.vae:main", "train the Wan video VAE on scene frames (Stage 1a)"),
    "pretrain stage1": ("coworld_rl.pretrain.stage1:main", "train the action-conditioned world model (Stage 1)"),
    "pretrain teachers": ("coworld_rl.pretrain.teachers:main", "train the frozen JEPA and geometry teachers"),
    "pretrain stage2": ("coworld_rl.pretrain.stage2:main", "train the expert-token VLM (Stage 2)"),
    "pretrain stage3": ("coworld_rl.pretrain.stage3:main", "train the HMEF diffusion planner (Stage 3)"),
    "generate": ("coworld_rl.pretrain.generate:main", "world-model strips and GIFs for test scenes"),
    "rl grpo": (
        "coworld_rl.rl.grpo:main",
        "open-loop RL of the HMEF denoising chain, GRPO on cached scenes (alias: rl, rl --mode open-loop)",
    ),
    "rl ppo": (
        "coworld_rl.rl.ppo:main",
        "closed-loop RL of the HMEF denoising chain, PPO in PlanningEnv (alias: rl --mode closed-loop)",
    ),
    "rl-report": ("coworld_rl.rl.report:main", "w/o vs w/ RL over RL seeds, with a paired episode-clustered bootstrap"),
    "baseline sb3": ("coworld_rl.baselines.sb3:main", "stable-baselines3 PPO/SAC baseline trained in PlanningEnv"),
    "quickstart": ("coworld_rl.quickstart:main", "the whole pipeline on a preset, ending in a PDMS table"),
    "sweep": (
        "coworld_rl.workflows.sweep:main",
        "reward-ablation sweep: RL for every reward variant x seed, table + plot",
    ),
    "ablate": (
        "coworld_rl.workflows.ablate:main",
        "the paper's ablations (experts|planner|steps|seeds) with seeds and intervals",
    ),
    "plot": ("coworld_rl.plots.run:main", "regenerate a run folder's PNGs (curves, bird's-eye views, bars, strips)"),
}


def _usage() -> str:
    width = max(len(k) for k in COMMANDS)
    rows = "\n".join(f"  {name:<{width}}  {doc}" for name, (_, doc) in COMMANDS.items())
    return (
        f"usage: coworld-rl COMMAND [--preset tiny|full] [--tensorboard] [options]\n\ncommands:\n{rows}\n\n"
        "`coworld-rl COMMAND --help` lists a command's options; --tensorboard also logs to RUN/<stage>/tensorboard."
    )


GROUPS = ("pretrain", "baseline", "rl", "eval")
"""First words that take a second one (``rl grpo``)."""
SUBCOMMAND_ALIASES = {
    "rl": {"open-loop": "grpo", "closed-loop": "ppo"},
    "eval": {},
}
"""Older second words, by group (``rl open-loop`` is ``rl grpo``)."""
DEFAULT_SUBCOMMAND = {"rl": "grpo", "eval": "open-loop"}
"""The job a group's first word alone runs (the old ``coworld-rl rl`` and ``coworld-rl eval``)."""


def resolve(args: list[str]) -> tuple[str, list[str]]:
    """``(command, its arguments)`` of a command line, the old spellings mapped to the new names:
    ``rl [--mode open-loop|closed-loop]`` -> ``rl grpo|ppo``, ``eval [--closed-loop]`` -> ``eval
    open-loop|closed-loop``. An unknown name is returned as it is (:func:`main` reports it)."""
    name, rest = args[0], list(args[1:])
    if name not in GROUPS:
        return name, rest
    sub = None
    if rest and not rest[0].startswith("-"):
        sub, rest = rest[0], rest[1:]
        sub = SUBCOMMAND_ALIASES.get(name, {}).get(sub, sub)
    if name == "rl":
        for i, a in enumerate(rest):  # the old --mode flag (coworld_rl.rl.train before the split)
            if a == "--mode" and i + 1 < len(rest) or a.startswith("--mode="):
                mode = rest[i + 1] if a == "--mode" else a.split("=", 1)[1]
                del rest[i : i + (2 if a == "--mode" else 1)]
                if mode not in SUBCOMMAND_ALIASES["rl"]:
                    raise SystemExit(f"coworld-rl rl: --mode must be 'open-loop' or 'closed-loop', got {mode!r}")
                if sub is not None and sub != SUBCOMMAND_ALIASES["rl"][mode]:
                    raise SystemExit(f"coworld-rl rl {sub}: --mode {mode} names the other job")
                sub = SUBCOMMAND_ALIASES["rl"][mode]
                break
    if name == "eval" and "--closed-loop" in rest:  # the old flag of the closed-loop evaluation
        rest = [a for a in rest if a != "--closed-loop"]
        if sub not in (None, "closed-loop"):
            raise SystemExit(f"coworld-rl eval {sub}: --closed-loop names the other job")
        sub = "closed-loop"
    if sub is None:
        sub = DEFAULT_SUBCOMMAND.get(name)
        if sub is None:
            raise SystemExit(f"coworld-rl {name}: name the job, one of {_jobs_of(name)}\n\n{_usage()}")
    return f"{name} {sub}", rest


def _jobs_of(group: str) -> list[str]:
    return [k.split(" ", 1)[1] for k in COMMANDS if k.startswith(group + " ")]


def job_module(name: str):
    """The module of a command (imported now)."""
    return importlib.import_module(COMMANDS[name][0].split(":")[0])


def parse(argv: list[str]):
    """The config a command line would run, without running it: ``(command, config)``. For jobs whose
    module has ``parse(argv)`` (the RL and eval jobs); the old spellings give the same config."""
    name, rest = resolve(list(argv))
    if name not in COMMANDS:
        raise SystemExit(f"coworld-rl: unknown command {name!r}")
    return name, job_module(name).parse(rest)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    debug = "--debug" in args  # full tracebacks
    args = [a for a in args if a != "--debug"]
    if not args:
        print(_usage())
        return 0
    if args[0] in GROUPS and args[0] not in DEFAULT_SUBCOMMAND and (len(args) < 2 or args[1].startswith("-")):
        print(_usage())
        return 2
    name, rest = resolve(args)
    if "--tensorboard" in rest:  # opt-in for every training command: MetricsLogger reads it (coworld_rl.runlog)
        rest = [a for a in rest if a != "--tensorboard"]
        os.environ["COWORLD_TENSORBOARD"] = "1"
    if name not in COMMANDS:
        print(f"coworld-rl: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    target, _ = COMMANDS[name]
    module_name, func_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name and module_name.startswith(e.name):
            print(
                f"coworld-rl: command {name!r} is not available in this version ({module_name} missing)",
                file=sys.stderr,
            )
            return 2
        raise
    if debug:
        return int(getattr(module, func_name)(rest) or 0)
    try:
        result = getattr(module, func_name)(rest)
    except KeyboardInterrupt:
        print(f"coworld-rl {name}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if not isinstance(e, _expected_errors()):
            raise  # a bug: keep the traceback
        print(f"coworld-rl {name}: {one_line(e)}", file=sys.stderr)
        return 2
    return int(result or 0)


def one_line(e: BaseException) -> str:
    """The error as one line; an OSError names its file (``ENOSPC``, a missing path, ...)."""
    text = str(e) or type(e).__name__
    if isinstance(e, OSError) and e.filename:
        msg = e.strerror or text
        text = msg if str(e.filename) in msg else f"{e.filename}: {msg}"
    return " ".join(text.split())


def _expected_errors() -> tuple[type[BaseException], ...]:
    """The library's own errors plus OSError / ValueError (bad input): one line, no traceback."""
    # why: start-up time: checkpoint and trainer import torch, which `coworld-rl --help` does not need
    from coworld_rl.checkpoint import CheckpointError
    from coworld_rl.trainer import TrainingDiverged
    from coworld_rl.types import SceneValidationError

    return (CheckpointError, SceneValidationError, TrainingDiverged, OSError, ValueError)


if __name__ == "__main__":
    raise SystemExit(main())
