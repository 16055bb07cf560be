"""``coworld-rl eval open-loop`` (alias ``eval``): score a planner on a split and write the PDMS / EPDMS tables.

    coworld-rl eval --planner log-replay|constant-velocity|pdm-closed|CHECKPOINT_DIR \\
        --data DIR --split test --out DIR [--subset challenging|all]

Writes into ``--out``:

* ``scenes.csv`` — one row per scene: id, family, variant, episode seed, every sub-metric, PDMS,
  EPDMS, progress;
* ``summary.json`` — ``{"planner", "split", "count", "episodes", "privileged", "observation",
  "pdms_ci95", "epdms_ci95", "bootstrap", "overall": {nc, dac, ddc, ttc, comfort, ep, pdms, lk, hc,
  ec, epdms}, "by_scenario": {family: {..., "count", "pdms_ci95"}}}``, means in [0, 1].
  ``pdms_ci95`` is a 95 % percentile interval of the per-scene mean from an episode-clustered
  bootstrap (:mod:`coworld_rl.stats`: whole episodes resampled, 2000 resamples, seed 0);
  ``privileged`` marks reference planners that read the whole Scene (log replay, PDM-Closed);
  ``observation`` states what the other planners were given (``route_tint``, ``command``);
* ``extras.json`` — means of the v2-only columns Table 2 needs (``ep_v2, ttc_v2, tlc,
  epdms_star``) and of the raw progress, overall and per family;
* ``tables.md`` — Table 1 (PDMS) and Table 2 (EPDMS) layouts, x100, overall and per family.

Scenes without a cached ``reference_progress`` get the metric cache computed on the fly.

Planner input contract: a planner gets a batch of :class:`~coworld_rl.types.Observation` s (the
scene at t0, no future fields, every array its own read-only copy, an opaque id); only a planner
with ``privileged = True`` gets the Scenes. Each batch is scored from a context built from the
stored Scenes before the planner runs. A planner that breaks the contract gets a defined outcome
(:func:`score_planner`, ``docs/faults.md``): a NaN / inf / far-off plan or a batch past
``--plan-timeout`` scores 0 for those scenes, with the reason in the ``invalid`` column of
``scenes.csv`` (written only when some scene has one); a raise, a wrong shape or plans that differ
for the same input (``--check-determinism``) refuse the run with one line, before anything is written.
"""

from __future__ import annotations

import csv
import io
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch

from coworld_rl.config import cli
from coworld_rl.data import atomic_write_bytes, atomic_write_json, collate, load_scenes, read_manifest
from coworld_rl.eval.tables import PRIVILEGED_NOTE, row_name, table1, table2
from coworld_rl.integrity import check_device
from coworld_rl.models.registry import planner_from_checkpoint
from coworld_rl.rewards import REFERENCE_PLANNERS, ScoringContext, metric_cache, score
from coworld_rl.stats import RESAMPLES, SEED, cluster_bootstrap_ci, episode_key
from coworld_rl.types import SCENARIO_FAMILIES, SPLITS, T_PLAN, Scene, is_privileged, observe

SUMMARY_KEYS = ("nc", "dac", "ddc", "ttc", "comfort", "ep", "pdms", "lk", "hc", "ec", "epdms")
EXTRA_KEYS = ("ep_v2", "ttc_v2", "tlc", "epdms_star", "progress")


@dataclass
class SplitJobConfig:
    """Options shared by the commands that score scenes of one split (``eval``, ``score``);
    ``COMMAND`` names the command in the one-line errors."""

    COMMAND: ClassVar[str] = "eval"

    data: str = "data/tiny"
    """Data directory written by ``coworld-rl collect`` (manifest.json + shards)."""
    split: str = "test"
    """``train``, ``val`` or ``test`` (choose settings on ``val``; ``test`` is for the final rows)."""
    out: str = "runs/eval"
    """Output directory (created)."""
    batch_size: int = 64
    """Scenes scored (and, with a planner, planned) at once."""

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"{self.COMMAND}: split must be one of {SPLITS}, got {self.split!r}")
        if self.batch_size < 1:
            raise ValueError(f"{self.COMMAND}: batch_size must be >= 1, got {self.batch_size}")


@dataclass
class EvalConfig(SplitJobConfig):
    """``coworld-rl eval`` options."""

    planner: str = "log-replay"
    """``log-replay``, ``constant-velocity``, ``pdm-closed``, or a checkpoint / run directory."""
    subset: str = "challenging"
    """``challenging`` (NAVSIM-style filtered scenes, the default) or ``all``."""
    limit: int = 0
    """Score at most this many scenes (0 = all)."""
    device: str = "cpu"
    """Device for checkpoint planners (the scorer runs on CPU)."""
    plan_timeout: float = 0.0
    """Seconds one batch's ``plan`` call may take (0 = no limit); a batch past it scores 0 (``invalid``
    = ``timeout`` in scenes.csv)."""
    check_determinism: bool = True
    """Plan the first batch again after scoring and refuse the run when the plans differ."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.plan_timeout >= 0:
            raise ValueError(f"eval: plan_timeout must be >= 0 seconds, got {self.plan_timeout}")
        if self.subset not in ("challenging", "all"):
            raise ValueError(f"eval: subset must be 'challenging' or 'all', got {self.subset!r}")
        if self.limit < 0:
            raise ValueError(f"eval: limit must be >= 0, got {self.limit}")


def tiny() -> EvalConfig:
    return EvalConfig(data="data/tiny", batch_size=64)


def full() -> EvalConfig:
    return EvalConfig(data="data/full", batch_size=128)


PRESETS = {"tiny": tiny, "full": full}


def load_planner(spec: str, device: str = "cpu"):
    """A reference planner by name, or a checkpoint's planner (``planner_from_checkpoint``)."""
    if spec in REFERENCE_PLANNERS:
        return REFERENCE_PLANNERS[spec]()
    path = Path(spec)
    if not path.exists():
        raise SystemExit(
            f"eval: --planner {spec!r} is neither one of {sorted(REFERENCE_PLANNERS)} "
            "nor an existing checkpoint directory"
        )
    return planner_from_checkpoint(path, device)


def planner_batch(planner, scenes: Sequence[Scene], frames: bool = True):
    """What ``planner.plan`` is handed for ``scenes``: a batch of Observations, or of the Scenes
    themselves for a privileged planner (see :class:`~coworld_rl.types.Observation`)."""
    return collate(list(scenes) if is_privileged(planner) else observe(scenes), frames=frames)


PLAN_LIMIT = 1000.0
"""Metres: a plan pose beyond this in x or y (a 4 s plan at 250 m/s) is not a plan. Such a plan, or
one holding NaN / inf, scores 0 on every sub-metric of its scene, with the reason in ``scenes.csv``."""


class PlannerError(ValueError):
    """The planner broke the planner contract (raised, returned the wrong shape, or is not
    deterministic): the evaluation is refused, nothing is written."""


class _PlanTimeout(BaseException):  # BaseException: a planner's own ``except Exception`` cannot swallow it
    pass


def _call_planner(planner, batch, timeout: float):
    """``planner.plan(batch)``; raises :class:`_PlanTimeout` once it runs past ``timeout`` s (0: no
    limit). SIGALRM interrupts it in the main thread; elsewhere the elapsed time is checked after."""
    import signal
    import threading
    import time

    if not timeout:
        return planner.plan(batch)
    main = threading.current_thread() is threading.main_thread() and hasattr(signal, "setitimer")
    t0 = time.monotonic()
    if main:

        def _alarm(signum, frame):
            raise _PlanTimeout

        old = signal.signal(signal.SIGALRM, _alarm)
        signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        out = planner.plan(batch)
    finally:
        if main:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
    if time.monotonic() - t0 > timeout:
        raise _PlanTimeout
    return out


def _plan_tensor(raw, n: int) -> torch.Tensor:
    """The planner's output as a ``(n, T, 3)`` float64 CPU tensor; :class:`PlannerError` otherwise."""
    try:
        plan = torch.as_tensor(raw).detach().cpu()
    except Exception as e:  # noqa: BLE001 - anything that is not an array is the planner's fault
        raise PlannerError(f"eval: planner returned {type(raw).__name__}, not a (B, {T_PLAN}, 3) array: {e}") from None
    if tuple(plan.shape) != (n, T_PLAN, 3):
        raise PlannerError(
            f"eval: planner returned shape {tuple(plan.shape)} for {n} scenes, expected ({n}, {T_PLAN}, 3)"
        )
    if not (plan.dtype.is_floating_point or plan.dtype in (torch.int16, torch.int32, torch.int64)):
        raise PlannerError(f"eval: planner returned dtype {plan.dtype}, expected a float (B, {T_PLAN}, 3) array")
    return plan.to(torch.float64)


def _invalid_reasons(plan: torch.Tensor) -> list[str]:
    """Per scene: '' for a usable plan, else why it scores 0 (see :data:`PLAN_LIMIT`)."""
    finite = torch.isfinite(plan).flatten(1).all(1)
    far = plan[..., :2].abs().flatten(1).amax(1) > PLAN_LIMIT
    out = []
    for ok, beyond in zip(finite.tolist(), far.tolist()):
        out.append("non-finite plan" if not ok else f"plan beyond {PLAN_LIMIT:g} m" if beyond else "")
    return out


def score_planner(
    planner,
    scenes: Sequence[Scene],
    batch_size: int = 64,
    needs_frames: bool = True,
    progress: bool = True,
    plan_timeout: float = 0.0,
    check_determinism: bool = True,
) -> list[dict[str, Any]]:
    """Plan and score every scene; returns one row per scene (ids + all sub-metrics). The planner
    sees Observations only, unless it is privileged (:func:`planner_batch`); each batch's scoring
    context is built from the stored Scenes before the planner runs, so nothing the planner does
    reaches what is scored.

    Outcomes for a planner that breaks the contract (documented in ``docs/faults.md``):

    * a plan holding NaN / inf or a pose beyond :data:`PLAN_LIMIT`: that scene scores 0 on every
      sub-metric and its row's ``invalid`` column says why; every other scene is scored as usual;
    * ``plan_timeout`` > 0 and a batch's ``plan`` call runs longer: its scenes score 0 (``invalid``
      = ``timeout``), the next batch goes on;
    * ``plan`` raises (a MemoryError from a huge allocation included) or returns another shape than
      ``(B, T, 3)``: :class:`PlannerError`, one line naming the error and the batch's first scene;
    * ``check_determinism``: after the last batch the first batch is planned again; plans that
      differ raise :class:`PlannerError` (DESIGN §3: planners are deterministic at eval). It runs
      after scoring, so a planner's own random state does not shift the rows.
    """
    rows: list[dict[str, Any]] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(scenes), desc="eval", unit="scene", file=sys.stderr)
    first: tuple[list[Scene], torch.Tensor] | None = None
    for start in range(0, len(scenes), batch_size):
        chunk = list(scenes[start : start + batch_size])
        ctx = ScoringContext.from_scenes(chunk)  # the scorer's own copy, built before the planner runs
        reasons = [""] * len(chunk)
        try:
            with torch.no_grad():
                raw = _call_planner(planner, planner_batch(planner, chunk, needs_frames), plan_timeout)
            plan = _plan_tensor(raw, len(chunk))
        except _PlanTimeout:
            plan, reasons = torch.zeros(len(chunk), T_PLAN, 3, dtype=torch.float64), ["timeout"] * len(chunk)
        except PlannerError:
            raise
        except Exception as e:  # noqa: BLE001 - the planner's own failure, named in one line
            raise PlannerError(
                f"eval: planner raised {type(e).__name__} on the batch starting at scene {_scene_name(chunk[0])}: {e}"
            ) from e
        if first is None and not reasons[0]:
            first = (chunk, plan.clone())
        reasons = [r or b for r, b in zip(reasons, _invalid_reasons(plan))]
        bad = torch.tensor([bool(r) for r in reasons])
        res = score(ctx, torch.where(bad[:, None, None], torch.zeros_like(plan), plan)[:, None])
        for i, s in enumerate(chunk):
            row = {"scene_id": s.scene_id, "scenario": s.scenario, "variant": s.variant, "seed": int(s.seed)}
            row.update({k: 0.0 if reasons[i] else float(res[k][i, 0]) for k in SUMMARY_KEYS + EXTRA_KEYS})
            if reasons[i]:
                row["invalid"] = reasons[i]
            rows.append(row)
        if bar is not None:
            bar.update(len(chunk))
    if bar is not None:
        bar.close()
    if check_determinism and first is not None:
        chunk, plan = first
        with torch.no_grad():
            again = _plan_tensor(planner.plan(planner_batch(planner, chunk, needs_frames)), len(chunk))
        if not torch.equal(again.nan_to_num(), plan.nan_to_num()):
            diff = float((again - plan).abs().nan_to_num(float("inf")).max())
            raise PlannerError(
                f"eval: planner is not deterministic: planning the batch starting at scene {_scene_name(chunk[0])} "
                f"again moved its plans by up to {diff:.3g} m (planners must be deterministic at eval)"
            )
    return rows


def _scene_name(scene: Scene) -> str:
    """A scene as errors name it for the user (its internal id: errors go to the user, not the planner)."""
    return repr(scene.scene_id)


def _means(rows: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[str, float]:
    return {k: (sum(r[k] for r in rows) / len(rows) if rows else float("nan")) for k in keys}


def _ci(rows: Sequence[dict[str, Any]], key: str) -> list[float]:
    lo, hi = cluster_bootstrap_ci([r[key] for r in rows], [episode_key(r) for r in rows], RESAMPLES, SEED)
    return [lo, hi]


def observation_info(data: Path | str | None) -> dict[str, Any]:
    """What non-privileged planners saw, from the data's manifest: ``route_tint`` (the frames tint
    the route's roads), ``command`` (``route``, or ``expert_future`` for data cut before issue 9)."""
    try:
        cut = read_manifest(Path(data))["config"]["cut"] if data is not None else {}
    except Exception:  # noqa: BLE001 - the note is informative; a missing manifest must not stop eval
        cut = {}
    return {
        "input": "Observation (t0 only)",
        "route_tint": bool(cut.get("render", {}).get("route_tint", True)),
        "command": "route" if "command_min_lookahead" in cut else "expert_future",
    }


def summarize(
    rows: Sequence[dict[str, Any]],
    planner: str,
    split: str,
    privileged: bool = False,
    observation: dict[str, Any] | None = None,
) -> tuple[dict, dict]:
    """``(summary, extras)`` as written to summary.json / extras.json (module doc), with the
    episode-clustered bootstrap intervals of PDMS and EPDMS."""
    families = [f for f in SCENARIO_FAMILIES if any(r["scenario"] == f for r in rows)]
    summary = {
        "planner": planner,
        "split": split,
        "count": len(rows),
        "episodes": len({episode_key(r) for r in rows}),
        "privileged": bool(privileged),
        "pdms_ci95": _ci(rows, "pdms"),
        "epdms_ci95": _ci(rows, "epdms"),
        "bootstrap": {
            "resamples": RESAMPLES,
            "seed": SEED,
            "level": 0.95,
            "cluster": "episode",
            "statistic": "mean over scenes",
        },
        "overall": _means(rows, SUMMARY_KEYS),
        "by_scenario": {},
    }
    if observation is not None:
        summary["observation"] = dict(observation, input="Scene (privileged)") if privileged else observation
    extras = {"overall": _means(rows, EXTRA_KEYS), "by_scenario": {}}
    for f in families:
        sub = [r for r in rows if r["scenario"] == f]
        summary["by_scenario"][f] = dict(_means(sub, SUMMARY_KEYS), count=len(sub), pdms_ci95=_ci(sub, "pdms"))
        extras["by_scenario"][f] = dict(_means(sub, EXTRA_KEYS), count=len(sub))
    return summary, extras


def render_tables(summary: dict, extras: dict, name: str, subset: str) -> str:
    """The markdown written to tables.md (and printed)."""
    merged = dict(summary["overall"], **extras["overall"])
    privileged = bool(summary.get("privileged"))
    name = row_name(name, privileged)
    fam_rows = [
        (f"{name} / {f} (n={m['count']})", dict(m, **extras["by_scenario"][f]))
        for f, m in summary["by_scenario"].items()
    ]
    head = f"Planner `{name}`, split `{summary['split']}`, subset `{subset}`, {summary['count']} scenes"
    if "episodes" in summary:
        lo, hi = summary["pdms_ci95"]
        head += (
            f" from {summary['episodes']} episodes; PDMS {100 * summary['overall']['pdms']:.1f} "
            f"[{100 * lo:.1f}, {100 * hi:.1f}] (95 % episode-clustered bootstrap)"
        )
    head += ".\n\n" + (PRIVILEGED_NOTE + "\n\n" if privileged else "")
    return (
        head
        + "## Table 1 layout (NAVSIM v1, PDMS)\n\n"
        + table1([(name, merged)] + fam_rows)
        + "\n\n## Table 2 layout (NAVSIM v2, EPDMS)\n\n"
        + table2([(name, merged)] + fam_rows)
        + "\n"
    )


def write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    buf = io.StringIO()
    fields = ["scene_id", "scenario", "variant", "seed", *SUMMARY_KEYS, *EXTRA_KEYS]
    if any(r.get("invalid") for r in rows):  # why a scene scored 0 (score_planner); absent when none did
        fields.append("invalid")
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    for r in rows:
        w.writerow(
            {
                k: (
                    ""
                    if k not in r
                    else int(r[k])
                    if k == "seed"
                    else f"{r[k]:.6f}"
                    if isinstance(r[k], float)
                    else r[k]
                )
                for k in fields
            }
        )
    atomic_write_bytes(path, buf.getvalue().encode())


def run(cfg: EvalConfig) -> dict:
    """Evaluate ``cfg.planner``; returns the summary dict."""
    check_device(cfg.device, "eval: --device")  # before any scene or model loads (the CLI checks it at parse)
    scenes = load_scenes(cfg.data, cfg.split, subset=cfg.subset, limit=cfg.limit or None)
    if not scenes:
        raise SystemExit(f"eval: no scenes in {cfg.data} split {cfg.split!r} subset {cfg.subset!r}")
    missing = [i for i, s in enumerate(scenes) if math.isnan(s.reference_progress)]
    if missing:
        print(f"eval: {len(missing)} scenes lack the metric cache; computing it now", file=sys.stderr)
        fixed = metric_cache([scenes[i] for i in missing])
        for i, s in zip(missing, fixed):
            scenes[i] = s
    planner = load_planner(cfg.planner, cfg.device)
    name = cfg.planner if cfg.planner in REFERENCE_PLANNERS else Path(cfg.planner).name
    rows = score_planner(
        planner,
        scenes,
        cfg.batch_size,
        needs_frames=cfg.planner not in REFERENCE_PLANNERS,
        plan_timeout=cfg.plan_timeout,
        check_determinism=cfg.check_determinism,
    )
    summary, extras = summarize(
        rows, name, cfg.split, privileged=is_privileged(planner), observation=observation_info(cfg.data)
    )
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "scenes.csv", rows)
    atomic_write_json(out / "summary.json", summary)
    atomic_write_json(out / "extras.json", extras)
    text = render_tables(summary, extras, name, cfg.subset)
    atomic_write_bytes(out / "tables.md", text.encode())
    print(text)
    return summary


def parse(argv: list[str] | None = None) -> EvalConfig:
    """The job's config from a command line (``--preset NAME`` plus field overrides)."""
    return cli(PRESETS, argv, prog="coworld-rl eval open-loop", description=__doc__.split("\n\n")[0])


def main(argv: list[str] | None = None) -> int:
    """``coworld-rl eval open-loop``; ``--closed-loop`` (the old spelling) runs ``eval closed-loop``."""
    args = list(sys.argv[1:] if argv is None else argv)
    if "--closed-loop" in args:
        # why: start-up time and layering: the CLI maps the old flag; this module never imports closed_loop
        from coworld_rl.cli import job_module

        return job_module("eval closed-loop").main([a for a in args if a != "--closed-loop"])
    run(parse(args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
