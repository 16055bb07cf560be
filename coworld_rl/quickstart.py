"""``coworld-rl quickstart``: the whole pipeline on one preset, ending in a PDMS table.

Steps (each is the ordinary subcommand, run in this process with the same preset; each one
resumes or skips work that is already done, so a second quickstart is quick)::

    collect            scenes -> DATA (shards, manifest, metric cache, challenging lists)
    baselines          eval log replay, constant velocity, PDM-Closed on the test split
    vae, stage1        Wan VAE, then the action-conditioned world model         OUT/{vae,stage1}
    teachers, stage2   JEPA + geometry teachers, then the expert-token VLM      OUT/{teachers,stage2}
    stage3             HMEF diffusion planner on the frozen Stage 2 features    OUT/stage3
    rl                 GRPO over the HMEF denoising chain                       OUT/rl
    eval               VLM only (Stage 2), HMEF w/o RL (Stage 3), HMEF w/ RL
    plots              training curves, bird's-eye views, metric bars, world-model strips   OUT/plots

With ``--lanes 2`` (the default) a second process runs Stage 1's text encoding, ``teachers`` and
``baselines`` beside ``vae`` and Stage 1's training, then Stage 1's test rows beside ``stage2``:
none of them reads what the other lane is making, and each lane keeps to one torch thread (the
two-thread steps after ``stage2`` get both cores back). One thread changes the VAE's and Stage 1's
weights in the last bits (torch's reductions depend on the thread count), so ``--lanes 1`` and
``--lanes 2`` train slightly different models and give rows that differ within the training-seed
spread (README, "The main job's table").

The final table (paper Table 1 and Table 2 layouts) is printed and written to
``OUT/results.md`` with ``OUT/results.json`` (with the step times); ``coworld-rl plot OUT``
redraws the figures. ``--tensorboard`` also logs every training step to ``OUT/<stage>/tensorboard``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from coworld_rl.config import cli
from coworld_rl.data import atomic_write_bytes, atomic_write_json

STEPS = ("collect", "baselines", "vae", "stage1", "teachers", "stage2", "stage3", "rl", "eval", "plots")

# (row name, eval folder under OUT/eval, --planner value relative to OUT or a reference name). The
# eval step scores every run folder below that exists: the pipeline trains stage2, stage3 and rl;
# closed-loop RL and the SB3 baselines get their rows once trained into OUT
# (`coworld-rl rl --mode closed-loop`, `coworld-rl baseline sb3`), by `quickstart --steps eval`.
ROWS = (
    ("Log replay (human)", "log-replay", "log-replay"),
    ("Constant velocity", "constant-velocity", "constant-velocity"),
    ("PDM-Closed-style", "pdm-closed", "pdm-closed"),
    ("VLM only (Stage 2)", "stage2", "@stage2"),
    ("HMEF w/o RL (Stage 3)", "stage3", "@stage3"),
    ("HMEF w/ RL", "rl", "@rl"),
    ("HMEF w/ closed-loop RL", "rl-closed", "@rl-closed"),
    ("SB3 PPO (from scratch)", "sb3-ppo", "@sb3-ppo"),
    ("SB3 SAC (from scratch)", "sb3-sac", "@sb3-sac"),
)


@dataclass
class QuickstartConfig:
    """The whole pipeline on one preset."""

    preset: str = "tiny"
    """Preset passed to every step (``tiny`` or ``full``)."""
    data: Path = Path("data/tiny")
    """Scene data directory."""
    out: Path = Path("runs/tiny")
    """Run folder holding every stage."""
    steps: tuple[str, ...] = STEPS
    """Steps to run, in pipeline order (a subset skips the others)."""
    device: str = "cpu"
    """Torch device for training and evaluation."""
    extra: dict[str, list[str]] = field(default_factory=dict)
    """Extra flags per step, e.g. ``{"rl": ["--iterations", "10"]}``."""
    tensorboard: bool = False
    """Also write TensorBoard logs (``OUT/<stage>/tensorboard``) from every training step."""
    lanes: int = 2
    """1 runs the steps one after another; 2 runs ``teachers``, ``baselines`` and Stage 1's text
    encoding in a second process beside ``vae`` and ``stage1`` (one torch thread per lane; its
    output goes to ``OUT/quickstart-lane2.log``). Nothing on either lane reads the other's work
    before ``stage2``."""

    def __post_init__(self) -> None:
        unknown = [s for s in self.steps if s not in STEPS]
        if unknown:
            raise ValueError(f"QuickstartConfig.steps has unknown step(s) {unknown}; choose from {STEPS}")
        if self.lanes not in (1, 2):
            raise ValueError(f"QuickstartConfig.lanes must be 1 or 2, got {self.lanes}")


def tiny() -> QuickstartConfig:
    return QuickstartConfig()


def full() -> QuickstartConfig:
    return QuickstartConfig(preset="full", data=Path("data/full"), out=Path("runs/full"), device="cuda")


PRESETS = {"tiny": tiny, "full": full}


def _argv(cfg: QuickstartConfig, step: str) -> tuple[str, list[str]]:
    """(module:function, argv) of one pipeline step."""
    d, o = str(cfg.data), str(cfg.out)
    common = ["--preset", cfg.preset, "--data", d, "--out", o, "--device", cfg.device]
    table = {
        "collect": ("coworld_rl.envs.collect:main", ["--preset", cfg.preset, "--out", d]),
        "vae": ("coworld_rl.pretrain.vae:main", common),
        "stage1": ("coworld_rl.pretrain.stage1:main", common + ["--vae", f"{o}/vae"]),
        "teachers": ("coworld_rl.pretrain.teachers:main", common),
        "stage2": ("coworld_rl.pretrain.stage2:main", common + ["--teachers", f"{o}/teachers", "--stage1", f"{o}/stage1"]),
        "stage3": ("coworld_rl.pretrain.stage3:main", common + ["--stage2", f"{o}/stage2", "--teachers", f"{o}/teachers"]),
        "rl": ("coworld_rl.rl.train:main", common + ["--stage3", f"{o}/stage3"]),
    }
    target, argv = table[step]
    return target, argv + cfg.extra.get(step, [])


def _call(target: str, argv: list[str]) -> None:
    import importlib

    module, func = target.split(":")
    code = getattr(importlib.import_module(module), func)(argv)
    if code:
        raise SystemExit(f"quickstart: `{target} {' '.join(argv)}` exited with {code}")


def _eval(cfg: QuickstartConfig, folder: str, planner: str) -> None:
    spec = str(cfg.out / planner[1:]) if planner.startswith("@") else planner
    _call("coworld_rl.eval.evaluate:main", ["--preset", cfg.preset, "--planner", spec, "--data", str(cfg.data),
                                            "--split", "test", "--out", str(cfg.out / "eval" / folder),
                                            "--device", cfg.device] + cfg.extra.get("eval", []))


def results_table(out: Path) -> tuple[str, dict]:
    """Table 1 / Table 2 rows from every ``OUT/eval/*/summary.json`` that exists."""
    from coworld_rl.eval.tables import PRIVILEGED_NOTE, row_name, table1, table2

    rows, found = [], {}
    for name, folder, _ in ROWS:
        path = out / "eval" / folder / "summary.json"
        extras = out / "eval" / folder / "extras.json"
        if not path.is_file():
            continue
        summary = json.loads(path.read_text())
        metrics = dict(summary["overall"])
        if extras.is_file():
            metrics.update(json.loads(extras.read_text())["overall"])
        name = row_name(name, bool(summary.get("privileged")))
        rows.append((name, metrics))
        found[name] = {"count": summary["count"], "episodes": summary.get("episodes"),
                       "pdms_ci95": summary.get("pdms_ci95"), **metrics}
    n = next(iter(found.values()))["count"] if found else 0
    episodes = next(iter(found.values())).get("episodes") if found else None
    ci = "\n".join(f"- {name}: PDMS 95% interval [{100 * r['pdms_ci95'][0]:.1f}, {100 * r['pdms_ci95'][1]:.1f}]"
                   for name, r in found.items() if r.get("pdms_ci95"))
    where = f"{n} scenes" + (f" from {episodes} episodes" if episodes else "")
    text = (f"Tiny-preset results on the challenging test split ({where}), values x100.\n\n"
            "## Table 1 layout (NAVSIM v1, PDMS)\n\n" + table1(rows)
            + "\n\n## Table 2 layout (NAVSIM v2, EPDMS)\n\n" + table2(rows)
            + f"\n\n{PRIVILEGED_NOTE}\n" + (f"\nEpisode-clustered bootstrap intervals:\n\n{ci}\n" if ci else ""))
    return text, found


def _loadavg() -> str:
    """The 1/5/15-minute load averages (step times mean little without them on a shared machine)."""
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return ""


def _plots(cfg: QuickstartConfig) -> None:
    from coworld_rl.plots.run import PlotConfig, run_plots

    run_plots(PlotConfig(run=cfg.out, data=cfg.data, device=cfg.device))


LANE2 = ("text", "teachers", "baselines")
"""What ``lanes=2`` runs in the second process while the first runs vae then Stage 1's training:
``text`` (Stage 1's prompt states into the text cache; Stage 1 waits for it), then the two steps
that read only the data; then, beside stage2, ``stage1-metrics`` (Stage 1's test rows)."""


def _step(cfg: QuickstartConfig, step: str, text_ready=None) -> None:
    if step == "baselines":
        for _, folder, planner in ROWS[:3]:
            _eval(cfg, folder, planner)
    elif step == "eval":
        for _, folder, planner in ROWS[3:]:
            if (cfg.out / planner[1:] / "checkpoint" / "meta.json").is_file():  # a trained run (not a killed first step)
                _eval(cfg, folder, planner)
    elif step == "plots":
        _plots(cfg)
    elif step == "stage1-train":
        from coworld_rl.pretrain.stage1 import train_main

        if train_main(_argv(cfg, "stage1")[1], text_ready=text_ready):
            raise SystemExit("quickstart: Stage 1's training failed")
    elif step in ("text", "stage1-metrics"):
        _call(f"coworld_rl.pretrain.stage1:{'warm_text' if step == 'text' else 'metrics_main'}", _argv(cfg, "stage1")[1])
    else:
        _call(*_argv(cfg, step))


def _timed(cfg: QuickstartConfig, step: str, text_ready=None) -> tuple[float, str]:
    """Run one step; (seconds, load average after it)."""
    t0 = time.time()
    print(f"\n=== quickstart: {step} ===", flush=True)
    _step(cfg, step, text_ready)
    return round(time.time() - t0, 1), _loadavg()


def _lane2_init(log: str) -> None:
    """The second lane's process: its output (file descriptors 1 and 2, so tqdm and warnings too)
    goes to ``log``, and torch keeps to one thread."""
    import os
    import sys

    import torch

    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
        os.dup2(fd, stream.fileno())
    torch.set_num_threads(1)


def _one_thread(cfg: QuickstartConfig) -> QuickstartConfig:
    """``cfg`` with ``--threads 1`` for vae and stage1 (unless ``extra`` sets their threads)."""
    import dataclasses

    extra = {k: list(v) for k, v in cfg.extra.items()}
    for step in ("vae", "stage1"):
        if not any(a.startswith("--threads") for a in extra.get(step, [])):
            extra[step] = extra.get(step, []) + ["--threads", "1"]
    return dataclasses.replace(cfg, extra=extra)


def run(cfg: QuickstartConfig) -> dict:
    import os
    from concurrent.futures import ProcessPoolExecutor

    from coworld_rl.runlog import TENSORBOARD_ENV

    if cfg.tensorboard:
        os.environ[TENSORBOARD_ENV] = "1"
    timings: dict[str, float] = {}
    loads: dict[str, str] = {}
    side = [s for s in LANE2 if s in cfg.steps or (s == "text" and "stage1" in cfg.steps)] if cfg.lanes == 2 else []
    if side in ([], ["text"]):  # nothing to run beside vae and stage1: one lane, torch's own threads
        side = []
    main_cfg = _one_thread(cfg) if side else cfg
    pool, futures = None, {}
    t_start = time.time()

    def wait(*steps: str) -> None:
        for s in steps:
            if s in futures:
                timings[s], loads[s] = futures.pop(s).result()

    try:
        for step in STEPS:
            if side and pool is None and step != "collect":  # the data is there: start the second lane
                import multiprocessing

                cfg.out.mkdir(parents=True, exist_ok=True)
                log = cfg.out / "quickstart-lane2.log"
                pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                           initializer=_lane2_init, initargs=(str(log),))
                futures = {s: pool.submit(_timed, main_cfg, s) for s in side}
                print(f"\nquickstart: {', '.join(side)} run in a second process beside vae and stage1 (log: {log})",
                      flush=True)
            if step == "stage2":  # it reads the teachers; the baselines leave the core to Stage 1's test rows
                wait(*side)
            if STEPS.index(step) > STEPS.index("stage2"):  # two-thread steps: the second core is theirs again
                wait(*side, "stage1-metrics")
            if step not in cfg.steps or step in side:
                continue
            if step == "stage1" and side:
                timings[step], loads[step] = _timed(main_cfg, "stage1-train", text_ready=lambda: wait("text"))
                futures["stage1-metrics"] = pool.submit(_timed, main_cfg, "stage1-metrics")
            else:
                timings[step], loads[step] = _timed(main_cfg, step)
        wait(*side, "stage1-metrics")
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    wall = round(time.time() - t_start, 1)
    text, found = results_table(cfg.out)
    text += ("\nStep times (s): " + ", ".join(f"{k} {v}" for k, v in timings.items())
             + f" (wall {wall:.0f}" + (f"; {', '.join(side)} ran beside vae and stage1, stage1-metrics beside stage2"
                                        if side else "")
             + "; load average after each step in results.json)\n")
    cfg.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(cfg.out / "results.md", text.encode())
    atomic_write_json(cfg.out / "results.json", {"rows": found, "step_seconds": timings, "wall_seconds": wall,
                                                 "lanes": cfg.lanes, "load_average": loads})
    print("\n" + text)
    return found


def main(argv: list[str] | None = None) -> int:
    cfg = cli(PRESETS, argv, prog="coworld-rl quickstart", description=__doc__.split("\n\n")[0])
    run(cfg)
    return 0
