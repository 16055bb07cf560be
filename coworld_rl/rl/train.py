"""Deprecated module name: the open-loop GRPO job lives in :mod:`coworld_rl.rl.grpo`. Kept so that
older imports keep working; ``main`` still reads ``--mode open-loop|closed-loop``."""

import sys

from coworld_rl.rl.grpo import *  # noqa: F403
from coworld_rl.rl.grpo import (  # noqa: F401  (the names older code imported from here)
    EVAL_SPLITS,
    PRESETS,
    RESUME_MAY_DIFFER,
    GRPOConfig,
    RLConfig,
    Rollouts,
    evaluate,
    full,
    make_learner,
    make_rollouts,
    result_tables,
    rollout_stats,
    run,
    split_scenes,
    tiny,
    train_on_batch,
    update,
)


def main(argv: list[str] | None = None) -> int:
    """``coworld-rl rl [--mode open-loop|closed-loop] ...`` (the old spelling of ``rl grpo`` / ``rl ppo``)."""
    # why: start-up time and layering: the CLI maps the old spelling and imports the job it names
    from coworld_rl.cli import job_module, resolve

    name, rest = resolve(["rl", *(sys.argv[1:] if argv is None else argv)])
    return job_module(name).main(rest)
