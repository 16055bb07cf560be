"""``coworld-rl score``: score stored trajectories on a split (no planner, no model code).

    coworld-rl score --data DIR --split test --trajectories FILE.npz --out DIR [--name NAME]

``FILE.npz`` holds ``scene_ids (B,)`` (strings: the scenes' ids, or the opaque ids their
Observations carried) and ``trajectories`` of shape ``(B, T, 3)`` or
``(B, G, T, 3)``: T = 8 centre poses (x, y, heading) at 0.5 ... 4 s in each scene's ego frame.
Writes the files ``coworld-rl eval`` writes (``scenes.csv``, ``summary.json``, ``extras.json``,
``tables.md``, same writers). With G > 1 every candidate is a row (``scene_id#g``; the
bootstrap still clusters by episode) and ``scores.npz`` adds the ``(B, G)`` arrays of every
sub-metric.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from coworld_rl.config import cli
from coworld_rl.data import atomic_write_bytes, atomic_write_json, load_scenes
from coworld_rl.eval.evaluate import EXTRA_KEYS, SUMMARY_KEYS, SplitJobConfig, render_tables, summarize, write_csv
from coworld_rl.rewards import ScoringContext, metric_cache, score
from coworld_rl.sealed import public_id
from coworld_rl.types import T_PLAN


@dataclass
class ScoreConfig(SplitJobConfig):
    """``coworld-rl score`` options."""

    COMMAND: ClassVar[str] = "score"

    trajectories: str = ""
    """``.npz`` with ``scene_ids (B,)`` and ``trajectories (B, T, 3)`` or ``(B, G, T, 3)``."""
    out: str = "runs/score"
    name: str = ""
    """Row name in summary.json / tables.md (default: the npz file's stem)."""
    device: str = "cpu"
    """Scorer device (``cpu`` or ``cuda``)."""


def tiny() -> ScoreConfig:
    return ScoreConfig(data="data/tiny")


def full() -> ScoreConfig:
    return ScoreConfig(data="data/full", batch_size=128)


PRESETS = {"tiny": tiny, "full": full}


def read_trajectories(path: Path | str) -> tuple[list[str], np.ndarray]:
    """``(scene_ids, trajectories (B, G, T, 3) float64)`` from an npz, with one-line errors."""
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise SystemExit(f"score: --trajectories {str(path)!r} does not exist")
    if path.stat().st_size == 0:
        raise SystemExit(f"score: {path}: empty file (0 bytes), not an .npz")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic[:2] != b"PK":  # not a zip archive: never let numpy suggest unpickling it
        raise SystemExit(f"score: {path}: not an .npz archive (it starts with {magic!r}); write it with numpy.savez")
    try:
        with np.load(path, allow_pickle=False) as f:
            for key in ("scene_ids", "trajectories"):
                if key not in f.files:
                    raise SystemExit(f"score: {path}: missing array {key!r} (has {sorted(f.files)})")
            ids, traj = f["scene_ids"], f["trajectories"]
    except SystemExit:
        raise
    except ValueError:  # an object array inside (pickled data): refused, never unpickled
        raise SystemExit(
            f"score: {path}: holds an object array (pickled data), which is never loaded; "
            "store scene_ids as a string array and trajectories as floats"
        ) from None
    except (zipfile.BadZipFile, OSError, EOFError, KeyError) as e:
        raise SystemExit(f"score: {path}: unreadable .npz (truncated or corrupted): {type(e).__name__}: {e}") from None
    shape = traj.shape
    if ids.ndim != 1 or ids.dtype.kind not in "US":
        raise SystemExit(
            f"score: {path}: scene_ids must be a 1-D string array, got shape {ids.shape} dtype {ids.dtype}"
        )
    if traj.ndim == 3:
        traj = traj[:, None]
    if traj.ndim != 4 or traj.shape[-1] != 3 or traj.shape[2] != T_PLAN or traj.shape[1] < 1:
        raise SystemExit(
            f"score: {path}: trajectories must have shape (B, {T_PLAN}, 3) or (B, G, {T_PLAN}, 3), got {shape}"
        )
    if len(ids) == 0 or traj.shape[0] == 0:
        raise SystemExit(f"score: {path}: holds no trajectories (scene_ids has {len(ids)} entries)")
    if traj.shape[0] != len(ids):
        raise SystemExit(f"score: {path}: {len(ids)} scene_ids but {traj.shape[0]} trajectories")
    if traj.dtype.kind not in "fiu":
        raise SystemExit(f"score: {path}: trajectories must be numeric, got dtype {traj.dtype}")
    bad = ~np.isfinite(traj)
    if bad.any():
        i = np.argwhere(bad)[0]
        raise SystemExit(f"score: {path}: trajectories hold NaN/inf (scene {ids[i[0]]!r}, index {i.tolist()})")
    ids = [str(s) for s in ids]
    dup = sorted({s for s in ids if ids.count(s) > 1})
    if dup:
        raise SystemExit(f"score: {path}: scene_ids repeat: {dup[:3]}")
    return ids, traj.astype(np.float64)


def run(cfg: ScoreConfig) -> dict:
    """Score the stored trajectories; returns the summary dict."""
    ids, traj = read_trajectories(cfg.trajectories)
    by_id = {s.scene_id: s for s in load_scenes(cfg.data, cfg.split, subset="all")}
    by_id.update({public_id(k): s for k, s in list(by_id.items())})  # the opaque ids planners saw work too
    missing = [s for s in ids if s not in by_id]
    if missing:
        raise SystemExit(
            f"score: scene id {missing[0]!r} is not in {cfg.data} split {cfg.split!r} "
            f"({len(missing)} of {len(ids)} missing)"
        )
    scenes = [by_id[s] for s in ids]
    twice = sorted({s.scene_id for s in scenes if sum(t is s for t in scenes) > 1})
    if twice:
        raise SystemExit(f"score: {cfg.trajectories}: scenes listed twice (by id and by opaque id): {twice[:3]}")
    lacking = [i for i, s in enumerate(scenes) if math.isnan(s.reference_progress)]
    if lacking:
        print(f"score: {len(lacking)} scenes lack the metric cache; computing it now", file=sys.stderr)
        for i, s in zip(lacking, metric_cache([scenes[i] for i in lacking])):
            scenes[i] = s
    g = traj.shape[1]
    keys = SUMMARY_KEYS + EXTRA_KEYS
    arrays = {k: np.zeros((len(scenes), g)) for k in keys}
    rows = []
    for start in range(0, len(scenes), cfg.batch_size):
        chunk = scenes[start : start + cfg.batch_size]
        ctx = ScoringContext.from_scenes(chunk, device=cfg.device)
        res = score(ctx, torch.as_tensor(traj[start : start + len(chunk)], device=cfg.device))
        for k in keys:
            arrays[k][start : start + len(chunk)] = res[k].detach().cpu().numpy()
    for i, s in enumerate(scenes):
        for j in range(g):
            row = {
                "scene_id": s.scene_id if g == 1 else f"{s.scene_id}#{j}",
                "scenario": s.scenario,
                "variant": s.variant,
                "seed": int(s.seed),
            }
            row.update({k: float(arrays[k][i, j]) for k in keys})
            rows.append(row)
    name = cfg.name or Path(cfg.trajectories).stem
    summary, extras = summarize(rows, name, cfg.split)
    summary["candidates_per_scene"] = g
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "scenes.csv", rows)
    atomic_write_json(out / "summary.json", summary)
    atomic_write_json(out / "extras.json", extras)
    if g > 1:
        import io

        buf = io.BytesIO()
        np.savez(buf, scene_ids=np.array(ids), **arrays)
        atomic_write_bytes(out / "scores.npz", buf.getvalue())
    text = render_tables(summary, extras, name, "listed scenes")
    atomic_write_bytes(out / "tables.md", text.encode())
    print(text)
    return summary


def main(argv: list[str] | None = None) -> int:
    cfg = cli(PRESETS, argv, prog="coworld-rl score", description=__doc__.split("\n\n")[0])
    if not cfg.trajectories:
        raise SystemExit("score: --trajectories FILE.npz is required")
    run(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
