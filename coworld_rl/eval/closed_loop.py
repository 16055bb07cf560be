"""Closed-loop evaluation: planners drive :class:`~coworld_rl.envs.planning.PlanningEnv` on held-out seeds.

    coworld-rl eval closed-loop --episodes 4 --out DIR \\
        [--planner all|constant-velocity,pdm-closed,log-replay,RUN/stage3]

Every family gets ``--episodes`` episodes on the TEST seed range (``seed_start + i``; variants taken
in turn), the same seeds for every planner. Planners (``--planner``, comma-separated):

* ``log-replay`` — the expert: IDM/MOBIL drives the ego for 4 s in a copy of the live road
  (reactive traffic) and that plan is tracked like any other (privileged: it sees how the traffic
  reacts, :meth:`PlanningEnv.expert_plan`); in non-reactive traffic the logged expert's own
  trajectory is tracked instead (:meth:`PlanningEnv.logged_plan`, nuPlan's log replay);
* ``constant-velocity`` — the current speed straight ahead;
* ``pdm-closed`` — the PDM-Closed-style rule planner replanning every 0.5 s on a Scene rebuilt from
  the observation with constant-velocity agent forecasts (:func:`~coworld_rl.envs.planning.to_scene`;
  PDM-Closed's own forecast, not the real future);
* a checkpoint or run directory (Stage 2 "VLM only", Stage 3 "HMEF w/o RL", RL, SB3 baselines):
  ``plan(collate([Observation]))`` through :mod:`coworld_rl.models.registry`.

Per episode (``episodes`` rows of ``closed_loop.json``): steps, return, mean step reward, collision,
at-fault collision, off-road, goal reached, progress (m along the route), route completion, the
fraction of steps whose plan passed ``ttc`` and ``comfort``, and the closed-loop score::

    score = [no at-fault collision] * [no off-road] * [completion >= 0.2]
            * (5 * completion + 5 * ttc_frac + 2 * comfort_frac) / 12

(nuPlan's closed-loop score in spirit: multipliers for at-fault collisions, the drivable area and
"ego is making progress", a weighted average of progress, TTC and comfort; without the progress
multiplier a planner that stands still would score 7/12). ``completion`` is 1 when the route's goal is
reached, else ``min(1, progress / expert progress)`` where the expert progress is that of the
expert IDM/MOBIL driving itself on the same seed and horizon (``reference`` in the JSON). The
summary has the means overall and per family (rates for the booleans).

Traffic (``--traffic``): ``reactive`` (nuPlan's R, the default), ``non-reactive`` (NR: the agents replay
the expert's own episode and ignore the ego, ``PlanningEnv(reactive=False)``) or ``both``: every
planner drives both (NR results under ``--out/non-reactive``), and the table gives each rate as
NR / R and the columns CL NR, CL R and R − NR (the paired difference, 95 % bootstrap within families).
The expert's reference progress is the same in both (the expert drives itself alike).

Training seeds: ``NAME=RUN_A+RUN_B+RUN_C`` is one row of several trained models (e.g. one RL recipe
run with three seeds). Each member drives the same episodes (``--out/NAME/seed<i>/closed_loop.json``);
the row pools them (``--out/NAME/closed_loop.json``): the CL score is the mean over seeds ± the std of
the seeds' scores, and its interval resamples the seeds and the episodes (within families), as
``coworld-rl sweep`` and ``ablate`` do; ``--against`` differences resample each row's seeds and pair
the episodes.

Writes ``closed_loop.json`` and ``closed_loop.md`` into ``--out`` (beside the open-loop
``summary.json``; with several planners, ``--out/<planner>/closed_loop.json`` each and one
combined ``--out/closed_loop.md``). Where an open-loop ``summary.json`` lies beside, its PDMS is
put in the table next to the closed-loop score.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coworld_rl import stats
from coworld_rl.checkpoint import _weights_of, json_key, sha256_of
from coworld_rl.config import cli
from coworld_rl.data import atomic_write_bytes, atomic_write_json
from coworld_rl.envs.scenarios import VARIANTS
from coworld_rl.eval.episodes import (  # noqa: F401 (re-exported: the one-episode API beside the job)
    MIN_PROGRESS,
    Driver,
    _batched_task,
    _drive,
    _episode_task,
    _init_worker,
    episode_score,
    episodes,
    expert_progress,
    log_replay,
    make_driver,
    make_name,
    planner_driver,
    ray_episodes,
    run_episode,
)
from coworld_rl.types import SCENARIO_FAMILIES

EPISODE_KEYS = (
    "steps",
    "return",
    "mean_reward",
    "collision",
    "at_fault",
    "offroad",
    "goal",
    "progress",
    "completion",
    "ttc",
    "comfort",
    "score",
)
SUMMARY_KEYS = ("collision", "at_fault", "offroad", "goal", "completion", "mean_reward", "ttc", "comfort", "score")
TABLE_COLUMNS = (
    ("collision", "coll. %"),
    ("offroad", "off-road %"),
    ("completion", "route compl. %"),
    ("mean_reward", "step reward"),
    ("score", "CL score"),
)


TRAFFIC_MODES = {"reactive": ("reactive",), "non-reactive": ("non-reactive",), "both": ("reactive", "non-reactive")}
"""``ClosedLoopConfig.traffic`` -> the traffic modes driven, the first one the table's main columns."""


@dataclass
class ClosedLoopEvalConfig:
    """``coworld-rl eval closed-loop`` (alias ``eval --closed-loop``) options."""

    planner: str = "all"
    """Comma-separated: ``log-replay``, ``constant-velocity``, ``pdm-closed``, checkpoint / run
    directories; ``all`` = the three reference planners plus every planner run found in ``runs``;
    ``NAME=RUN_A+RUN_B`` = one row over several training seeds (module doc)."""
    runs: str = "runs/tiny"
    """Where ``all`` looks for planner runs (``stage2``, ``stage3``, ``rl``, ``rl-closed``, ``sb3-ppo``,
    ``sb3-sac``)."""
    episodes: int = 4
    """Episodes per family."""
    families: tuple[str, ...] = SCENARIO_FAMILIES
    """Families to drive."""
    seed_start: int = 10_000_000
    """First TEST seed (``coworld-rl collect``'s tiny test seed range starts here)."""
    horizon_s: float = 0.0
    """Truncate episodes after this many seconds (0: the scenario's duration)."""
    out: str = "runs/eval"
    """Output directory (created)."""
    device: str = "cpu"
    """Device for checkpoint planners."""
    threads: int = 1
    """torch threads."""
    progress: bool = True
    """Show a progress bar."""
    workers: int = 1
    """Episode worker processes per planner (each loads the planner once; 1 = this process). Rows are the same either
    way."""
    batch: int = 32
    """Episodes driven in lockstep per process, one planner call per env step for all of them
    (:mod:`coworld_rl.eval.episodes`; 1 = one episode at a time). Rows are the same either way."""
    ray_address: str = ""
    """Drive the episodes as ``workers`` Ray tasks (``local``: a Ray instance started here; else a
    cluster address; "" = no Ray). Rows are the same as in-process."""
    against: str = ""
    """A planner's name (``stage3``, ``log-replay``, ...): every other planner's per-episode CL-score
    difference from it, paired by seed, with a bootstrap 95 % interval ("" = none)."""
    bootstrap: int = 2000
    """Bootstrap replicates of the CL-score intervals (resampling episodes within each family)."""
    traffic: str = "reactive"
    """``reactive`` (nuPlan's R: IDM/MOBIL traffic reacting to the ego), ``non-reactive`` (NR: the
    traffic replays the expert's own episode, ``PlanningEnv(reactive=False)``) or ``both`` (every
    planner drives both; the table gives NR, R and R - NR; the NR results go under ``--out/non-reactive``)."""

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"closed-loop: workers must be >= 1, got {self.workers}")
        if self.batch < 1:
            raise ValueError(f"closed-loop: batch must be >= 1, got {self.batch}")
        if self.bootstrap < 100:
            raise ValueError(f"closed-loop: bootstrap must be >= 100, got {self.bootstrap}")
        if self.episodes < 1:
            raise ValueError(f"closed-loop: episodes must be >= 1, got {self.episodes}")
        bad = [f for f in self.families if f not in SCENARIO_FAMILIES]
        if bad or not self.families:
            raise ValueError(f"closed-loop: families must be among {SCENARIO_FAMILIES}, got {self.families}")
        if self.horizon_s < 0:
            raise ValueError(f"closed-loop: horizon_s must be >= 0, got {self.horizon_s}")
        if not self.planner.strip():
            raise ValueError("closed-loop: planner must name at least one planner")
        if self.traffic not in TRAFFIC_MODES:
            raise ValueError(f"closed-loop: traffic must be one of {sorted(TRAFFIC_MODES)}, got {self.traffic!r}")


ClosedLoopConfig = ClosedLoopEvalConfig
"""Deprecated alias of :class:`ClosedLoopEvalConfig` (the closed-loop RL job's config is
:class:`~coworld_rl.rl.ppo.PPOJobConfig`)."""


def tiny() -> ClosedLoopEvalConfig:
    return ClosedLoopEvalConfig()


def full() -> ClosedLoopEvalConfig:
    return ClosedLoopEvalConfig(episodes=50, seed_start=100_000_000)


PRESETS = {"tiny": tiny, "full": full}


# ----------------------------------------------------------------------------------- episodes
def episode_plan(cfg: ClosedLoopEvalConfig) -> list[tuple[str, str, int]]:
    """``(family, variant, seed)`` of every episode: seeds ``seed_start + i``, variants in turn."""
    return [
        (f, VARIANTS[f][i % len(VARIANTS[f])], cfg.seed_start + i) for f in cfg.families for i in range(cfg.episodes)
    ]


def summarize(rows: list[dict]) -> dict:
    def means(sub):
        return {k: float(np.mean([float(r[k]) for r in sub])) for k in SUMMARY_KEYS} | {"episodes": len(sub)}

    fams = [f for f in SCENARIO_FAMILIES if any(r["family"] == f for r in rows)]
    return {"overall": means(rows), "by_scenario": {f: means([r for r in rows if r["family"] == f]) for f in fams}}


def _episodes(
    spec: str,
    driver: Driver,
    plan: list[tuple[str, str, int]],
    cfg: ClosedLoopConfig,
    references: dict,
    overrides: dict,
):
    """``(row, reference)`` per episode of ``plan``, in order: in this process, or spread over
    ``cfg.workers`` spawned processes (episodes are seeded and the planners deterministic, so the rows
    are the same)."""
    tasks = [(f, v, s, cfg.horizon_s, references.get(f"{f}/{v}/{s}"), overrides) for f, v, s in plan]
    if cfg.ray_address:
        yield from ray_episodes(spec, tasks, cfg.batch, cfg.ray_address, cfg.workers, cfg.device, cfg.threads)
        return
    if cfg.batch > 1 and (cfg.workers == 1 or len(plan) == 1):
        for _, row, ref in episodes(driver, tasks, cfg.batch):
            yield row, ref
        return
    if cfg.workers == 1 or len(plan) == 1:
        for task in tasks:
            yield _drive(driver, task)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(
        max_workers=min(cfg.workers, len(plan)),
        mp_context=mp.get_context("spawn"),
        initializer=_init_worker,
        initargs=(spec, cfg.device, cfg.threads),
    ) as pool:
        if cfg.batch == 1:
            yield from pool.map(_episode_task, tasks)
            return
        n = min(cfg.workers, len(plan))  # one contiguous share of the episodes per worker, batched there
        shares = [tasks[i * len(tasks) // n : (i + 1) * len(tasks) // n] for i in range(n)]
        for rows in pool.map(_batched_task, [(share, cfg.batch) for share in shares]):
            yield from rows


def evaluate(spec: str, cfg: ClosedLoopConfig, references: dict | None = None, **overrides) -> dict:
    """Closed-loop result of one planner: ``{planner, privileged, seeds, overall, by_scenario, episodes,
    reference}``; ``overrides`` are extra :class:`~coworld_rl.envs.planning.PlanningConfig` fields."""
    name, driver, privileged = make_driver(spec, cfg.device)
    plan = episode_plan(cfg)
    references = references if references is not None else {}
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(plan), desc=f"closed-loop {name}", unit="episode", file=sys.stderr)
    rows = []
    for row, ref in _episodes(spec, driver, plan, cfg, references, overrides):
        references[f"{row['family']}/{row['variant']}/{row['seed']}"] = ref
        rows.append(row)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(score=f"{np.mean([r['score'] for r in rows]):.3f}")
    if bar is not None:
        bar.close()
    summary = summarize(rows)
    summary["overall"].update(score_interval(rows, cfg.bootstrap))
    return {
        "planner": name,
        "privileged": privileged,
        "traffic": "reactive" if overrides.get("reactive", True) else "non-reactive",
        "episodes_per_family": cfg.episodes,
        "seed_start": cfg.seed_start,
        "horizon_s": cfg.horizon_s,
        **summary,
        "episodes": rows,
        "reference": {k: references[k] for k in sorted({f"{r['family']}/{r['variant']}/{r['seed']}" for r in rows})},
    }


# ----------------------------------------------------------------------------------- intervals
def _key(row: dict) -> tuple:
    return row["family"], row["variant"], row["seed"]


def seed_runs(res: dict) -> list[list[dict]]:
    """A result's episode rows per training seed (one list for a single planner)."""
    return res.get("runs") or [res["episodes"]]


def _score_matrix(runs: list[list[dict]], keys: list[tuple]) -> np.ndarray:
    """``(S, N)`` CL scores of the episodes ``keys`` (S = len(runs))."""
    by_key = [{_key(r): float(r["score"]) for r in rows} for rows in runs]
    return np.array([[b[k] for k in keys] for b in by_key], float)


def score_interval(
    rows: list[dict], reps: int = 2000, level: float = 0.95, runs: list[list[dict]] | None = None
) -> dict[str, float]:
    """``{"score_lo", "score_hi"}``: bootstrap interval of the mean CL score of ``rows`` (or of
    several training seeds' ``runs`` over the same episodes, seeds resampled as well)."""
    runs = runs or [rows]
    keys = [_key(r) for r in runs[0]]
    x = _score_matrix(runs, keys)
    families = [r["family"] for r in runs[0]]
    lo, hi = stats.bootstrap_ci(x, strata=families, reps=reps, rng=0, level=level, seed_rng=np.random.default_rng(1))
    return {"score_lo": lo, "score_hi": hi}


def paired_difference(base: dict, other: dict, reps: int = 2000, level: float = 0.95) -> dict[str, Any]:
    """``other - base`` CL score over the episodes both drove (same family, variant and seed),
    with a bootstrap interval resampling episode pairs within each family (and each row's training
    seeds, for pooled rows)."""
    a_runs, b_runs = seed_runs(base), seed_runs(other)
    common = set.intersection(*({_key(r) for r in rows} for rows in a_runs + b_runs))
    rows = [r for r in b_runs[0] if _key(r) in common]
    if not rows:
        raise ValueError(f"closed-loop: {other['planner']} and {base['planner']} drove no common episode")
    keys = [_key(r) for r in rows]
    xa, xb = _score_matrix(a_runs, keys), _score_matrix(b_runs, keys)
    draw = stats.draw_clusters(np.random.default_rng(0), len(rows), reps, [r["family"] for r in rows])
    seed_rng = np.random.default_rng(1)  # b's seeds are drawn before a's
    rep_b = stats.replicates(xb, draw, seed_draw=stats.draw_seeds(seed_rng, len(xb), reps))
    rep_a = stats.replicates(xa, draw, seed_draw=stats.draw_seeds(seed_rng, len(xa), reps))
    lo, hi = stats.interval(rep_b - rep_a, level)
    return {
        "a": base["planner"],
        "b": other["planner"],
        "episodes": len(rows),
        "seeds": [len(xa), len(xb)],
        "diff": float(xb.mean() - xa.mean()),
        "lo": lo,
        "hi": hi,
        "outside": bool(lo > 0 or hi < 0),
    }


def pool_seeds(name: str, members: list[dict], reps: int = 2000, specs: list[str] | None = None) -> dict:
    """One row from several training seeds' results on the same episodes: means over all their
    episodes (= the mean of the seeds' means), the seeds' CL scores and their std, and the
    seed-and-episode interval. ``specs``: the members' ``--planner`` entries (default: their names)."""
    keys = [{_key(r) for r in m["episodes"]} for m in members]
    if any(k != keys[0] for k in keys):
        raise ValueError(f"closed-loop: the seeds of {name} drove different episodes")
    runs = [m["episodes"] for m in members]
    summary = summarize([r for rows in runs for r in rows])
    for m in [summary["overall"], *summary["by_scenario"].values()]:
        m["episodes"] //= len(members)  # episodes per seed: every seed drove the same ones
    scores = [m["overall"]["score"] for m in members]
    summary["overall"].update(
        score_interval(runs[0], reps, runs=runs),
        score_std=float(np.std(scores, ddof=1)) if len(scores) > 1 else 0.0,
        seeds=len(members),
    )
    return {
        "planner": name,
        "privileged": any(m["privileged"] for m in members),
        "members": specs or [m["planner"] for m in members],
        "seed_scores": scores,
        "episodes_per_family": members[0]["episodes_per_family"],
        "seed_start": members[0]["seed_start"],
        "horizon_s": members[0]["horizon_s"],
        **summary,
        "runs": runs,
        "episodes": [r for rows in runs for r in rows],
    }


# ----------------------------------------------------------------------------------- tables
def _score_cell(m: dict) -> str:
    cell = f"{100 * m['score']:.1f}"
    if "score_std" in m:
        cell += f" ± {100 * m['score_std']:.1f}"
    if "score_lo" in m:
        cell += f" [{100 * m['score_lo']:.1f}, {100 * m['score_hi']:.1f}]"
    return cell


def render_table(results: list[dict], open_loop: dict[str, float] | None = None, bootstrap: int = 2000) -> str:
    """Markdown: one row per planner overall, then per family; open-loop PDMS beside where known.

    A result that carries its non-reactive twin (``res["non_reactive"]``, ``traffic="both"``) gets
    each rate as ``NR / R`` and the columns ``CL NR``, ``CL R`` and ``R − NR`` (overall: the paired
    difference with its 95 % bootstrap interval over episodes, within families) instead of ``CL score``."""
    open_loop = open_loop or {}
    both = any(r.get("non_reactive") for r in results)
    names = [c for k, c in TABLE_COLUMNS if k != "score" or not both]
    if both:
        names = [f"{c} NR / R" for c in names] + ["CL NR", "CL R", "R − NR"]
    head = "| planner | family | episodes | " + " | ".join(names) + " | open-loop PDMS |\n"
    head += "|---|---|---:|" + "---:|" * (len(names) + 1) + "\n"
    lines = []
    for res in results:
        label = res["planner"] + (" (privileged)" if res["privileged"] else "")
        if res.get("members"):
            label += f" ({len(res['members'])} seeds)"
        nr = res.get("non_reactive")
        for fam, m in [("all", res["overall"])] + list(res["by_scenario"].items()):
            m_nr = (nr["overall"] if fam == "all" else nr["by_scenario"].get(fam)) if nr else None
            cells = []
            for key, _ in TABLE_COLUMNS:
                if key == "score":
                    continue
                fmt = (lambda v: f"{v:.3f}") if key == "mean_reward" else (lambda v: f"{100 * v:.1f}")  # noqa: E731
                if not both:
                    cells.append(fmt(m[key]))
                else:
                    cells.append("—" if m_nr is None else f"{fmt(m_nr[key])} / {fmt(m[key])}")
            if not both:
                cells.append(_score_cell(m))
            elif m_nr is None:
                cells += ["—", _score_cell(m), "—"]
            else:
                diff = f"{100 * (m['score'] - m_nr['score']):+.1f}"
                if fam == "all":
                    d = paired_difference(nr, res, bootstrap)
                    diff = f"{100 * d['diff']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]"
                cells += [_score_cell(m_nr), _score_cell(m), diff]
            ol = open_loop.get(res["planner"]) if fam == "all" else None
            lines.append(
                f"| {label} | {fam} | {m['episodes']} | "
                + " | ".join(cells)
                + f" | {'' if ol is None else f'{100 * ol:.1f}'} |"
            )
    ranking = sorted(results, key=lambda r: -r["overall"]["score"])
    pooled = [r for r in results if r.get("members")]
    if pooled:  # the seeds behind each pooled row
        lines.append("\nCL score ± std over training seeds [95 % bootstrap over seeds and episodes]; per seed:")
        lines += [
            f"- {r['planner']}: "
            + ", ".join(
                f"seed{i} ({make_name(m)}) {100 * v:.1f}"
                for i, (m, v) in enumerate(zip(r["members"], r["seed_scores"]))
            )
            for r in pooled
        ]
    text = head + "\n".join(lines) + "\n\nClosed-loop ranking (CL score): " + " > ".join(r["planner"] for r in ranking)
    known = [r for r in results if r["planner"] in open_loop]
    if len(known) > 1:
        text += "\nOpen-loop ranking (PDMS): " + " > ".join(
            r["planner"] for r in sorted(known, key=lambda r: -open_loop[r["planner"]])
        )
    return text + "\n"


def _open_loop_pdms(out: Path) -> float | None:
    p = out / "summary.json"
    if not p.exists():
        return None
    try:
        return float(json.loads(p.read_text())["overall"]["pdms"])
    except (KeyError, ValueError, TypeError):
        return None


RUN_PLANNERS = ("stage2", "stage3", "rl", "rl-closed", "sb3-ppo", "sb3-sac")


def planner_specs(cfg: ClosedLoopEvalConfig) -> list[str]:
    """The ``--planner`` entries; ``all`` expands to the reference planners and the runs found."""
    specs = []
    for s in (x.strip() for x in cfg.planner.split(",")):
        if s == "all":
            specs += ["log-replay", "constant-velocity", "pdm-closed"]
            specs += [
                str(Path(cfg.runs) / r)
                for r in RUN_PLANNERS
                if (Path(cfg.runs) / r / "checkpoint" / "meta.json").exists()
            ]
        elif s:
            specs.append(s)
    return specs


def planner_rows(cfg: ClosedLoopEvalConfig) -> list[tuple[str | None, list[str]]]:
    """``(name, member specs)`` per table row: ``NAME=A+B`` is one row of several training seeds;
    any other entry is its own row (name None: the planner's own name)."""
    rows: list[tuple[str | None, list[str]]] = []
    for spec in planner_specs(cfg):
        if "=" not in spec or Path(spec).exists():
            rows.append((None, [spec]))
            continue
        name, members = (x.strip() for x in spec.split("=", 1))
        parts = [m.strip() for m in members.split("+")]
        if not name or "/" in name or not all(parts):
            raise ValueError(
                f"closed-loop: --planner entry {spec!r} must read NAME=RUN_A+RUN_B (a name without '/', "
                "then one or more planners joined by '+')"
            )
        rows.append((name, parts))
    return rows


def result_key(spec: str, cfg: ClosedLoopEvalConfig, overrides: dict) -> dict:
    """What defines one planner's closed-loop result: the planner (a checkpoint by its weights'
    sha256), the episodes and the env overrides. A stored result with the same key is reused."""
    planner: dict[str, Any] = {"spec": spec}
    if Path(spec).exists():
        weights = _weights_of(Path(spec))
        planner = {"spec": str(Path(spec).resolve()), "sha256": sha256_of(weights) if weights.is_file() else None}
    return json_key(
        planner=planner,
        episodes=cfg.episodes,
        families=cfg.families,
        seed_start=cfg.seed_start,
        horizon_s=cfg.horizon_s,
        overrides=overrides,
    )


def _stored(path: Path, key: dict) -> dict | None:
    try:
        res = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return res if res.get("key") == key else None


def run(cfg: ClosedLoopEvalConfig, planners: Sequence[str] | None = None, **overrides) -> list[dict]:
    """Drive every planner; one result per table row. ``planners``: the entries to drive, as a list
    (e.g. checkpoint folders; each its own row), instead of ``cfg.planner``'s comma-separated text.
    ``overrides`` are extra PlanningConfig fields (an env ``horizon_s`` there becomes
    ``cfg.horizon_s``: the episodes and the expert reference share one horizon)."""
    import dataclasses

    import torch

    if "horizon_s" in overrides:
        h = float(overrides.pop("horizon_s"))
        if cfg.horizon_s and cfg.horizon_s != h:
            raise ValueError(f"closed-loop: horizon_s {cfg.horizon_s} and the env override horizon_s {h} differ")
        cfg = dataclasses.replace(cfg, horizon_s=h)
    torch.set_num_threads(cfg.threads)
    rows = planner_rows(cfg) if planners is None else [(None, [str(p)]) for p in planners]
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    references: dict = {}
    results, open_loop = [], {}

    def drive(spec: str, where: Path, env_overrides: dict) -> dict:
        key = result_key(spec, cfg, env_overrides)
        res = _stored(where / "closed_loop.json", key)
        if res is not None:  # finished before with the same planner and episodes: reuse it
            print(f"closed-loop {res['planner']}: finished in {where}, reused", file=sys.stderr)
        else:
            res = evaluate(spec, cfg, references, **env_overrides) | {"key": key}
            where.mkdir(parents=True, exist_ok=True)
            atomic_write_json(where / "closed_loop.json", res)
        references.update(res["reference"])  # the expert drives itself alike in both traffic modes
        return res

    modes = TRAFFIC_MODES[cfg.traffic]
    for name, members in rows:
        per_mode = {}
        for mode in modes:
            # the reactive overrides stay as they were (stored results keep their keys)
            env_overrides = overrides if mode == "reactive" else {**overrides, "reactive": False}
            base = out if mode == modes[0] else out / "non-reactive"
            if name is None:
                where = base if len(rows) == 1 else base / make_name(members[0])
                res = drive(members[0], where, env_overrides)
                pdms = _open_loop_pdms(where) if mode == modes[0] else None
                if pdms is not None:
                    open_loop[res["planner"]] = pdms
            else:
                seeds = [drive(spec, base / name / f"seed{i}", env_overrides) for i, spec in enumerate(members)]
                res = pool_seeds(name, seeds, cfg.bootstrap, specs=members) | {"traffic": mode}
                atomic_write_json(base / name / "closed_loop.json", res)
            per_mode[mode] = res
        res = per_mode[modes[0]]
        if len(modes) > 1:
            res = res | {"non_reactive": per_mode["non-reactive"]}
        results.append(res)
    text = (
        f"Closed loop: {cfg.episodes} episodes per family, seeds from {cfg.seed_start}; {cfg.traffic} traffic.\n\n"
        + render_table(results, open_loop, cfg.bootstrap)
    )
    if cfg.against:
        base = [r for r in results if r["planner"] == cfg.against]
        if not base:
            raise SystemExit(
                f"closed-loop: --against {cfg.against!r} is not among the planners "
                f"({', '.join(r['planner'] for r in results)})"
            )
        text += f"\nCL score against {cfg.against}, paired by episode (95 % bootstrap within families):\n"
        for r in results:
            if r is not base[0]:
                d = paired_difference(base[0], r, cfg.bootstrap)
                verdict = "a real difference" if d["outside"] else "not resolved"
                seeds = f" and {d['seeds'][0]} vs {d['seeds'][1]} training seeds" if max(d["seeds"]) > 1 else ""
                text += (
                    f"- {d['b']} - {d['a']}: {100 * d['diff']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}] "
                    f"over {d['episodes']} episodes{seeds}, {verdict}\n"
                )
    atomic_write_bytes(out / "closed_loop.md", text.encode())
    print(text)
    return results


def parse(argv: list[str] | None = None) -> ClosedLoopEvalConfig:
    """The job's config from a command line (``--preset NAME`` plus field overrides)."""
    return cli(PRESETS, argv, prog="coworld-rl eval closed-loop", description=__doc__.split("\n\n")[0])


def main(argv: list[str] | None = None) -> int:
    run(parse(argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
