"""``coworld-rl ablate TABLE``: the paper's ablations with training seeds and bootstrap intervals.

::

    coworld-rl ablate experts --seeds 2   # Table 4: six expert-token configurations, VLM only (Stage 2 x seeds)
    coworld-rl ablate planner --seeds 2   # Table 5: EgoT only vs Full experts  x  VLM only / VLM+AE / VLM+HMEF
    coworld-rl ablate steps   --seeds 2   # Table 6: 5 / 10 / 20 Euler denoising steps of HMEF (Stage 3 x seeds)
    coworld-rl ablate seeds   --seeds 2   # appendix: six inference seeds of each trained Stage 3

Every row is trained once per training seed (``--seeds N``: seeds 0..N-1, the optimiser's seed)
and scored on the same test scenes; the table gives mean ± std over the seeds and a 95 %
bootstrap interval over seeds and scenes (:mod:`coworld_rl.workflows.stats`), the paper's number
beside ours, and for each adjacent pair of rows whether the PDMS difference is outside its
interval. Where the table is a choice (which steps, which experts), the row PDMS on ``val`` is
reported and the row it picks is named; ``test`` only scores.

Trials live under ``OUT/<stage>/<name>-s<seed>`` and each scoring under ``.../eval-<split>-<row>``;
finished ones are skipped on re-run. Stage 2 runs read ``--teachers`` and ``--stage1``; the
``steps`` and ``seeds`` tables train Stage 3 on ``--stage2``. Table 5's VLM+AE row trains Stage 3
with ``--model.planner ae`` (a ReCogDrive-style action expert on the same frozen VLM, see
:class:`~coworld_rl.models.hmef.HMEFConfig`; ``--action-expert ae-seq`` for the uncompressed one),
so the paper's five rows are all there.

Outputs: ``OUT/<table>.md``, ``OUT/<table>.json``, ``OUT/plots/<table>.png``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from coworld_rl.checkpoint import find_checkpoint
from coworld_rl.config import cli, replace_fields
from coworld_rl.data import atomic_write_bytes, atomic_write_json
from coworld_rl.models.hmef import load_planner
from coworld_rl.models.hmef.config import AE_PLANNERS
from coworld_rl.models.registry import planner_from_checkpoint
from coworld_rl.plots.bars import metric_bars
from coworld_rl.pretrain import stage2, stage3
from coworld_rl.pretrain.stage2 import TABLE4
from coworld_rl.workflows import stats, trials

TABLES = ("experts", "planner", "steps", "seeds")

# The paper's numbers (NAVSIM v1 navtest, x100): NC, DAC, TTC, C, EP, PDMS.
_COLS = ("nc", "dac", "ttc", "comfort", "ep", "pdms")
PAPER: dict[str, dict[str, dict[str, float]]] = {
    "experts": {
        n: dict(zip(_COLS, v))
        for n, v in {
            "EgoT": (97.7, 92.7, 92.7, 100, 78.5, 83.7),
            "EgoT+Geo": (97.7, 93.9, 92.7, 100, 80.3, 85.1),
            "EgoT+Sem": (98.1, 93.7, 93.8, 100, 79.0, 85.2),
            "EgoT+Sem+Dyn": (98.3, 95.4, 95.1, 100, 81.1, 87.3),
            "EgoT+Geo+Sem": (98.4, 95.6, 95.0, 100, 81.9, 87.7),
            "all": (98.4, 96.5, 95.3, 100, 82.3, 88.7),
        }.items()
    },
    "planner": {
        n: dict(zip(_COLS, v))
        for n, v in {
            "EgoT only / VLM only": (97.7, 92.7, 92.7, 100, 78.5, 83.7),
            "Full experts / VLM only": (98.4, 96.5, 95.3, 100, 82.3, 88.7),
            "Full experts / VLM+AE": (98.5, 96.9, 95.4, 100, 83.2, 89.1),
            "EgoT only / VLM+HMEF": (98.3, 96.8, 95.0, 100, 83.2, 88.9),
            "Full experts / VLM+HMEF": (99.1, 97.0, 96.5, 100, 84.0, 90.0),
        }.items()
    },
    "steps": {
        n: dict(zip(_COLS, v))
        for n, v in {
            "Step = 5": (99.0, 96.8, 95.9, 100, 83.6, 89.5),
            "Step = 10": (99.1, 97.0, 96.5, 100, 84.0, 90.0),
            "Step = 20": (99.1, 96.7, 96.4, 100, 83.5, 89.7),
        }.items()
    },
    "seeds": {
        f"inference seed {s}": {"pdms": p, "epdms": e}
        for s, p, e in zip(
            (42, 1, 2, 3, 4, 5),
            (89.964, 89.975, 89.986, 89.971, 89.982, 90.000),
            (89.979, 89.989, 89.961, 89.983, 90.000, 89.997),
        )
    },
}
"""Paper Tables 4, 5, 6 and the appendix inference-seed table."""


@dataclass
class AblateConfig(trials.TableJobConfig):
    """One of the paper's ablation tables, with training seeds."""

    SELECT_ON: ClassVar[tuple[str, ...]] = ("", "val", "test", "train")

    table: str = "steps"
    """``experts`` (Table 4), ``planner`` (Table 5), ``steps`` (Table 6) or ``seeds`` (appendix); positional."""
    out: Path = Path("runs/tiny/ablate")
    """Ablation folder (trials, tables, plots)."""
    teachers: Path = Path("runs/tiny/teachers")
    """Teachers run (Stage 2 sem/geo targets, Stage 3 scene tokens)."""
    stage1: Path = Path("runs/tiny/stage1")
    """Stage 1 run (Stage 2's dyn group)."""
    stage2: Path = Path("runs/tiny/stage2")
    """The Stage 2 run the ``steps`` and ``seeds`` tables train Stage 3 on."""
    stage2_steps: int = 0
    """Stage 2 training steps per trial (0 = the preset's)."""
    stage3_steps: int = 0
    """Stage 3 training steps per trial (0 = the preset's)."""
    denoise_steps: str = "5,10,20"
    """``steps`` table: Euler denoising steps at inference."""
    inference_seeds: str = "42,1,2,3,4,5"
    """``seeds`` table: inference-noise seeds (the paper's six)."""
    action_expert: str = "ae"
    """``planner`` table: the VLM+AE row's head, ``ae`` (one Perceiver, 3 x ``n_latents`` tokens) or
    ``ae-seq`` (the VLM's whole hidden-state sequence, uncompressed, its padding masked); see
    ``HMEFConfig.planner``."""
    device: str = "cpu"
    """Torch device."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.teachers, self.stage1, self.stage2 = (Path(p) for p in (self.teachers, self.stage1, self.stage2))
        if self.table not in TABLES:
            raise ValueError(f"AblateConfig.table must be one of {TABLES}, got {self.table!r}")
        if self.action_expert not in AE_PLANNERS:
            raise ValueError(f"AblateConfig.action_expert must be one of {AE_PLANNERS}, got {self.action_expert!r}")
        for name in ("denoise_steps", "inference_seeds"):
            try:
                vals = [int(v) for v in getattr(self, name).split(",")]
            except ValueError:
                raise ValueError(
                    f"AblateConfig.{name} must be comma-separated integers, got {getattr(self, name)!r}"
                ) from None
            if name == "denoise_steps" and min(vals) < 1:
                raise ValueError(f"AblateConfig.denoise_steps must be >= 1, got {vals}")

    def ints(self, name: str) -> list[int]:
        return [int(v) for v in getattr(self, name).split(",")]


def tiny() -> AblateConfig:
    return AblateConfig()


def full() -> AblateConfig:
    return AblateConfig(
        data=Path("data/full"),
        out=Path("runs/full/ablate"),
        teachers=Path("runs/full/teachers"),
        stage1=Path("runs/full/stage1"),
        stage2=Path("runs/full/stage2"),
        threads=8,
        device="cuda",
    )


PRESETS = {"tiny": tiny, "full": full}


# ------------------------------------------------------------------------------------ trials
def stage2_trial(cfg: AblateConfig, experts: str, seed: int) -> Path:
    """Stage 2 with one expert configuration and seed (skips itself when finished): its run folder."""
    folder = cfg.out / "stage2" / f"{experts.replace('+', '_')}-s{seed}"
    values = {
        "data": cfg.data,
        "out": folder,
        "experts": experts,
        "optim.seed": seed,
        "threads": cfg.threads,
        "device": cfg.device,
    }
    if experts != "EgoT" and ("Sem" in experts or "Geo" in experts or experts == "all"):
        values["teachers"] = cfg.teachers
    if "Dyn" in experts or experts == "all":
        values["stage1"] = cfg.stage1
    if cfg.stage2_steps:
        values["optim.steps"] = cfg.stage2_steps
    stage2.run(replace_fields(stage2.tiny(), values))
    return folder / "stage2"


def _share_features(folder: Path, siblings: list[Path]) -> None:
    """Hard-link a sibling trial's frozen-feature cache (same Stage 2, teachers and scenes: same key)."""
    dest = folder / "stage3" / "features"
    for sib in siblings:
        src = sib / "stage3" / "features"
        if src.is_dir() and not dest.exists():
            dest.mkdir(parents=True)
            for f in src.glob("*.safetensors"):
                os.link(f, dest / f.name)
            return


def stage3_trial(
    cfg: AblateConfig, stage2_run: Path, name: str, seed: int, planner: str = "hmef", share: str | None = None
) -> Path:
    """Stage 3 (HMEF, or the ``ae`` action expert) on a frozen Stage 2 with one seed: its run folder.
    ``share``: glob of the trials whose feature cache it may reuse (default: the other seeds of ``name``;
    a cache of another Stage 2 fails its key check and is recomputed, so a wrong guess costs time only)."""
    folder = cfg.out / "stage3" / f"{name}-s{seed}"
    if not (folder / "stage3" / "checkpoint" / "meta.json").is_file():
        _share_features(folder, sorted((cfg.out / "stage3").glob(share or f"{name}-s*")))
    values = {
        "data": cfg.data,
        "stage2": stage2_run,
        "teachers": cfg.teachers,
        "out": folder,
        "optim.seed": seed,
        "threads": cfg.threads,
        "device": cfg.device,
    }
    if cfg.stage3_steps:
        values["optim.steps"] = cfg.stage3_steps
    if planner != "hmef":
        values["model.planner"] = planner
    done = folder / "stage3" / "summary.json"
    if not done.is_file():
        stage3.run(replace_fields(stage3.tiny(), values))
    return folder / "stage3"


def score(cfg: AblateConfig, ckpt: Path, row: str, split: str, load: Callable[[], object]) -> list[dict]:
    """Per-scene rows of one trained model as one table row on ``split`` (stored beside the trial)."""
    slug = "".join(c if c.isalnum() else "_" for c in row)
    meta = (find_checkpoint(ckpt) / "meta.json").read_text()  # a retrained checkpoint is scored again
    key = trials.trial_key(
        ckpt=ckpt.resolve(), meta=meta, row=row, split=split, limit=cfg.eval_limit, data=cfg.data.resolve()
    )

    def work():
        return trials.score_rows(load(), trials.eval_scenes(cfg.data, split, limit=cfg.eval_limit))

    return trials.run_trial(ckpt.parent / f"eval-{split}-{slug}", key, work, split)


def _vlm(cfg: AblateConfig, run: Path):
    return lambda: planner_from_checkpoint(run, cfg.device)


def _hmef(cfg: AblateConfig, run: Path, steps: int | None = None, seed: int = 0):
    return lambda: load_planner(run, cfg.device, steps=steps, seed=seed)


def table_rows(cfg: AblateConfig, split: str) -> dict[str, list[list[dict]]]:
    """Row name -> per-training-seed lists of per-scene rows on ``split`` (training what is missing)."""
    seeds = range(cfg.seeds)
    if cfg.table == "experts":
        return {
            e: [score(cfg, r, e, split, _vlm(cfg, r)) for r in (stage2_trial(cfg, e, s) for s in seeds)] for e in TABLE4
        }
    if cfg.table == "planner":
        rows: dict[str, list[list[dict]]] = {}
        s2 = {e: [stage2_trial(cfg, e, s) for s in seeds] for e in ("EgoT", "all")}
        label = {"EgoT": "EgoT only", "all": "Full experts"}
        for e in ("EgoT", "all"):
            rows[f"{label[e]} / VLM only"] = [score(cfg, r, "vlm", split, _vlm(cfg, r)) for r in s2[e]]
        hmef = {e: [stage3_trial(cfg, r, e, s) for s, r in zip(seeds, s2[e])] for e in ("EgoT", "all")}
        # the action expert reads the same frozen features as HMEF on that Stage 2 (shared cache)
        name = "all-" + cfg.action_expert.replace("-", "")  # trial folders all-ae, all-aeseq
        ae = [
            stage3_trial(cfg, r, name, s, planner=cfg.action_expert, share=f"all-s{s}")
            for s, r in zip(seeds, s2["all"])
        ]
        rows["Full experts / VLM+AE"] = [
            score(cfg, r, cfg.action_expert, split, _hmef(cfg, r)) for r in ae
        ]  # the paper's order
        for e in ("EgoT", "all"):
            rows[f"{label[e]} / VLM+HMEF"] = [score(cfg, r, "hmef", split, _hmef(cfg, r)) for r in hmef[e]]
        return rows
    runs = [stage3_trial(cfg, cfg.stage2, "base", s) for s in seeds]
    if cfg.table == "steps":
        return {
            f"Step = {k}": [score(cfg, r, f"steps{k}", split, _hmef(cfg, r, steps=k)) for r in runs]
            for k in cfg.ints("denoise_steps")
        }
    return {
        f"inference seed {i}": [score(cfg, r, f"seed{i}", split, _hmef(cfg, r, seed=i)) for r in runs]
        for i in cfg.ints("inference_seeds")
    }


def selection(cfg: AblateConfig) -> str:
    """The row ``select_on`` picks (highest mean PDMS), as a report line."""
    if not cfg.select_on or cfg.table == "seeds":
        return ""
    if not trials.has_split(cfg.data, cfg.select_on):
        return f"No `{cfg.select_on}` split in {cfg.data}: no row is chosen (the table only scores `{cfg.split}`).\n"
    return trials.pick_line(table_rows(cfg, cfg.select_on), cfg.select_on)


def seed_spread(rows: dict[str, list[list[dict]]]) -> str:
    """``seeds`` table: the std over inference seeds within each trained model vs over training seeds."""
    import numpy as np

    names = list(rows)
    per = np.array(
        [[sum(r["pdms"] for r in run) / len(run) for run in rows[n]] for n in names]
    )  # (inference, training)
    inf_std = per.std(0, ddof=1) if per.shape[0] > 1 else np.zeros(per.shape[1])
    train_std = float(per.mean(0).std(ddof=1)) if per.shape[1] > 1 else float("nan")
    paper_std = float(np.std([r["pdms"] for r in PAPER["seeds"].values()], ddof=1))  # already x100
    return (
        "PDMS std (x100) over inference seeds, per trained model: "
        + ", ".join(f"seed {s}: {100 * v:.3f}" for s, v in enumerate(inf_std))
        + f"; over training seeds (mean over inference seeds): {100 * train_std:.3f}. "
        f"Paper: {paper_std:.3f} over its six inference seeds, training seeds not run.\n"
    )


def paper_table(table: str) -> str:
    rows = PAPER[table]
    cols = [c for c in ("nc", "dac", "ttc", "comfort", "ep", "pdms", "epdms") if all(c in r for r in rows.values())]
    lines = ["| paper row | " + " | ".join(stats.LABELS[c] for c in cols) + " |", "|---|" + "---:|" * len(cols)]
    lines += [f"| {n} | " + " | ".join(f"{r[c]:g}" for c in cols) + " |" for n, r in rows.items()]
    return "\n".join(lines) + "\n"


def run(cfg: AblateConfig) -> dict:
    titles = {
        "experts": "Table 4 (expert tokens, VLM only)",
        "planner": "Table 5 (representation x planner)",
        "steps": "Table 6 (denoising steps)",
        "seeds": "Appendix (inference seeds)",
    }
    rows = table_rows(cfg, cfg.split)
    # steps / seeds: every row is the same trained Stage 3 per seed, so its seed is paired across rows
    st = stats.table_stats(rows, reps=cfg.bootstrap, paired_seeds=cfg.table in ("steps", "seeds"))
    text = stats.markdown_table(st, paper=PAPER[cfg.table], title=f"## {titles[cfg.table]}: ours, split `{cfg.split}`")
    text += "\n" + selection(cfg)
    if cfg.table == "seeds":
        text += "\n" + seed_spread(rows)
    text += f"\nThe paper's rows (NAVSIM v1 navtest, one training run):\n\n{paper_table(cfg.table)}"
    cfg.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(
        cfg.out / f"{cfg.table}.json",
        {"table": cfg.table, "seeds": cfg.seeds, "split": cfg.split, "paper": PAPER[cfg.table], **st},
    )
    atomic_write_bytes(cfg.out / f"{cfg.table}.md", text.encode())
    metric_bars(st["rows"], cfg.out / "plots" / f"{cfg.table}.png", title=titles[cfg.table])
    print("\n" + text)
    return st


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in TABLES:
        args = ["--table", args[0]] + args[1:]
    cfg = cli(
        PRESETS, args, prog="coworld-rl ablate {experts,planner,steps,seeds}", description=__doc__.split("\n\n")[0]
    )
    run(cfg)
    return 0
