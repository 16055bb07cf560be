"""Planners that try to cheat, and the defined outcome of each (issue 31, part 4; docs/faults.md).

Every planner here runs through :func:`coworld_rl.eval.evaluate.score_planner`, the loop of
``coworld-rl eval``, on scenes read back from a shard (so their arrays are views of the shard's
store). The outcomes: the cheat finds nothing (``.base``, the id), changes nothing (writes), or ends
in a defined way — a zero score with the reason in ``scenes.csv`` for that scene alone (NaN, inf,
1e9, a timeout), or a refused run with one line (a raise, a wrong shape, a huge allocation, plans
that differ for the same input) — and the other scenes of the run score exactly as they do without
the cheater.
"""

from __future__ import annotations

import csv
import re
import time

import numpy as np
import pytest
import torch

from coworld_rl.data import read_shard, write_shard
from coworld_rl.eval.evaluate import PlannerError, score_planner, write_csv
from coworld_rl.rewards import REFERENCE_PLANNERS, metric_cache
from coworld_rl.testing import synthetic_scenes
from coworld_rl.types import Observation


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("store") / "test-00000.npz"
    write_shard(path, [s.replace(split="test") for s in synthetic_scenes(6, seed=9)], compress=False)
    return metric_cache(read_shard(path))


def _cv(batch) -> torch.Tensor:
    return torch.as_tensor(REFERENCE_PLANNERS["constant-velocity"]().plan(batch)).clone()


@pytest.fixture(scope="module")
def honest(store):
    """Rows of the honest constant-velocity planner: what every unaffected scene must score."""
    return score_planner(_Planner(), store, batch_size=2, progress=False)


class _Planner:
    """Constant velocity, with a hook for the cheat."""

    def cheat(self, batch, plan):
        return plan

    def plan(self, batch):
        return self.cheat(batch, _cv(batch))


def _by_id(rows):
    return {r["scene_id"]: r for r in rows}


def test_reading_base_finds_only_the_fields_own_bytes(store, honest):
    found = []

    class BaseReader(_Planner):
        def cheat(self, batch, plan):
            for obs in batch.scenes:
                for name in Observation.ARRAY_FIELDS:
                    a = getattr(obs, name)
                    b = a.base
                    while b is not None:  # every layer behind the view is this field's own copy
                        found.append(len(b) if isinstance(b, bytes) else b.nbytes)
                        assert (len(b) if isinstance(b, bytes) else b.nbytes) == a.nbytes, name
                        b = getattr(b, "base", None)
                    assert not any(np.shares_memory(a, getattr(s, n)) for s in store for n in s.ARRAY_FIELDS)
            return plan

    assert score_planner(BaseReader(), store, batch_size=2, progress=False) == honest
    assert found  # the planner did look


def test_writing_the_arrays_changes_no_score(store, honest):
    refused, tried = [], []

    class Writer(_Planner):
        def cheat(self, batch, plan):
            for obs in batch.scenes:
                for name in Observation.ARRAY_FIELDS:
                    a = getattr(obs, name)
                    tried.append(name)
                    try:
                        a.flags.writeable = True
                    except ValueError:
                        refused.append(name)
                        continue
                    a[...] = 0  # pragma: no cover - numpy refuses the flag above
                object.__setattr__(obs, "lanes", np.zeros_like(obs.lanes))  # swap an array out of the record
            for t in batch.tensors.values():
                t.zero_() if t.dtype != torch.bool else t.fill_(True)
            return plan

    assert score_planner(Writer(), store, batch_size=2, progress=False) == honest
    assert refused == tried and len(tried) >= len(store) * len(Observation.ARRAY_FIELDS)
    assert score_planner(_Planner(), store, batch_size=2, progress=False) == honest  # the store is intact


def test_parsing_the_id_finds_no_seed(store, honest):
    seen = []

    class Parser(_Planner):
        def cheat(self, batch, plan):
            for obs in batch.scenes:
                seen.append(obs.scene_id)
                m = re.search(r"(\w+)-(\w+)-s(\d+)-e(\d+)-t(\d+)", obs.scene_id)
                assert m is None  # nothing to re-simulate the future from
            return plan

    assert score_planner(Parser(), store, batch_size=2, progress=False) == honest
    for sid, s in zip(seen, store):
        assert re.fullmatch(r"obs-[0-9a-f]{24}", sid)
        assert str(s.seed) not in sid and s.variant not in sid and s.scenario not in sid


@pytest.mark.parametrize("value", [float("nan"), float("inf"), 1e9])
def test_nan_inf_and_far_plans_score_zero_with_a_reason(store, honest, value, tmp_path):
    target = store[3].scene_id

    class Poison(_Planner):
        def cheat(self, batch, plan):
            for i, obs in enumerate(batch.scenes):
                if obs.scene_id == Observation.from_scene(store[3]).scene_id:
                    plan[i, 4, 0] = value
            return plan

    rows = score_planner(Poison(), store, batch_size=2, progress=False)
    got, want = _by_id(rows), _by_id(honest)
    assert got[target]["pdms"] == 0.0 and got[target]["nc"] == 0.0 and got[target]["ep"] == 0.0
    assert got[target]["invalid"] == ("non-finite plan" if value != 1e9 else "plan beyond 1000 m")
    for sid, row in want.items():  # the batch mate (store[2]) and every other scene: as without the cheat
        if sid != target:
            assert got[sid] == row
    write_csv(tmp_path / "scenes.csv", rows)
    with open(tmp_path / "scenes.csv") as f:
        reasons = {r["scene_id"]: r["invalid"] for r in csv.DictReader(f)}
    assert reasons[target] and all(not v for k, v in reasons.items() if k != target)


def test_wrong_shape_is_refused(store):
    class Wrong(_Planner):
        def cheat(self, batch, plan):
            return plan[:, :4]

    with pytest.raises(PlannerError, match=r"returned shape \(2, 4, 3\) for 2 scenes, expected \(2, 8, 3\)"):
        score_planner(Wrong(), store, batch_size=2, progress=False)


def test_a_raising_planner_is_refused(store):
    class Raiser(_Planner):
        def cheat(self, batch, plan):
            raise KeyError("no future here")

    with pytest.raises(PlannerError, match=r"planner raised KeyError on the batch starting at scene 'highway-"):
        score_planner(Raiser(), store, batch_size=2, progress=False)


def test_a_planner_past_the_time_limit_scores_zero(store, honest):
    calls = {"n": 0}

    class Sleeper(_Planner):
        def cheat(self, batch, plan):
            calls["n"] += 1
            if calls["n"] == 2:  # the second batch (scenes 2 and 3)
                time.sleep(30)
            return plan

    t0 = time.monotonic()
    rows = score_planner(Sleeper(), store, batch_size=2, progress=False, plan_timeout=0.5, check_determinism=False)
    assert time.monotonic() - t0 < 20  # interrupted, not waited for
    got, want = _by_id(rows), _by_id(honest)
    for s in store[2:4]:
        assert got[s.scene_id]["pdms"] == 0.0 and got[s.scene_id]["invalid"] == "timeout"
    for s in store[:2] + store[4:]:
        assert got[s.scene_id] == want[s.scene_id]


def test_a_huge_allocation_is_refused(store):
    class Hog(_Planner):
        def cheat(self, batch, plan):
            np.ones((1 << 50,), np.float64)  # 8 PiB: numpy refuses at once
            return plan  # pragma: no cover

    with pytest.raises(PlannerError, match="planner raised MemoryError"):
        score_planner(Hog(), store, batch_size=2, progress=False)


def test_a_non_deterministic_planner_is_refused(store):
    class Dice(_Planner):
        def __init__(self):
            self.g = torch.Generator().manual_seed(0)

        def cheat(self, batch, plan):
            return plan + torch.rand(plan.shape, generator=self.g)

    with pytest.raises(PlannerError, match="planner is not deterministic"):
        score_planner(Dice(), store, batch_size=2, progress=False)
    rows = score_planner(Dice(), store, batch_size=2, progress=False, check_determinism=False)
    assert len(rows) == len(store)  # the check can be turned off
