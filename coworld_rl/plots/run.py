"""``coworld-rl plot RUN_DIR``: regenerate every figure of a run folder into ``RUN_DIR/plots/``.

* ``curves_<stage>.png`` — training curves of every stage folder with a ``metrics.jsonl``
  (losses and held-out metrics; for RL the reward and sub-metrics per iteration);
* ``bev_<family>.png`` — bird's-eye views of a few test scenes per scenario family: lanes, agents
  with their future boxes, the ground truth, the w/o RL (Stage 3) and w/ RL plans and the G RL
  samples drawn faint (needs ``RUN_DIR/stage3`` and ``RUN_DIR/rl``; either alone is drawn too);
* ``results.png`` — sub-metrics per row of the results table (``RUN_DIR/eval/*/summary.json``);
* ``world_model/`` — the strips of ``coworld-rl generate`` for the Stage 1 world model.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from coworld_rl.config import cli, replace_fields
from coworld_rl.data import collate, load_scenes, resolve_subset
from coworld_rl.eval.tables import results_table
from coworld_rl.models.registry import planner_from_checkpoint
from coworld_rl.plots.bars import metric_bars
from coworld_rl.plots.bev import bev_grid, pick_scenes
from coworld_rl.plots.curves import training_curves
from coworld_rl.pretrain import generate
from coworld_rl.rewards import ScoringContext, score
from coworld_rl.rl.policy import FlowSDEPolicy, SDEConfig
from coworld_rl.types import SCENARIO_FAMILIES

STAGES = ("vae", "stage1", "teachers", "stage2", "stage3", "rl")


@dataclass
class PlotConfig:
    """``coworld-rl plot RUN_DIR``."""

    run: Path = Path("runs/tiny")
    """Run folder (the positional RUN_DIR)."""
    data: Path | None = None
    """Scene data (default: the folder the run's RL or Stage 3 config names)."""
    per_family: int = 2
    """Test scenes per scenario family in the bird's-eye views."""
    samples: int = 8
    """RL samples (G) drawn faint per scene."""
    strips: bool = True
    """Draw the world model's strips (``coworld-rl generate``, 4 scenes)."""
    device: str = "cpu"
    """Torch device for the planners."""

    def __post_init__(self) -> None:
        self.run = Path(self.run)
        if self.per_family < 1 or self.samples < 0:
            raise ValueError(
                f"PlotConfig: per_family must be >= 1 and samples >= 0, got {self.per_family}, {self.samples}"
            )


PRESETS = {"tiny": PlotConfig, "full": PlotConfig}


def run_data_dir(run: Path) -> Path | None:
    """The data folder a run was trained on, from its RL or Stage 3 config."""
    for cfg_path, keys in (
        (run / "rl" / "config.json", ("data",)),
        (run / "stage3" / "config.json", ("stage3", "data")),
        (run / "stage3" / "checkpoint" / "config.json", ("stage3", "data")),
    ):
        try:
            d = json.loads(cfg_path.read_text())
            for k in keys:
                d = d[k]
            return Path(d)
        except (OSError, KeyError, TypeError, json.JSONDecodeError):
            continue
    return None


def plot_curves(run: Path) -> list[Path]:
    out = []
    for stage in STAGES:
        p = training_curves(run / stage, run / "plots" / f"curves_{stage}.png", stage)
        if p is not None:
            out.append(p)
    return out


def plot_results(run: Path) -> Path | None:
    _, found = results_table(run)
    if not found:
        return None
    return metric_bars(found, run / "plots" / "results.png", title=f"{run}: test sub-metrics per row")


@torch.no_grad()
def plot_bev(run: Path, data: Path, per_family: int = 2, samples: int = 8, device: str = "cpu") -> list[Path]:
    """One grid per scenario family: ground truth, w/o RL and w/ RL plans, G faint RL samples."""
    planners = {
        name: planner_from_checkpoint(run / folder, device)
        for name, folder in (("w/o RL", "stage3"), ("w/ RL", "rl"))
        if (run / folder / "checkpoint").exists()
    }
    if not planners:
        return []
    scenes = pick_scenes(load_scenes(data, "test", resolve_subset(data, "auto")), per_family)
    batch = collate(scenes)
    plans = {k: torch.as_tensor(p.plan(batch)).double() for k, p in planners.items()}
    ctx = ScoringContext.from_scenes(scenes)
    scores = {k: score(ctx, v[:, None])["pdms"][:, 0].numpy() for k, v in plans.items()}
    scores["ground truth"] = score(ctx, torch.stack([torch.from_numpy(s.future) for s in scenes]).double()[:, None])[
        "pdms"
    ][:, 0].numpy()
    group = None
    if samples and "w/ RL" in planners:
        group = rl_samples(planners["w/ RL"], batch, samples)
    out = []
    for fam in SCENARIO_FAMILIES:
        idx = [i for i, s in enumerate(scenes) if s.scenario == fam]
        if not idx:
            continue
        out.append(
            bev_grid(
                [scenes[i] for i in idx],
                run / "plots" / f"bev_{fam}.png",
                {k: v[idx].numpy() for k, v in plans.items()},
                None if group is None else group[idx],
                {k: v[idx] for k, v in scores.items()},
                title=f"{fam}: test scenes ({run})",
            )
        )
    return out


def rl_samples(planner, batch, group: int, seed: int = 0) -> np.ndarray | None:
    """``(B, G, T, 3)`` SDE samples of the RL planner (the policy it was trained as), or None if unavailable."""
    try:
        policy = FlowSDEPolicy(planner, SDEConfig(steps=planner.steps))
        traj = policy.sample(planner.features(batch), group, torch.Generator().manual_seed(seed))[0]
        return traj.double().cpu().numpy()
    except Exception as e:  # the policy API is the RL engineer's; a plot must not fail the job
        print(f"plot: no RL samples drawn ({type(e).__name__}: {e})", file=sys.stderr)
        return None


def plot_strips(run: Path, data: Path, device: str = "cpu") -> Path | None:
    if not (run / "stage1" / "checkpoint").exists():
        return None
    out = run / "plots" / "world_model"
    values = {"ckpt": str(run / "stage1"), "data": str(data), "out": str(out), "n_scenes": 4, "device": device}
    generate.run(replace_fields(generate.PRESETS["tiny"](), values))
    return out


def run_plots(cfg: PlotConfig) -> list[Path]:
    """Draw every figure of ``cfg.run`` that its folders allow; returns the files (and folders) made."""
    run = cfg.run
    if not run.is_dir():
        raise SystemExit(f"plot: {run} is not a run folder")
    data = cfg.data or run_data_dir(run)
    made = plot_curves(run)
    p = plot_results(run)
    made += [p] if p else []
    if data is not None and Path(data).is_dir():
        made += plot_bev(run, Path(data), cfg.per_family, cfg.samples, cfg.device)
        if cfg.strips:
            p = plot_strips(run, Path(data), cfg.device)
            made += [p] if p else []
    else:
        print(f"plot: no data folder for {run} (pass --data); bird's-eye views and strips skipped", file=sys.stderr)
    for p in made:
        print(f"plot: wrote {p}")
    return made


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and not args[0].startswith("-"):
        args = ["--run", args[0]] + args[1:]
    cfg = cli(PRESETS, args, prog="coworld-rl plot RUN_DIR", description=__doc__.split("\n\n")[0])
    run_plots(cfg)
    return 0


run = run_plots
"""The job's ``run(cfg)``: :func:`run_plots`."""
