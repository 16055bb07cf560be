"""``coworld-rl sweep``: reward-ablation sweeps — RL from one start checkpoint for every reward variant × seed.

::

    coworld-rl sweep --rewards pdms,ep-heavy,collision-only --seeds 3 --from runs/tiny/stage3 \\
        [--data data/tiny] [--out runs/tiny/sweep] [--rl.iterations 10] [--ray-address local|HOST:PORT]
    coworld-rl sweep --rewards pdms --vary "default; sde.noise_level=0.5; grpo.train_steps=3" --seeds 2

``--vary`` makes it an RL-knob sweep: every reward is crossed with every row of overrides of the
RL config (``;`` between rows, ``,`` between the fields of one row), and ``--select-on val``
reports each row's val PDMS difference from the first row with its interval, so knobs are chosen
on val and the test table only reports them.

Every trial is the ordinary RL job (``coworld_rl.rl.grpo.run`` with a :class:`RLConfig` whose
``reward``, ``seed`` and ``out`` are the trial's), then its planner is scored on the test split
(every trial on the same scenes) into ``OUT/trials/<variant>-s<seed>/scenes.csv``. The start
checkpoint is scored once as the ``w/o RL`` row. A trial whose ``trial.json`` holds the same key
(variant, seed, RL config, start, data) is skipped on re-run.

Outputs: ``OUT/sweep.json`` (per variant and metric: mean, std over seeds, the 95 % two-level
bootstrap interval; adjacent-pair PDMS differences), ``OUT/sweep.md`` (the table) and
``OUT/plots/sweep.png`` (sub-metrics per variant with the intervals).

Trials run in this process, one after the other, by default. ``--ray-address local`` runs them as
Ray Tune trials on this machine, ``--ray-address HOST:PORT`` on a running Ray cluster (the
optional extra ``ray``: ``pip install 'coworld-rl[ray]'``); the cluster's workers must see the
same paths (a shared file system), since each trial writes its folder itself.
"""

from __future__ import annotations

import hashlib
import re
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from coworld_rl.checkpoint import find_checkpoint
from coworld_rl.config import apply_overrides, cli
from coworld_rl.data import atomic_write_bytes, atomic_write_json
from coworld_rl.models.registry import planner_from_checkpoint
from coworld_rl.plots.bars import metric_bars
from coworld_rl.rewards.shaping import reward_config
from coworld_rl.rl import grpo
from coworld_rl.rl.grpo import RLConfig
from coworld_rl.rl.grpo import full as rl_full
from coworld_rl.rl.grpo import tiny as rl_tiny
from coworld_rl.workflows import stats, trials


@dataclass
class SweepConfig(trials.TableJobConfig):
    """RL for every reward variant × training seed from one start checkpoint."""

    rewards: str = "pdms,ep-heavy,collision-only"
    """Comma-separated reward variants (``coworld_rl.rewards.shaping.VARIANTS``) or formulas such as
    ``nc*dac*(2*ep+ttc)``."""
    seeds: int = 3
    start: Path = Path("runs/tiny/stage3")
    """Start checkpoint (a Stage 3 run or checkpoint folder); ``--from`` on the command line."""
    out: Path = Path("runs/tiny/sweep")
    """Sweep folder: ``trials/``, ``sweep.json``, ``sweep.md``, ``plots/``."""
    rl: RLConfig = field(default_factory=rl_tiny)
    """RL settings of every trial (``--rl.iterations 10``); ``stage3``, ``data``, ``out``, ``seed``, ``reward`` are set
    per trial."""
    rl_check_scenes: int = 8
    """Test scenes of the RL job's own before/after check (the sweep scores every trial itself)."""
    ray_address: str = ""
    """``""`` in-process; ``local`` a local Ray instance; ``HOST:PORT`` a Ray cluster (Ray Tune trials)."""
    ray_cpus_per_trial: float = 1.0
    """CPUs Ray reserves per trial."""
    vary: str = ""
    """RL-knob rows crossed with every reward: ``;``-separated rows of ``field=value`` overrides of the RL config, e.g.
    ``default; sde.noise_level=0.5; grpo.train_steps=3,lr=3e-4`` (``default`` is the unchanged config). Empty: one row
    per reward."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.start = Path(self.start)
        if not self.variants():
            raise ValueError(f"SweepConfig.rewards names no variant: {self.rewards!r}")
        for v in self.variants():
            reward_config(v)  # a bad name or formula fails here, before any training
        for knobs in self.knob_rows():
            apply_overrides(self.rl, knobs, where="sweep --vary", frozen=PER_TRIAL)  # bad knobs fail here too
        if len(set(self.knob_rows())) != len(self.knob_rows()):
            raise ValueError(f"SweepConfig.vary repeats a row: {self.vary!r}")
        if self.bootstrap < 100:
            raise ValueError(f"SweepConfig.bootstrap must be >= 100, got {self.bootstrap}")

    def variants(self) -> list[str]:
        return [v.strip() for v in self.rewards.split(",") if v.strip()]

    @property
    def knob_sweep(self) -> bool:
        """Whether ``--vary`` is given (rows are knob settings, judged against the first)."""
        return bool(self.vary.strip())

    def knob_rows(self) -> list[str]:
        """The ``--vary`` rows, normalised (``""`` is the unchanged config)."""
        rows = [", ".join(t.strip() for t in r.split(",") if t.strip()) for r in self.vary.split(";")]
        return [("" if r == "default" else r) for r in rows] if self.knob_sweep else [""]

    def rows(self) -> list[tuple[str, str, str]]:
        """``(name, reward, knobs)`` per table row: rewards x knob rows."""
        knobs, rewards = self.knob_rows(), self.variants()
        out = []
        for r in rewards:
            for k in knobs:
                if not self.knob_sweep:
                    name = r
                elif len(rewards) == 1:
                    name = k or "default"
                else:
                    name = f"{r} {k or 'default'}"
                out.append((name, r, k))
        return out


PER_TRIAL = ("stage3", "data", "out", "seed", "reward", "eval_limit", "threads")
"""RL fields the sweep sets per trial (``--vary`` may not)."""


def tiny() -> SweepConfig:
    return SweepConfig()


def full() -> SweepConfig:
    return SweepConfig(
        start=Path("runs/full/stage3"), data=Path("data/full"), out=Path("runs/full/sweep"), rl=rl_full(), threads=0
    )


PRESETS = {"tiny": tiny, "full": full}


def slug(variant: str, knobs: str = "") -> str:
    """A folder name for a row: the reward's name, or ``formula-<hash>`` for a formula, then
    ``-<knobs>`` for ``--vary`` overrides (``=`` and ``,`` replaced; hashed when long)."""
    name = (
        variant
        if re.fullmatch(r"[a-z0-9-]+", variant)
        else "formula-" + hashlib.sha256(variant.encode()).hexdigest()[:8]
    )
    if not knobs:
        return name
    tail = re.sub(r"[^A-Za-z0-9._+-]+", "_", knobs.replace("=", "-").replace(", ", "+"))
    if len(tail) > 60:
        tail = "knobs-" + hashlib.sha256(knobs.encode()).hexdigest()[:8]
    return f"{name}-{tail}"


def trial_spec(cfg: SweepConfig, name: str, variant: str, knobs: str, seed: int) -> dict[str, Any]:
    """Everything one trial needs, as plain data (Ray ships it to a worker)."""
    folder = (cfg.out / "trials" / f"{slug(variant, knobs)}-s{seed}").resolve()
    rl = apply_overrides(cfg.rl, knobs, where="sweep --vary", frozen=PER_TRIAL)
    rl = replace(
        rl,
        stage3=find_checkpoint(cfg.start).resolve(),
        data=cfg.data.resolve(),
        out=folder,
        seed=seed,
        reward=reward_config(variant),
        eval_limit=cfg.rl_check_scenes,
        threads=cfg.threads or cfg.rl.threads,
    )
    return {
        "folder": str(folder),
        "variant": name,
        "seed": seed,
        "rl": rl,
        "split": cfg.split,
        "eval_limit": cfg.eval_limit,
        "data": str(cfg.data.resolve()),
    }


def score_on(spec: dict[str, Any], split: str) -> list[dict]:
    """A finished trial's RL planner scored on another split (``select_on``), stored beside it."""
    folder = Path(spec["folder"])
    key = trials.trial_key(kind="sweep-select", rl=spec["rl"], split=split, eval_limit=spec["eval_limit"])
    return trials.run_trial(
        folder / f"eval-{split}",
        key,
        lambda: trials.score_rows(
            planner_from_checkpoint(folder / "rl", spec["rl"].device),
            trials.eval_scenes(spec["data"], split, limit=spec["eval_limit"]),
        ),
        split,
    )


def run_one(spec: dict[str, Any]) -> list[dict]:
    """One trial (RL, then score the RL planner); skipped when already finished with the same key."""
    rl: RLConfig = spec["rl"]
    key = trials.trial_key(
        kind="sweep",
        variant=spec["variant"],
        seed=spec["seed"],
        rl=rl,
        split=spec["split"],
        eval_limit=spec["eval_limit"],
    )

    def work():
        print(f"\n=== sweep: {spec['variant']} seed {spec['seed']} ===", flush=True)
        grpo.run(rl)
        scenes = trials.eval_scenes(spec["data"], spec["split"], limit=spec["eval_limit"])
        return trials.score_rows(planner_from_checkpoint(Path(rl.out) / "rl", rl.device), scenes)

    return trials.run_trial(Path(spec["folder"]), key, work, spec["split"])


def _run_ray(cfg: SweepConfig, specs: list[dict]) -> list[list[dict]]:
    try:
        import ray
        from ray import tune
    except ImportError as e:
        raise SystemExit("sweep: --ray-address needs Ray Tune (pip install 'coworld-rl[ray]')") from e

    def trainable(config: dict) -> dict:
        runner = run_one
        if "runner" in config["spec"]:  # a test's stand-in trial, by module:function (a Ray worker imports it)
            import importlib

            module, func = config["spec"]["runner"].split(":")
            runner = getattr(importlib.import_module(module), func)
        rows = runner(config["spec"])
        return {"pdms": sum(r["pdms"] for r in rows) / len(rows)}

    ray.init(
        address=None if cfg.ray_address == "local" else cfg.ray_address,
        ignore_reinit_error=True,
        include_dashboard=False,
        log_to_driver=True,
    )
    tuner = tune.Tuner(
        tune.with_resources(trainable, {"cpu": cfg.ray_cpus_per_trial}),
        param_space={"spec": tune.grid_search(specs)},
        run_config=tune.RunConfig(name="sweep", storage_path=str((cfg.out / "ray").resolve()), verbose=1),
    )
    try:
        results = tuner.fit()
    finally:
        if cfg.ray_address == "local":
            ray.shutdown()
    errors = [r.error for r in results if r.error is not None]
    if errors:
        raise SystemExit(f"sweep: {len(errors)} Ray trial(s) failed; first: {errors[0]}")
    # every trial wrote its folder; read them back in the order of the specs (run_one skips finished ones)
    return [run_one(s) for s in specs]


def run(cfg: SweepConfig) -> dict:
    rows = cfg.rows()
    variants = [name for name, _, _ in rows]
    specs = [trial_spec(cfg, name, r, k, s) for name, r, k in rows for s in range(cfg.seeds)]
    scenes = trials.eval_scenes(cfg.data, cfg.split, limit=cfg.eval_limit)
    start = find_checkpoint(cfg.start).resolve()
    base_key = trials.trial_key(
        kind="start", start=start, split=cfg.split, eval_limit=cfg.eval_limit, data=cfg.data.resolve()
    )
    base = trials.run_trial(
        cfg.out / "trials" / "start",
        base_key,
        lambda: trials.score_rows(planner_from_checkpoint(start, cfg.rl.device), scenes),
        cfg.split,
    )
    rows_of = _run_ray(cfg, specs) if cfg.ray_address else [run_one(s) for s in specs]
    table_rows: dict[str, list] = {"w/o RL (start)": [base]}
    for i, v in enumerate(variants):
        table_rows[v] = rows_of[i * cfg.seeds : (i + 1) * cfg.seeds]
    # a knob sweep judges every row against its first (the default); a reward sweep reads down the rows
    st = stats.table_stats(table_rows, reps=cfg.bootstrap, against=variants[0] if cfg.knob_sweep else None)
    kind = "RL-knob sweep" if cfg.knob_sweep else "Reward sweep"
    title = (
        f"{kind} from `{start}`: {cfg.seeds} training seed(s) per variant, RL "
        f"{cfg.rl.iterations} iterations x {cfg.rl.scenes_per_iter} scenes x G={cfg.rl.group_size}, split "
        f"`{cfg.split}`."
    )
    text = stats.markdown_table(st, title=title, split=cfg.split)
    selection = None
    if cfg.select_on and trials.has_split(cfg.data, cfg.select_on):
        picked = {
            v: [score_on(s, cfg.select_on) for s in specs[i * cfg.seeds : (i + 1) * cfg.seeds]]
            for i, v in enumerate(variants)
        }
        text += "\n" + trials.pick_line(picked, cfg.select_on)
        if len(picked) > 1:  # every row against the first on the choice split: is the pick resolved?
            selection = stats.table_stats(picked, reps=cfg.bootstrap, against=variants[0])
            text += "\n" + stats.markdown_table(
                selection, split=cfg.select_on, title=f"The same rows on `{cfg.select_on}` (the split that chooses):"
            )
    elif cfg.select_on:
        text += f"\nNo `{cfg.select_on}` split in {cfg.data}: no variant is chosen.\n"
    cfg.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(
        cfg.out / "sweep.json",
        {
            "start": str(start),
            "variants": variants,
            "seeds": cfg.seeds,
            "vary": cfg.knob_rows() if cfg.knob_sweep else [],
            "rl": trials.trial_key(rl=cfg.rl)["rl"],
            **st,
            **({"selection": {"split": cfg.select_on, **selection}} if selection else {}),
        },
    )
    atomic_write_bytes(cfg.out / "sweep.md", text.encode())
    metric_bars(st["rows"], cfg.out / "plots" / "sweep.png", title=f"{kind}: {cfg.split} sub-metrics per row")
    print("\n" + text)
    return st


def main(argv: list[str] | None = None) -> int:
    args = [
        "--start" if a == "--from" else ("--start=" + a[7:] if a.startswith("--from=") else a)
        for a in (sys.argv[1:] if argv is None else argv)
    ]
    cfg = cli(PRESETS, args, prog="coworld-rl sweep", description=__doc__.split("\n\n")[0])
    run(cfg)
    return 0
