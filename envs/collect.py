"""``coworld-rl collect``: simulate episodes, cut scenes, run the scene filter, write shards.

Work is split by **seed range**: shard ``{split}-{i:05d}.npz`` holds the scenes of episodes with
seeds ``[seed_start(split) + i * E, seed_start(split) + (i + 1) * E)`` (``E =
episodes_per_shard``); the train, val and test seed ranges are disjoint. Val and test episodes
keep every ``heldout_scene_stride``-th scene tick (1 s apart instead of 0.5 s), so the held-out
scenes spread over more, less correlated episodes. Shards are made by a
``concurrent.futures.ProcessPoolExecutor`` (spawn) with ``workers`` processes, each shard end to
end in one process: simulate, cut, fill the metric cache (``coworld_rl.rewards.metric_cache``),
apply NAVSIM's filter (``is_challenging``: constant velocity < ``cv_max`` PDMS and the expert >=
``expert_min``), write the shard atomically. The manifest is rewritten after every finished
shard, so a killed run resumes from its complete shards; a re-run that finds every shard present
with a matching sha256 writes nothing.

Which shards make the data set is deterministic: for each split, the shortest prefix of shards
``0, 1, …`` whose (challenging, or raw with ``--no-filter``) scene count reaches the target.
Extra shards finished in parallel beyond that prefix are deleted.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import multiprocessing as mp
import os
import sys
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coworld_rl.config import cli
from coworld_rl.data import MANIFEST, clean_stale_tmp, read_manifest, sha256_file, write_manifest, write_shard
from coworld_rl.envs.cutting import CutConfig, cut_episode
from coworld_rl.envs.perturb import PerturbConfig, cut_episode_perturbed
from coworld_rl.envs.render import RenderConfig
from coworld_rl.envs.scenarios import ALL_VARIANTS, ScenarioConfig, run_episode, sample_variant
from coworld_rl.rewards import is_challenging, metric_cache
from coworld_rl.types import SCENARIO_FAMILIES, SPLITS, SceneValidationError

TINY_MIX: dict[str, float] = {
    "highway/braking_leader": 0.38,
    "highway/cut_in": 0.22,
    "highway/obstacle": 0.11,
    "highway/plain": 0.005,
    "merge/ramp": 0.11,
    "merge/main": 0.005,
    "intersection/left": 0.04,
    "intersection/straight": 0.008,
    "intersection/right": 0.008,
    "roundabout/left": 0.016,
    "roundabout/straight": 0.014,
    "roundabout/right": 0.006,
}
"""Episode mix (weights per ``family/variant``); dominated by scripted events, which the filter
keeps far more often than plain traffic (the kept fraction of each variant, measured with this mix,
is in docs/history_from_docstrings.md)."""


@dataclass
class CollectConfig:
    """``coworld-rl collect``: scene generation and the scene filter."""

    out: Path = Path("data/tiny")
    """Data directory (shards + manifest.json)."""
    workers: int = 2
    """Worker processes (0 = run in this process)."""
    backend: str = "pool"
    """``pool``: a local process pool (workers die with this process); ``ray``: Ray tasks, one per seed
    range (``pip install coworld-rl[ray]``; a local Ray unless ``RAY_ADDRESS`` names a cluster, whose
    nodes must share ``out``)."""
    scenes: int = 2000
    """Target train scenes: challenging ones when the filter runs, raw ones with --no-filter."""
    val_scenes: int = 300
    """Target val scenes (same rule): what settings are chosen on."""
    test_scenes: int = 600
    """Target test scenes (same rule): read only by ``eval`` and the final rows."""
    episodes_per_shard: int = 25
    """Episodes (consecutive seeds) per shard."""
    train_seed_start: int = 0
    """First train seed; train seeds run upward from here."""
    val_seed_start: int = 5_000_000
    """First val seed (kept far from the other ranges, so no two splits share a seed)."""
    test_seed_start: int = 10_000_000
    """First test seed (same rule)."""
    heldout_scene_stride: int = 2
    """Val and test keep every n-th scene tick of an episode (train keeps all): more episodes for
    the same number of scenes, so scene correlation inside an episode matters less."""
    max_shards: int = 400
    """Safety cap on shards per split."""
    splits: tuple[str, ...] = SPLITS
    """Splits to collect in this run; the others keep the shards the directory holds (a later run
    collects them), and the manifest lists them in ``pending`` until then. ``quickstart`` collects
    ``test`` while Stage 2 trains: nothing before the final rows reads it."""
    mix: dict[str, float] = field(default_factory=lambda: dict(TINY_MIX))
    """Episode weights per ``family/variant``."""
    filter: bool = True
    """Run NAVSIM's scene filter (needs coworld_rl.rewards); --no-filter keeps raw scenes only."""
    cv_max: float = 0.8
    """A scene is challenging when constant velocity scores below this PDMS ..."""
    expert_min: float = 0.8
    """... and the expert at least this."""
    compress: bool = True
    """Compress shards (np.savez_compressed)."""
    progress: bool = True
    """Show a progress bar."""
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    """Scenario families."""
    cut: CutConfig = field(default_factory=CutConfig)
    """Scene cutting and frames."""
    perturb: PerturbConfig = field(default_factory=PerturbConfig)
    """Perturbed starts with expert relabelling (:mod:`coworld_rl.envs.perturb`); off by default
    (``--perturb.p 0.5`` is PlanTF's rate). Off, shards and manifest are those of a collection
    without the option."""

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.workers < 0:
            raise ValueError(f"CollectConfig.workers must be >= 0, got {self.workers}")
        if self.backend not in ("pool", "ray"):
            raise ValueError(f"CollectConfig.backend must be 'pool' or 'ray', got {self.backend!r}")
        if min(self.scenes, self.val_scenes, self.test_scenes) < 0:
            raise ValueError(
                f"CollectConfig.scenes/val_scenes/test_scenes must be >= 0, got "
                f"{self.scenes}, {self.val_scenes}, {self.test_scenes}"
            )
        if not self.splits or set(self.splits) - set(SPLITS):
            raise ValueError(f"CollectConfig.splits must be a non-empty subset of {SPLITS}, got {self.splits}")
        if self.heldout_scene_stride < 1:
            raise ValueError(f"CollectConfig.heldout_scene_stride must be >= 1, got {self.heldout_scene_stride}")
        if self.episodes_per_shard < 1:
            raise ValueError(f"CollectConfig.episodes_per_shard must be >= 1, got {self.episodes_per_shard}")
        starts = {sp: self.seed_start(sp) for sp in SPLITS}
        if min(starts.values()) < 0:
            raise ValueError(f"CollectConfig: seed starts must be >= 0, got {starts}")
        span = self.max_shards * self.episodes_per_shard
        order = sorted(starts.items(), key=lambda kv: kv[1])
        for (a, sa), (b, sb) in zip(order, order[1:]):
            if sb - sa < span:
                raise ValueError(
                    f"CollectConfig: {a} seeds from {sa} and {b} seeds from {sb} could overlap within "
                    f"max_shards * episodes_per_shard = {span}"
                )
        bad = sorted(set(self.mix) - set(ALL_VARIANTS))
        if bad:
            raise ValueError(f"CollectConfig.mix: unknown variants {bad}; known: {list(ALL_VARIANTS)}")
        if not self.mix or any(w < 0 for w in self.mix.values()) or sum(self.mix.values()) <= 0:
            raise ValueError(f"CollectConfig.mix needs non-negative weights with a positive sum, got {self.mix}")
        if not (0 < self.cv_max <= 1 and 0 <= self.expert_min <= 1):
            raise ValueError(
                f"CollectConfig: cv_max in (0, 1] and expert_min in [0, 1], got {self.cv_max}, {self.expert_min}"
            )

    def seed_start(self, split: str) -> int:
        return {"train": self.train_seed_start, "val": self.val_seed_start, "test": self.test_seed_start}[split]

    def target(self, split: str) -> int:
        return {"train": self.scenes, "val": self.val_scenes, "test": self.test_scenes}[split]

    def scene_stride(self, split: str) -> int:
        return 1 if split == "train" else self.heldout_scene_stride

    def fingerprint(self) -> dict[str, Any]:
        """The settings that determine shard contents (must match to resume into a directory)."""
        d = dataclasses.asdict(self)
        for k in (
            "out",
            "workers",
            "backend",
            "scenes",
            "val_scenes",
            "test_scenes",
            "max_shards",
            "progress",
            "splits",
        ):
            d.pop(k)
        if not self.perturb.enabled:  # off: the fingerprint of data collected before the option existed
            d.pop("perturb")
        return json.loads(json.dumps(d, default=str))


def tiny() -> CollectConfig:
    """2-core CPU preset: 64x64 frames, >= 2000 / 300 / 600 challenging train / val / test scenes
    (test from about 190 episodes) in a few minutes."""
    return CollectConfig()


def full() -> CollectConfig:
    """Paper-scale preset: larger frames, ~100k train / 12k test challenging scenes."""
    return CollectConfig(
        out=Path("data/full"),
        workers=max(1, (os.cpu_count() or 2)),
        scenes=100_000,
        val_scenes=6_000,
        test_scenes=12_000,
        episodes_per_shard=100,
        max_shards=20_000,
        val_seed_start=50_000_000,
        test_seed_start=100_000_000,
        cut=CutConfig(render=RenderConfig(image_size=128, meters_per_pixel=0.5)),
    )


PRESETS = {"tiny": tiny, "full": full}


# ----------------------------------------------------------------------------------- filter
def _load_filter():
    """``(metric_cache, is_challenging)`` of coworld_rl.rewards: the scene filter."""
    return metric_cache, is_challenging


# ----------------------------------------------------------------------------------- one shard
def shard_name(split: str, index: int) -> str:
    return f"{split}-{index:05d}.npz"


def make_shard(cfg: CollectConfig, split: str, index: int, filter_fns=None) -> dict[str, Any]:
    """Simulate, cut, filter and write one shard; returns its manifest entry (plus ``timing``)."""
    import torch

    torch.set_num_threads(1)
    t_all = time.perf_counter()
    start = cfg.seed_start(split) + index * cfg.episodes_per_shard
    seeds = range(start, start + cfg.episodes_per_shard)
    scenes = []
    t_sim = t_render = t_cut = 0.0
    variants: Counter = Counter()
    for seed in seeds:
        family, variant = sample_variant(seed, cfg.mix)
        variants[f"{family}/{variant}"] += 1
        t0 = time.perf_counter()
        log = run_episode(family, variant, seed, cfg.scenario)
        t1 = time.perf_counter()
        if cfg.perturb.applies(split):
            got, rsec = cut_episode_perturbed(
                log,
                cfg.cut,
                split,
                seed - cfg.seed_start(split),
                cfg.perturb,
                cfg.scenario,
                stride=cfg.scene_stride(split),
            )
        else:
            got, rsec = cut_episode(
                log, cfg.cut, split, episode=seed - cfg.seed_start(split), stride=cfg.scene_stride(split)
            )
        t2 = time.perf_counter()
        t_sim += t1 - t0
        t_render += rsec
        t_cut += t2 - t1 - rsec
        scenes.extend(got)
    kept: list[str] = []
    t_filter = 0.0
    if cfg.filter and scenes:
        metric_cache, is_challenging = filter_fns or _load_filter()
        t0 = time.perf_counter()
        scenes = list(metric_cache(scenes))
        kept = [s.scene_id for s in scenes if is_challenging(s, cfg.cv_max, cfg.expert_min)]
        t_filter = time.perf_counter() - t0
    t0 = time.perf_counter()
    name = shard_name(split, index)
    sha = write_shard(cfg.out / name, scenes, compress=cfg.compress) if scenes else None
    t_write = time.perf_counter() - t0
    kept_set = set(kept)
    events: Counter = Counter(e for s in scenes for e in s.events)
    return {
        "file": name if scenes else None,
        "split": split,
        "index": index,
        "seeds": [start, start + cfg.episodes_per_shard],
        "num_scenes": len(scenes),
        "sha256": sha,
        "scenarios": dict(Counter(s.scenario for s in scenes)),
        "variants": dict(Counter(f"{s.scenario}/{s.variant}" for s in scenes)),
        "episodes": dict(variants),
        "events": dict(events),
        "event_scenes": sum(1 for s in scenes if s.events),
        "expert_crashed": sum(1 for s in scenes if s.expert_crashed),
        "challenging_ids": kept,
        **({"perturbed": sum(1 for s in scenes if s.perturbed)} if cfg.perturb.applies(split) else {}),
        "challenging_episodes": len({s.episode for s in scenes if s.scene_id in kept_set}),
        "challenging_by_variant": dict(Counter(f"{s.scenario}/{s.variant}" for s in scenes if s.scene_id in kept_set)),
        "timing": {
            "simulate": t_sim,
            "render": t_render,
            "cut": t_cut,
            "filter": t_filter,
            "write": t_write,
            "total": time.perf_counter() - t_all,
        },
    }


def _make_shard_job(args):
    cfg, split, index = args
    return make_shard(cfg, split, index)


# ----------------------------------------------------------------------------------- backends
def _die_with_parent(parent_pid: int) -> None:
    """Pool worker initializer: the worker is killed when the collect process dies (even by SIGKILL),
    so no orphan goes on writing shards nobody lists."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    else:  # no prctl: a thread that watches the parent
        import threading

        def watch():
            while os.getppid() == parent_pid:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)


@contextmanager
def _pool_backend(cfg: CollectConfig):
    """``(submit(job) -> handle, wait(handles) -> [(handle, entry)])`` over a local spawn pool."""
    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(
        max_workers=cfg.workers, mp_context=ctx, initializer=_die_with_parent, initargs=(os.getpid(),)
    ) as pool:

        def wait(futures):
            finished, _ = cf.wait(futures, return_when=cf.FIRST_COMPLETED)
            return [(f, f.result()) for f in finished]

        yield (lambda job: pool.submit(_make_shard_job, job)), wait


@contextmanager
def _ray_backend(cfg: CollectConfig):
    """The same over Ray tasks (one seed range each): a local Ray with ``workers`` CPUs, or the
    cluster named by ``RAY_ADDRESS``."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("collect: --backend ray needs Ray (pip install 'coworld-rl[ray]')") from None
    started = not ray.is_initialized()
    if started:
        if os.environ.get("RAY_ADDRESS"):
            ray.init(address=os.environ["RAY_ADDRESS"], log_to_driver=False)
        else:
            ray.init(num_cpus=cfg.workers, include_dashboard=False, log_to_driver=False)
    task = ray.remote(num_cpus=1, max_retries=2)(_make_shard_job)
    try:

        def wait(refs):
            ready, _ = ray.wait(refs, num_returns=1)
            return [(r, ray.get(r)) for r in ready]

        yield (lambda job: task.remote(job)), wait
    finally:
        if started:
            ray.shutdown()


# ----------------------------------------------------------------------------------- manifest
def _entry_count(cfg: CollectConfig, entry: dict) -> int:
    return len(entry["challenging_ids"]) if cfg.filter else entry["num_scenes"]


def _prefix(cfg: CollectConfig, done: dict[int, dict], split: str) -> int | None:
    """Number K of leading shards that reach the split's target, or None if not reached yet."""
    total, k = 0, 0
    target = cfg.target(split)
    if target == 0:
        return 0
    while k in done:
        total += _entry_count(cfg, done[k])
        k += 1
        if total >= target:
            return k
    return None


def build_manifest(cfg: CollectConfig, done: dict[str, dict[int, dict]], complete: bool) -> dict[str, Any]:
    shards = []
    for split in SPLITS:
        for i in sorted(done[split]):
            shards.append(done[split][i])
    listed = [s for s in shards if s["file"] is not None]
    m: dict[str, Any] = {
        "config": cfg.fingerprint(),
        "complete": complete,
        "pending": [sp for sp in SPLITS if _prefix(cfg, done[sp], sp) is None],
        "shards": listed,
        "empty_shards": [
            {"split": s["split"], "index": s["index"], "seeds": s["seeds"]} for s in shards if s["file"] is None
        ],
        "seed_ranges": {},
        "counts": {},
        "scenario_mix": {},
        "variant_mix": {},
        "events": {},
        "event_scenes": {},
        "expert_crashed": {},
        "episodes": {},
    }
    for split in SPLITS:
        ss = [s for s in shards if s["split"] == split]
        if ss:
            m["seed_ranges"][split] = [min(s["seeds"][0] for s in ss), max(s["seeds"][1] for s in ss)]
        m["counts"][split] = sum(s["num_scenes"] for s in ss)
        m["scenario_mix"][split] = dict(sum((Counter(s["scenarios"]) for s in ss), Counter()))
        m["variant_mix"][split] = dict(sum((Counter(s["variants"]) for s in ss), Counter()))
        m["events"][split] = dict(sum((Counter(s["events"]) for s in ss), Counter()))
        m["event_scenes"][split] = sum(s["event_scenes"] for s in ss)
        m["expert_crashed"][split] = sum(s["expert_crashed"] for s in ss)
        m["episodes"][split] = {
            "simulated": sum(s["seeds"][1] - s["seeds"][0] for s in ss),
            "with_challenging": sum(s.get("challenging_episodes", 0) for s in ss),
        }
    if cfg.perturb.enabled:  # only then: a collection without perturbed starts keeps its manifest bytes
        m["perturbed"] = {sp: sum(s.get("perturbed", 0) for s in shards if s["split"] == sp) for sp in SPLITS}
    if cfg.filter:
        total = sum((Counter(s["scenarios"]) for s in shards), Counter())
        kept: Counter = Counter()
        total_v = sum((Counter(s["variants"]) for s in shards), Counter())
        kept_v = sum((Counter(s["challenging_by_variant"]) for s in shards), Counter())
        for s in shards:
            for v, n in s["challenging_by_variant"].items():
                kept[v.split("/")[0]] += n
        m["challenging"] = {
            "cv_max": cfg.cv_max,
            "expert_min": cfg.expert_min,
            "scene_ids": {sp: [i for s in shards if s["split"] == sp for i in s["challenging_ids"]] for sp in SPLITS},
            "counts": {sp: sum(len(s["challenging_ids"]) for s in shards if s["split"] == sp) for sp in SPLITS},
            "kept_fraction_by_scenario": {f: kept[f] / total[f] for f in SCENARIO_FAMILIES if total[f]},
            "kept_fraction_by_variant": {v: kept_v[v] / total_v[v] for v in sorted(total_v)},
        }
    return m


def _load_done(cfg: CollectConfig, damaged: dict[str, dict[int, dict]] | None = None) -> dict[str, dict[int, dict]]:
    """Shards of an existing manifest whose file is present with a matching sha256. Listed shards
    that are missing or damaged go to ``damaged`` (they stay in the manifest until rebuilt)."""
    done: dict[str, dict[int, dict]] = {sp: {} for sp in SPLITS}
    if not (cfg.out / MANIFEST).is_file():
        return done
    m = read_manifest(cfg.out)
    if m.get("config") != cfg.fingerprint():
        raise SystemExit(
            f"collect: {cfg.out / MANIFEST} was written with different settings; use a new --out directory "
            "(or delete this one) to collect with these settings"
        )
    for s in m["shards"]:
        path = cfg.out / s["file"]
        if path.is_file() and sha256_file(path) == s["sha256"]:
            done[s["split"]][int(s["index"])] = s
        elif damaged is not None:
            print(
                f"collect: {path} is {'damaged' if path.exists() else 'missing'}; rebuilding it from seeds "
                f"{s['seeds']}",
                file=sys.stderr,
            )
            damaged[s["split"]][int(s["index"])] = s
    for s in m.get("empty_shards", []):
        done[s["split"]][int(s["index"])] = {
            **s,
            "file": None,
            "num_scenes": 0,
            "sha256": None,
            "scenarios": {},
            "variants": {},
            "episodes": {},
            "events": {},
            "event_scenes": 0,
            "expert_crashed": 0,
            "challenging_ids": [],
            "challenging_episodes": 0,
            "challenging_by_variant": {},
            "timing": {},
        }
    return done


# ----------------------------------------------------------------------------------- the loop
def collect(cfg: CollectConfig, filter_fns=None) -> dict[str, Any]:
    """Collect (or resume) the data set described by ``cfg``; returns the manifest."""
    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.filter and filter_fns is None and cfg.workers == 0:
        filter_fns = _load_filter()
    elif cfg.filter and filter_fns is None:
        _load_filter()  # fail before any work if the scorer is missing
    clean_stale_tmp(cfg.out)  # .NAME.tmp-PID files of killed runs
    damaged: dict[str, dict[int, dict]] = {sp: {} for sp in SPLITS}
    done = _load_done(cfg, damaged)

    def listed() -> dict[str, dict[int, dict]]:
        """What the manifest lists: the finished shards, and damaged ones not rebuilt yet (never dropped)."""
        return {sp: {**damaged[sp], **done[sp]} for sp in SPLITS}

    old_text = (cfg.out / MANIFEST).read_text() if (cfg.out / MANIFEST).is_file() else None
    t_start = time.perf_counter()
    timing: Counter = Counter()
    made = 0

    def needed(split: str, in_flight: int) -> int | None:
        """Next shard index to make for ``split`` (None when its prefix reaches the target, or when
        this run does not collect it)."""
        if split not in cfg.splits or _prefix(cfg, done[split], split) is not None:
            return None
        n_done = len(done[split])
        if n_done >= cfg.max_shards:
            return None
        avg = (sum(_entry_count(cfg, e) for e in done[split].values()) / n_done) if n_done else 0.0
        have = sum(_entry_count(cfg, e) for e in done[split].values())
        gaps = sorted(i for i in damaged[split] if i not in done[split] and i not in submitted[split])
        if gaps:
            return gaps[0]  # a listed shard went missing or bad: rebuild it first, from its seeds
        if n_done and have + in_flight * avg >= cfg.target(split):
            return None  # what is in flight should be enough; wait for it
        i = 0
        while i in done[split] or i in submitted[split]:
            i += 1
        return i if i < cfg.max_shards else None

    submitted: dict[str, set[int]] = {sp: set() for sp in SPLITS}
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        total = sum(cfg.target(sp) for sp in SPLITS)
        bar = tqdm(
            total=total,
            unit="scene",
            desc="collect",
            dynamic_ncols=True,
            initial=min(total, sum(_entry_count(cfg, e) for d in done.values() for e in d.values())),
        )

    def finish(entry: dict) -> None:
        nonlocal made
        split, i = entry["split"], entry["index"]
        submitted[split].discard(i)
        done[split][i] = entry
        made += 1
        for k, v in entry["timing"].items():
            timing[k] += v
        write_manifest(cfg.out, build_manifest(cfg, listed(), complete=False))
        if bar is not None:
            bar.update(_entry_count(cfg, entry))
            bar.set_postfix(raw=sum(e["num_scenes"] for d in done.values() for e in d.values()))

    if cfg.workers == 0:
        while True:
            jobs = [(sp, needed(sp, 0)) for sp in ("test", "val", "train")]
            jobs = [(sp, i) for sp, i in jobs if i is not None]
            if not jobs:
                break
            sp, i = jobs[0]
            submitted[sp].add(i)
            finish(make_shard(cfg, sp, i, filter_fns))
    else:
        with (_ray_backend if cfg.backend == "ray" else _pool_backend)(cfg) as (submit, wait):
            futures: dict[Any, tuple[str, int]] = {}
            while True:
                while len(futures) < cfg.workers:
                    job = None
                    for sp in ("test", "val", "train"):
                        i = needed(sp, len(submitted[sp]))
                        if i is not None:
                            job = (sp, i)
                            break
                    if job is None:
                        break
                    submitted[job[0]].add(job[1])
                    futures[submit((cfg, job[0], job[1]))] = job
                if not futures:
                    break
                for fut, entry in wait(list(futures)):
                    futures.pop(fut)
                    finish(entry)
    if bar is not None:
        bar.close()

    # Keep exactly the deterministic prefix of each split; drop shards made beyond it.
    for split in cfg.splits:
        k = _prefix(cfg, done[split], split)
        if k is None:
            continue
        for i in [i for i in done[split] if i >= k]:
            f = done[split].pop(i).get("file")
            if f and (cfg.out / f).is_file():
                os.remove(cfg.out / f)
    complete = all(_prefix(cfg, done[sp], sp) is not None for sp in SPLITS)
    # an unfinished split keeps listing its damaged shards: loading it fails loudly on them
    final = {sp: done[sp] if _prefix(cfg, done[sp], sp) is not None else listed()[sp] for sp in SPLITS}
    manifest = build_manifest(cfg, final, complete=complete)
    text = json.dumps(dict(manifest, format_version=1), indent=2, sort_keys=True) + "\n"
    if text != old_text:
        write_manifest(cfg.out, manifest)
    manifest["_run"] = {
        "seconds": time.perf_counter() - t_start,
        "shards_made": made,
        "timing": dict(timing),
        "rewrote_manifest": text != old_text,
    }
    return manifest


def summary(manifest: dict[str, Any]) -> str:
    run = manifest.get("_run", {})
    state = (
        "complete" if manifest["complete"] else f"INCOMPLETE (pending: {', '.join(manifest.get('pending', [])) or '?'})"
    )
    lines = [f"data: {state}; shards made this run: {run.get('shards_made', 0)}; {run.get('seconds', 0):.1f} s"]
    raw = sum(manifest["counts"].values())
    if run.get("shards_made"):
        t = run["timing"]
        lines.append(
            "worker time: "
            + ", ".join(f"{k} {t.get(k, 0):.1f}s" for k in ("simulate", "render", "cut", "filter", "write", "total"))
        )
    for sp in SPLITS:
        eps = manifest.get("episodes", {}).get(sp, {})
        lines.append(
            f"{sp}: {manifest['counts'].get(sp, 0)} raw scenes from {eps.get('simulated', '?')} episodes "
            f"({eps.get('with_challenging', '?')} with challenging scenes), "
            f"{manifest['event_scenes'].get(sp, 0)} with events, "
            f"{manifest['expert_crashed'][sp]} expert crashed; scenarios {manifest['scenario_mix'][sp]}"
        )
        lines.append(f"  events {manifest['events'][sp]}")
    if "perturbed" in manifest:
        lines.append("perturbed starts: " + ", ".join(f"{sp} {n}" for sp, n in manifest["perturbed"].items()))
    ch = manifest.get("challenging")
    if ch:
        lines.append(
            f"challenging (cv < {ch['cv_max']}, expert >= {ch['expert_min']}): "
            + ", ".join(f"{sp} {ch['counts'].get(sp, 0)}" for sp in SPLITS)
        )
        lines.append(
            "  kept fraction by scenario: "
            + ", ".join(f"{k} {v:.2f}" for k, v in ch["kept_fraction_by_scenario"].items())
        )
        lines.append(
            "  kept fraction by variant: "
            + ", ".join(f"{k} {v:.2f}" for k, v in ch["kept_fraction_by_variant"].items())
        )
    if run.get("shards_made") and run.get("seconds"):
        lines.append(
            f"throughput: {raw / run['seconds']:.1f} raw scenes/s over the whole run" if run.get("shards_made") else ""
        )
    return "\n".join(lines)


def run(cfg: CollectConfig) -> dict[str, Any]:
    """Collect (:func:`collect`) and print the summary; returns the manifest. Raises ``SystemExit`` when
    a split of ``cfg.splits`` is still pending (what ``main`` reports with status 1)."""
    manifest = collect(cfg)
    print(summary(manifest))
    pending = sorted(set(cfg.splits) & set(manifest["pending"]))
    if pending:
        raise SystemExit(f"collect: splits {pending} of {cfg.out} are not complete")
    return manifest


def main(argv: list[str] | None = None) -> int:
    cfg = cli(PRESETS, argv, prog="coworld-rl collect", description=__doc__.split("\n")[0])
    try:
        manifest = collect(cfg)
    except RuntimeError as e:
        print(str(e), file=sys.stderr)
        return 2
    except SceneValidationError as e:
        print(f"collect: {e}", file=sys.stderr)
        return 2
    print(summary(manifest))
    return 0 if not set(cfg.splits) & set(manifest["pending"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
