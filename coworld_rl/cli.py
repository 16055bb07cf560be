"""The ``coworld-rl`` command line.

Each subcommand lives in the module that owns it; this file only maps names to
``module:function`` (imported lazily, so ``coworld-rl collect`` never imports the models).
Every target is ``main(argv: list[str]) -> int | None`` and parses its own dataclass config.

Errors: the library's own (bad checkpoint, bad shard, a refused resume, a diverged run) and
``OSError`` / ``ValueError`` from bad input print ONE line naming the file, field or flag and exit
with status 2; ``--debug`` (anywhere on the line) shows the full traceback instead.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("coworld_rl.envs.collect:main", "collect highway-env scenes into shards (+ the scene filter)"),
    "eval": ("coworld_rl.eval.evaluate:main", "score a planner on a split: per-scene CSV, summary.json, PDMS tables"),
    "score": ("coworld_rl.eval.score:main", "score stored trajectories (npz: scene_ids, trajectories) like eval"),
    "check-centreline": ("coworld_rl.rewards.centerline:main", "check every scene's centreline in a collection"),
    "pretrain vae": ("coworld_rl.pretrain.vae:main", "train the Wan video VAE on scene frames (Stage 1a)"),
    "pretrain stage1": ("coworld_rl.pretrain.stage1:main", "train the action-conditioned world model (Stage 1)"),
    "pretrain teachers": ("coworld_rl.pretrain.teachers:main", "train the frozen JEPA and geometry teachers"),
    "pretrain stage2": ("coworld_rl.pretrain.stage2:main", "train the expert-token VLM (Stage 2)"),
    "pretrain stage3": ("coworld_rl.pretrain.stage3:main", "train the HMEF diffusion planner (Stage 3)"),
    "generate": ("coworld_rl.pretrain.generate:main", "world-model strips and GIFs for test scenes"),
    "rl": ("coworld_rl.rl.train:main", "RL fine-tuning of the HMEF denoising chain"),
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
    name = args[0]
    if name in ("pretrain", "baseline"):
        if len(args) < 2 or args[1].startswith("-"):
            print(_usage())
            return 2
        name = f"{name} {args[1]}"
        rest = args[2:]
    else:
        rest = args[1:]
    if "--tensorboard" in rest:  # opt-in for every training command: MetricsLogger reads it (coworld_rl.runlog)
        import os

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
    from coworld_rl.checkpoint import CheckpointError
    from coworld_rl.trainer import TrainingDiverged
    from coworld_rl.types import SceneValidationError

    return (CheckpointError, SceneValidationError, TrainingDiverged, OSError, ValueError)


if __name__ == "__main__":
    raise SystemExit(main())
