"""Pieces the sweep and the ablations share: score a checkpoint on a split into per-scene rows,
and keep those rows beside the trial so a re-run skips finished work.

A finished trial is a folder with ``trial.json`` (``{"key": ..., "summary": ...}``) and
``scenes.csv`` (one row per scene, :func:`coworld_rl.eval.evaluate.write_csv`). The key is the
JSON of everything that defines the trial; a different key deletes the folder and re-runs it (a
folder without ``trial.json`` is an unfinished trial: it is left for the job to resume).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from coworld_rl.checkpoint import json_key
from coworld_rl.data import atomic_write_json, load_scenes, read_manifest, resolve_subset
from coworld_rl.eval.evaluate import score_planner, summarize, write_csv

trial_key = json_key
"""A trial's key (:func:`coworld_rl.checkpoint.json_key`)."""


@dataclass
class TableJobConfig:
    """Options every table of trained trials shares (``sweep``, ``ablate``): seeds, data, the
    scored split and the choice split, bootstrap, threads. ``SELECT_ON`` lists the allowed
    ``select_on`` values of the subclass."""

    SELECT_ON: ClassVar[tuple[str, ...]] = ("", "val", "test")

    seeds: int = 2
    """Training seeds per row (0 .. seeds-1)."""
    data: Path = Path("data/tiny")
    """Scene data directory."""
    out: Path = Path("runs/tiny/table")
    """Job folder (trials, tables, plots)."""
    split: str = "test"
    """Split the table scores."""
    select_on: str = "val"
    """Split on which the best row is chosen and reported (``""`` skips; skipped too when the data has no such
    split)."""
    eval_limit: int = 0
    """Score at most this many scenes per split (0 = all)."""
    bootstrap: int = 2000
    """Bootstrap replicates of the intervals."""
    threads: int = 1
    """torch threads of every trial."""

    def __post_init__(self) -> None:
        self.data, self.out = Path(self.data), Path(self.out)
        name = type(self).__name__
        if self.seeds < 1:
            raise ValueError(f"{name}.seeds must be >= 1, got {self.seeds}")
        if self.split not in ("val", "test") or self.select_on not in self.SELECT_ON:
            allowed = "|".join(v or "''" for v in self.SELECT_ON)
            raise ValueError(
                f"{name}: split must be val|test and select_on {allowed}, got {self.split!r}, {self.select_on!r}"
            )


def eval_scenes(data: Path | str, split: str, subset: str = "auto", limit: int = 0):
    """The scenes every row of a table is scored on (the same for every row: paired statistics)."""
    scenes = load_scenes(data, split, resolve_subset(data, subset), limit=limit or None)
    if not scenes:
        raise SystemExit(f"{data}: no scenes in split {split!r} subset {subset!r}")
    return scenes


def has_split(data: Path | str, split: str) -> bool:
    """Whether the data folder's manifest lists shards of ``split``."""
    return any(s.get("split") == split for s in read_manifest(Path(data))["shards"])


def pick_line(rows: dict[str, list[list[dict[str, Any]]]], split: str, metric: str = "pdms") -> str:
    """``Chosen on `split` (...): **best**`` from row name -> per-seed per-scene rows on that split."""
    means = {n: sum(sum(r[metric] for r in rs) / len(rs) for rs in runs) / len(runs) for n, runs in rows.items()}
    best = max(means, key=means.get)
    listed = ", ".join(f"{n} {100 * m:.1f}" for n, m in means.items())
    return f"Chosen on `{split}` (mean {metric.upper()} over seeds: {listed}): **{best}**.\n"


def score_rows(planner, scenes, batch_size: int = 64) -> list[dict[str, Any]]:
    """Per-scene rows (``scenes.csv`` dicts) of a planner object on ``scenes``."""
    was = getattr(planner, "training", False)
    if hasattr(planner, "eval"):
        planner.eval()
    rows = score_planner(planner, scenes, batch_size, progress=False)
    if hasattr(planner, "train"):
        planner.train(was)
    return rows


def read_rows(path: Path) -> list[dict[str, Any]]:
    with open(path) as f:
        return [
            {k: (v if k in ("scene_id", "scenario", "variant", "invalid") else float(v)) for k, v in r.items()}
            for r in csv.DictReader(f)
        ]


def finished(folder: Path, key: dict) -> list[dict[str, Any]] | None:
    """The stored rows when ``folder`` holds a finished trial with this key, else None."""
    try:
        meta = json.loads((folder / "trial.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if meta.get("key") != key or not (folder / "scenes.csv").is_file():
        return None
    return read_rows(folder / "scenes.csv")


def run_trial(folder: Path, key: dict, work: Callable[[], Sequence[dict[str, Any]]], split: str = "test") -> list[dict]:
    """Rows of a trial: stored ones when finished with the same key, else ``work()`` (then stored)."""
    rows = finished(folder, key)
    if rows is not None:
        print(f"  {folder}: finished, skipped", flush=True)
        return rows
    if (folder / "trial.json").is_file():  # finished with other settings: stale, start it afresh
        import shutil

        print(f"  {folder}: finished with other settings, re-running", flush=True)
        shutil.rmtree(folder)
    rows = list(work())
    folder.mkdir(parents=True, exist_ok=True)
    write_csv(folder / "scenes.csv", rows)
    summary, extras = summarize(rows, folder.name, split)
    atomic_write_json(folder / "trial.json", {"key": key, "summary": summary, "extras": extras})
    return read_rows(folder / "scenes.csv")  # the stored precision, as a re-run reads it
