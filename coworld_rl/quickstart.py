"""``coworld-rl quickstart``: the whole pipeline on one preset, ending in a PDMS table.

Steps (each is the ordinary job, ``run(cfg)`` in this process on the same preset's config,
:func:`step_config`; each one resumes or skips work that is already done, so a second quickstart is quick)::

    collect            scenes -> DATA (shards, manifest, metric cache, challenging lists)
    baselines          eval log replay, constant velocity, PDM-Closed on the test split
    vae, stage1        Wan VAE, then the action-conditioned world model         OUT/{vae,stage1}
    teachers, stage2   JEPA + geometry teachers, then the expert-token VLM      OUT/{teachers,stage2}
    stage3             HMEF diffusion planner on the frozen Stage 2 features    OUT/stage3
    rl                 GRPO over the HMEF denoising chain                       OUT/rl
    eval               VLM only (Stage 2), HMEF w/o RL (Stage 3), HMEF w/ RL
    closed-loop        every reference and learned row driven in live highway-env  OUT/eval/closed-loop
    plots              training curves, bird's-eye views, metric bars, world-model strips   OUT/plots

With ``--lanes 2`` (the default) a second process takes the one-thread work that nothing waits
for at once: Stage 1's text encoding runs beside ``teachers`` (both one thread), then the test
split's collection (``collect --splits test``: nothing before the final rows reads it; the first
lane's ``collect`` makes train and val), Stage 1's test rows and ``baselines`` run beside ``stage2``
(one thread). The two-thread steps (vae, Stage 1's training, stage3, rl, eval) run alone. The
shards are the same whichever process makes them, the text states (stored in float16) and the
scorer's rows come out the same at one thread, so the PDMS table is that of ``--lanes 1``; the
world model's test rows (``stage1/metrics.json``) may differ in the last digits.

The final table (paper Table 1 and Table 2 layouts) is printed and written to
``OUT/results.md`` with ``OUT/results.json`` (with the step times); ``coworld-rl plot OUT``
redraws the figures. ``--tensorboard`` also logs every training step to ``OUT/<stage>/tensorboard``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from coworld_rl.config import cli, parse_onto, replace_fields
from coworld_rl.data import atomic_write_bytes, atomic_write_json
from coworld_rl.envs import collect as collect_job
from coworld_rl.eval import closed_loop as closed_loop_job
from coworld_rl.eval import evaluate as eval_job
from coworld_rl.eval.tables import RESULT_ROWS, results_table
from coworld_rl.plots.run import PlotConfig, run_plots
from coworld_rl.pretrain import stage1, stage2, stage3, teachers, vae
from coworld_rl.rl import grpo
from coworld_rl.runlog import TENSORBOARD_ENV

STEPS = ("collect", "baselines", "vae", "stage1", "teachers", "stage2", "stage3", "rl", "eval", "closed-loop", "plots")

ROWS = RESULT_ROWS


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
    """1 runs the steps one after another; 2 also runs Stage 1's text encoding, Stage 1's test
    rows and ``baselines`` in a second process (:data:`LANE2`; its output goes to
    ``OUT/quickstart-lane2.log``)."""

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


JOBS = {
    "collect": collect_job,
    "vae": vae,
    "stage1": stage1,
    "teachers": teachers,
    "stage2": stage2,
    "stage3": stage3,
    "rl": grpo,
    "eval": eval_job,
    "closed-loop": closed_loop_job,
}
"""The job module behind each pipeline step: its ``PRESETS`` and ``run(cfg)``."""


def step_config(cfg: QuickstartConfig, step: str, **fields):
    """The config one pipeline step runs: its job's preset ``cfg.preset`` with this pipeline's data,
    run folder and device (and the folders of the steps it reads), ``fields`` on top, then the
    ``cfg.extra[step]`` flags."""
    d, o = str(cfg.data), str(cfg.out)
    common = {"data": d, "out": o, "device": cfg.device}
    values = {
        "collect": {"out": d},
        "vae": common,
        "stage1": common | {"vae": f"{o}/vae"},
        "teachers": common,
        "stage2": common | {"teachers": f"{o}/teachers", "stage1": f"{o}/stage1"},
        "stage3": common | {"stage2": f"{o}/stage2", "teachers": f"{o}/teachers"},
        "rl": common | {"stage3": f"{o}/stage3"},
        "eval": {"data": d, "split": "test", "device": cfg.device},
        "closed-loop": {"runs": o, "out": f"{o}/eval/closed-loop", "device": cfg.device} | CLOSED_LOOP,
    }[step] | fields
    presets = JOBS[step].PRESETS
    if cfg.preset not in presets:
        raise SystemExit(f"quickstart: {step} has no preset {cfg.preset!r}; choose from {sorted(presets)}")
    job_cfg = replace_fields(presets[cfg.preset](), values)
    extra = cfg.extra.get(step, [])
    return parse_onto(job_cfg, extra, prog=f"coworld-rl quickstart ({step})") if extra else job_cfg


CLOSED_LOOP = {"episodes": 8, "horizon_s": 10.0, "progress": False}
"""The main job's closed-loop table: 8 test-seed episodes per family of 10 s, for every row."""
CLOSED_LOOP_REFERENCES = ("log-replay", "constant-velocity", "pdm-closed")


def _closed_loop(cfg: QuickstartConfig) -> None:
    """The references and every learned row of the table that trained (Stage 2, Stage 3, RL)."""
    runs = [cfg.out / planner[1:] for _, _, planner in ROWS[3:]]
    trained = [str(r) for r in runs if (r / "checkpoint" / "meta.json").is_file()]
    closed_loop_job.run(step_config(cfg, "closed-loop"), planners=[*CLOSED_LOOP_REFERENCES, *trained])


def _eval(cfg: QuickstartConfig, folder: str, planner: str) -> None:
    spec = str(cfg.out / planner[1:]) if planner.startswith("@") else planner
    eval_job.run(step_config(cfg, "eval", planner=spec, out=str(cfg.out / "eval" / folder)))


def _loadavg() -> str:
    """The 1/5/15-minute load averages (step times mean little without them on a shared machine)."""
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return ""


def _plots(cfg: QuickstartConfig) -> None:
    run_plots(PlotConfig(run=cfg.out, data=cfg.data, device=cfg.device))


LANE2 = (("text", "collect"), ("collect-test", "stage1"), ("stage1-metrics", "stage1"), ("baselines", "stage1"))
"""``lanes=2``: what the second process runs, in this order, each started once the first lane is
past the named step: Stage 1's text encoding beside ``teachers`` (the VAE waits for it), then the
test split's collection, Stage 1's test rows and the baselines beside ``stage2``. These run on one
thread; every other step on its usual threads."""
ORDER2 = ("collect", "teachers", "vae", "stage1", "stage2", "stage3", "rl", "eval", "closed-loop", "plots")
"""The first lane's order with ``lanes=2``: the one-thread ``teachers`` first, beside the text."""


def _step(cfg: QuickstartConfig, step: str) -> None:
    if step == "baselines":
        for _, folder, planner in ROWS[:3]:
            _eval(cfg, folder, planner)
    elif step == "eval":
        for _, folder, planner in ROWS[3:]:
            if (
                cfg.out / planner[1:] / "checkpoint" / "meta.json"
            ).is_file():  # a trained run (not a killed first step)
                _eval(cfg, folder, planner)
    elif step == "closed-loop":
        _closed_loop(cfg)
    elif step == "plots":
        _plots(cfg)
    elif step in ("collect-first", "collect-test"):  # the test split in one process: the second lane has one core
        splits = {"splits": ("train", "val")} if step == "collect-first" else {"splits": ("test",), "workers": 0}
        collect_job.run(replace_fields(step_config(cfg, "collect"), splits))
    elif step == "text":
        stage1.warm_text_cache(step_config(cfg, "stage1"))
    elif step == "stage1-train":
        stage1.run(step_config(cfg, "stage1"), metrics=False)
    elif step == "stage1-metrics":
        stage1.add_test_metrics(step_config(cfg, "stage1"))
    else:
        JOBS[step].run(step_config(cfg, step))


def _timed(cfg: QuickstartConfig, step: str) -> tuple[float, str]:
    """Run one step; (seconds, load average after it)."""
    t0 = time.time()
    print(f"\n=== quickstart: {step} ===", flush=True)
    _step(cfg, step)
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


def run(cfg: QuickstartConfig) -> dict:
    import os
    from concurrent.futures import ProcessPoolExecutor

    import torch

    if cfg.tensorboard:
        os.environ[TENSORBOARD_ENV] = "1"
    timings: dict[str, float] = {}
    loads: dict[str, str] = {}
    wanted = {"text": "stage1", "collect-test": "collect", "stage1-metrics": "stage1", "baselines": "baselines"}
    side = [(task, after) for task, after in LANE2 if cfg.lanes == 2 and wanted[task] in cfg.steps]
    tasks = {task for task, _ in side}
    pool, futures = None, {}
    t_start = time.time()
    threads = torch.get_num_threads()

    def wait(*steps: str) -> None:
        for s in steps:
            if s in futures:
                timings[s], loads[s] = futures.pop(s).result()

    def start(after: str) -> None:
        nonlocal pool
        for task, trigger in side:
            if trigger == after:
                if pool is None:
                    import multiprocessing

                    cfg.out.mkdir(parents=True, exist_ok=True)
                    log = cfg.out / "quickstart-lane2.log"
                    pool = ProcessPoolExecutor(
                        1,
                        mp_context=multiprocessing.get_context("spawn"),
                        initializer=_lane2_init,
                        initargs=(str(log),),
                    )
                    print(f"\nquickstart: a second process runs {', '.join(sorted(tasks))} (log: {log})", flush=True)
                futures[task] = pool.submit(_timed, cfg, task)

    try:
        for step in ORDER2 if side else STEPS:
            if step in ("vae", "stage1"):
                wait("text")  # one thread per lane: the two-thread steps start when the text is encoded
            if step in ("stage3", "rl", "eval", "closed-loop", "plots"):
                wait(*tasks)
            if step in cfg.steps and step not in tasks:
                run_as = {
                    "stage1": "stage1-train" if "stage1-metrics" in tasks else "stage1",
                    "collect": "collect-first" if "collect-test" in tasks else "collect",
                }.get(step, step)
                torch.set_num_threads(
                    threads
                )  # as on its own command line: teachers' and stage2's one thread stays theirs
                timings[step], loads[step] = _timed(cfg, run_as)
            start(after=step)
        wait(*tasks)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    wall = round(time.time() - t_start, 1)
    text, found = results_table(cfg.out)
    closed = cfg.out / "eval" / "closed-loop" / "closed_loop.md"
    if "closed-loop" in cfg.steps and closed.is_file():
        text += "\n" + closed.read_text()
    text += (
        "\nStep times (s): "
        + ", ".join(f"{k} {v}" for k, v in timings.items())
        + f" (wall {wall:.0f}"
        + (f"; {', '.join(sorted(tasks))} in a second process" if tasks else "")
        + "; load average after each step in results.json)\n"
    )
    cfg.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(cfg.out / "results.md", text.encode())
    atomic_write_json(
        cfg.out / "results.json",
        {"rows": found, "step_seconds": timings, "wall_seconds": wall, "lanes": cfg.lanes, "load_average": loads},
    )
    print("\n" + text)
    return found


def main(argv: list[str] | None = None) -> int:
    cfg = cli(PRESETS, argv, prog="coworld-rl quickstart", description=__doc__.split("\n\n")[0])
    run(cfg)
    return 0
