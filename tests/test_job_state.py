"""The RL jobs' shared resume helpers: ``trainer.job_trainer_state`` / ``restore_rng`` (every RNG, the
jobs' own generators, and the RNG entries older RL checkpoints wrote) and ``config.replace_fields``."""

import random
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

from coworld_rl.config import replace_fields
from coworld_rl.trainer import ConfigMismatch, job_trainer_state, restore_rng


def _draws(gen: torch.Generator) -> tuple:
    return (torch.rand(3).tolist(), torch.rand(2, generator=gen).tolist(), np.random.rand(2).tolist(), random.random())


def test_job_state_restores_every_rng_and_the_jobs_generators():
    gen = torch.Generator().manual_seed(5)
    optim = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(2))], lr=0.1)
    torch.manual_seed(1), np.random.seed(2), random.seed(3)
    state = job_trainer_state(optim, 7, {"actor": gen}, rng_env=torch.tensor([1]))
    expected = _draws(gen)
    torch.manual_seed(99), np.random.seed(99), random.seed(99), gen.manual_seed(99)
    restore_rng(state, {"actor": gen}, "trainer.pt")
    assert _draws(gen) == expected
    assert int(state["iteration"]) == 7 and "optim" in state and "rng_env" in state
    with pytest.raises(ConfigMismatch, match="generators"):
        restore_rng(state, {"other": gen}, "trainer.pt")


def test_older_rl_checkpoints_still_resume():
    gen = torch.Generator().manual_seed(5)
    torch.manual_seed(1)
    grpo_old = {"rng_torch": torch.get_rng_state(), "rng_actor": gen.get_state()}  # open loop before the helper
    np_state = np.random.get_state()
    ppo_old = {  # closed loop before the helper
        "rng": {
            "torch": torch.get_rng_state(),
            "python": list(random.getstate()[1]),
            "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "numpy_pos": int(np_state[2]),
        },
        "generator": gen.get_state(),
    }
    expected = (torch.rand(3).tolist(), torch.rand(2, generator=gen).tolist(), np.random.rand(2).tolist())
    for state, name in ((grpo_old, "actor"), (ppo_old, "generator")):
        torch.manual_seed(99), gen.manual_seed(99)
        np.random.set_state(np_state)
        restore_rng(state, {name: gen}, "trainer.pt")
        got = (torch.rand(3).tolist(), torch.rand(2, generator=gen).tolist(), np.random.rand(2).tolist())
        assert got == expected
    with pytest.raises(ConfigMismatch, match="no RNG state"):
        restore_rng({}, {}, "trainer.pt")


@dataclass
class _Inner:
    seed: int = 0
    where: Path | None = None


@dataclass
class _Outer:
    data: Path = Path("a")
    name: str = "x"
    inner: _Inner = field(default_factory=_Inner)


def test_replace_fields_sets_nested_fields_and_makes_paths_as_the_cli_would():
    base = _Outer()
    out = replace_fields(base, {"data": "d/e", "inner.seed": 3, "inner.where": "w", "name": "y"})
    assert out == _Outer(Path("d/e"), "y", _Inner(3, Path("w")))
    assert base == _Outer()  # a copy
    with pytest.raises(ValueError, match="_Inner has no field 'sed'"):
        replace_fields(base, {"inner.sed": 1})
