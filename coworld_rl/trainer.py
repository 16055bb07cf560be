"""The supervised training loop shared by the VAE, teachers and Stages 1–3.

Every supervised job is the same loop: draw a batch, sum the ``loss_*`` terms its loss function
returns, step AdamW, log, checkpoint, resume. The stages differ only in the module and the loss
function, so they pass those in and keep one readable loop here::

    trainer = Trainer(model, cfg.optim, run_dir, stage="stage1", config=cfg, parent=vae_ckpt)
    trainer.fit(loss_fn=lambda batch: model.loss(batch), batches=lambda epoch: iterate_batches(...))

Run folder: ``run_dir/{config.json, metrics.jsonl, checkpoint/}``. ``checkpoint/`` is rewritten
atomically every ``ckpt_every`` steps and at the end, with the resume state in ``trainer.pt``
(read with ``weights_only=True``): optimiser, step, epoch and the number of batches of that epoch
already used, the python / numpy / torch (CPU and CUDA) RNG states and those of every generator
passed as ``generators``, the partial logging window, and whether the final evaluation ran. The
learning rate is a pure function of the step (:meth:`OptimConfig.lr_at`), so there is no
scheduler state. A killed run started again with the same arguments therefore ends with the same
weights and metrics, bit for bit on CPU with the same thread count, as a run never killed
(``tests/test_faults.py`` kills real processes to check it). Resuming with a different config is
refused, naming the fields, unless they are resume-safe (:data:`RESUME_SAFE`: more steps, cadence,
threads, device, out) or listed in ``--optim.resume-override``; every change is recorded in
meta.json under ``resume_changes``.

Run lock: rank 0 holds the run folder's lock (:func:`~coworld_rl.integrity.lock_run_dir`) from
construction to the end of :meth:`Trainer.fit`; a second job into the same folder stops with one line.

Numerical guard: a non-finite loss or gradient norm skips the step (logged as ``skipped_nonfinite``
with a warning); ``max_nonfinite`` in a row stop the run with :class:`TrainingDiverged`, leaving
the last good checkpoint untouched.

Distributed: under ``torchrun --nproc-per-node N`` (``WORLD_SIZE`` > 1) the trainer joins the
process group (gloo on CPU, nccl on GPU), wraps the loss in DistributedDataParallel and gives each
rank a rank-strided slice of every global batch (``batch_size`` stays the global batch and must
divide by N); logged losses are averaged over ranks, and rank 0 alone logs and checkpoints.
Each rank offsets the torch seed (and every tracked generator) by its rank, and every rank's RNG
state is gathered into ``trainer.pt``, so a resumed DDP run draws the same noise.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from coworld_rl.checkpoint import (
    CheckpointError,
    checkpoint_dir,
    clean_stale_tmp,
    fault_point,
    load_checkpoint,
    recover_checkpoint,
    save_checkpoint,
    to_jsonable,
)
from coworld_rl.data import SceneBatch, atomic_write_json
from coworld_rl.integrity import TrainingDiverged, lock_run_dir  # noqa: F401 (TrainingDiverged re-exported)
from coworld_rl.runlog import MetricsLogger

RESUME_SAFE = frozenset(
    {
        "steps",
        "log_every",
        "ckpt_every",
        "eval_every",
        "threads",
        "device",
        "out",
        "progress",
        "resume_override",
        "max_nonfinite",
    }
)
"""Config fields (last dotted part) that may change when a run is resumed."""


class ConfigMismatch(ValueError):
    """A run folder's checkpoint was written with a different config than the one resuming it."""


@dataclass
class OptimConfig:
    """Optimisation settings of one supervised job."""

    steps: int = 1000
    """Optimiser steps in total (a resumed run continues up to this count)."""
    batch_size: int = 32
    """Scenes per batch."""
    lr: float = 3e-4
    """Peak AdamW learning rate."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    warmup_steps: int = 50
    """Linear warm-up steps, then cosine decay to ``lr * min_lr_ratio``."""
    min_lr_ratio: float = 0.1
    """Final learning rate as a fraction of ``lr``."""
    grad_clip: float = 1.0
    """Global gradient-norm clip (0 disables)."""
    log_every: int = 10
    """Steps between rows of metrics.jsonl."""
    ckpt_every: int = 200
    """Steps between checkpoints (the last step always writes one)."""
    seed: int = 0
    """Seed of initialisation and data order."""
    max_nonfinite: int = 5
    """Non-finite losses / gradient norms in a row (each skips its step) before the run stops."""
    resume_override: tuple[str, ...] = ()
    """Config fields (dotted, e.g. ``optim.lr``, or a last part such as ``lr``) allowed to differ from the
    checkpoint's when resuming; recorded in meta.json."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "max_nonfinite"):
            if getattr(self, name) < 1:
                raise ValueError(f"OptimConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"OptimConfig.lr must be > 0, got {self.lr}")
        for name in ("weight_decay", "warmup_steps", "grad_clip"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"OptimConfig.{name} must be >= 0, got {getattr(self, name)}")
        self.resume_override = tuple(self.resume_override)
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"OptimConfig.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")

    def lr_at(self, step: int) -> float:
        if step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        frac = (step - self.warmup_steps) / max(1, self.steps - self.warmup_steps)
        return self.lr * (self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))


# ------------------------------------------------------------------------------ config changes
def _flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: obj}


def config_changes(saved: dict[str, Any], config: Any) -> dict[str, tuple[Any, Any]]:
    """``{dotted field: (saved value, new value)}`` for the leaves that differ. Fields present on
    one side only (a library version added or removed them) are not changes."""
    a = _flatten(saved)
    b = _flatten(json.loads(json.dumps(to_jsonable(config), sort_keys=True)))
    return {k: (a[k], b[k]) for k in sorted(a.keys() & b.keys()) if a[k] != b[k]}


def check_resume_config(ckpt_dir: Path, config: Any, may_differ: Iterable[str], job: str) -> None:
    """Refuse to resume ``ckpt_dir`` with a config that differs outside ``may_differ`` (dotted field
    names): a one-line ``SystemExit`` naming the fields and both values. A field the checkpoint's
    config lacks (written by an older version) is not a difference (:func:`config_changes`)."""
    saved = json.loads((Path(ckpt_dir) / "config.json").read_text())
    may_differ = set(may_differ)
    changes = {k: v for k, v in config_changes(saved, config).items() if k not in may_differ}
    if changes:
        shown = ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in list(changes.items())[:6])
        raise SystemExit(
            f"{job}: {ckpt_dir} was written with a different config ({shown}); use another --out or the same settings"
        )


def refused_changes(changes: dict[str, Any], override: Iterable[str] = ()) -> list[str]:
    """The changed fields neither resume-safe nor overridden (``override`` entries match a dotted
    field exactly or as its suffix)."""
    override = tuple(override)

    def allowed(k: str) -> bool:
        return k.rsplit(".", 1)[-1] in RESUME_SAFE or any(k == o or k.endswith("." + o) for o in override)

    return [k for k in changes if not allowed(k)]


def finished_run(run_dir: Path | str, stage: str, config: Any, steps: int) -> bool:
    """True when ``run_dir/checkpoint`` is a finished ``stage`` run (at least ``steps`` steps) written
    with ``config`` (up to resume-safe fields such as threads): a repeated command can then skip
    its preparation and training.

    Any other difference in the config (more steps, other data, other sizes) returns False, and the
    job runs as usual (the :class:`Trainer` resumes from the checkpoint, or refuses the change).
    """
    ckpt = checkpoint_dir(Path(run_dir) / "checkpoint")
    try:
        meta = json.loads((ckpt / "meta.json").read_text())
        saved = json.loads((ckpt / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if meta.get("stage") != stage or int(meta.get("step", 0)) < steps or not (ckpt / "model.safetensors").is_file():
        return False
    if meta.get("final_eval_pending"):
        return False
    return not refused_changes(config_changes(saved, config))


# ------------------------------------------------------------------------------ RNG state
def rng_state(generators: dict[str, torch.Generator]) -> dict[str, Any]:
    """Every RNG as tensors / ints (``torch.load(weights_only=True)`` reads it back)."""
    py = random.getstate()
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "python": {
            "version": py[0],
            "state": torch.tensor(py[1], dtype=torch.int64),
            "gauss": py[2] if py[2] is not None else float("nan"),
        },
        "numpy": {
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "gauss": float(gauss),
        },
        "generators": {k: g.get_state() for k, g in generators.items()},
    }


def set_rng_state(state: dict[str, Any], generators: dict[str, torch.Generator], where: str) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    py = state["python"]
    gauss = float(py["gauss"])
    random.setstate(
        (int(py["version"]), tuple(int(x) for x in py["state"].tolist()), None if gauss != gauss else gauss)
    )
    n = state["numpy"]
    np.random.set_state(
        ("MT19937", n["keys"].numpy().astype(np.uint32), int(n["pos"]), int(n["has_gauss"]), float(n["gauss"]))
    )
    saved = state.get("generators", {})
    if set(saved) != set(generators):
        raise ConfigMismatch(f"{where}: trainer.pt holds generators {sorted(saved)}, this job has {sorted(generators)}")
    for k, g in generators.items():
        g.set_state(saved[k])


def job_trainer_state(
    optim: torch.optim.Optimizer, iteration: int, generators: dict[str, torch.Generator], **extra: Any
) -> dict[str, Any]:
    """``trainer.pt`` of a job that runs its own loop (the RL jobs): the optimiser, the iteration,
    every RNG (:func:`rng_state`, with the job's own ``generators``) and ``extra`` entries."""
    return {"optim": optim.state_dict(), "iteration": torch.tensor(iteration), "rng": rng_state(generators), **extra}


def restore_rng(state: dict[str, Any], generators: dict[str, torch.Generator], where: str) -> None:
    """:func:`set_rng_state` from a :func:`job_trainer_state`, also reading the RNG entries RL
    checkpoints wrote before it (``rng_torch`` / ``rng_actor``; a numpy / python / torch ``rng`` and
    one ``generator``), so an older run still resumes."""
    rng = state.get("rng")
    if isinstance(rng, dict) and "numpy" in rng:
        set_rng_state(rng, generators, where)
        return
    if isinstance(rng, dict) and "numpy_keys" in rng:
        torch.set_rng_state(rng["torch"])
        random.setstate((3, tuple(int(x) for x in rng["python"]), None))
        np.random.set_state(("MT19937", rng["numpy_keys"].numpy().astype(np.uint32), rng["numpy_pos"], 0, 0.0))
    elif "rng_torch" in state:
        torch.set_rng_state(state["rng_torch"])
    else:
        raise ConfigMismatch(f"{where}: trainer.pt holds no RNG state")
    legacy = {"generator": state.get("generator"), "actor": state.get("rng_actor")}
    for k, g in generators.items():
        if legacy.get(k) is None:
            raise ConfigMismatch(f"{where}: trainer.pt holds no state of the {k!r} generator")
        g.set_state(legacy[k])


# ------------------------------------------------------------------------------ distributed
def world() -> tuple[int, int]:
    """``(rank, world_size)``: (0, 1) outside torchrun."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed() -> tuple[int, int]:
    """Join the process group when launched by torchrun (``WORLD_SIZE`` > 1): nccl when CUDA is
    available (and select ``cuda:LOCAL_RANK``), else gloo. Returns ``(rank, world_size)``."""
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        if torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return world()


def shard_batch(batch: Any, rank: int, world_size: int) -> Any:
    """Rank ``rank``'s strided slice ``[rank::world_size]`` of a global batch: tensors, tuples,
    lists, dicts, :class:`~coworld_rl.data.SceneBatch` and objects with ``index(idx)`` (features)."""
    if world_size == 1:
        return batch
    if torch.is_tensor(batch):
        if batch.shape[0] % world_size:
            raise ValueError(f"global batch of {batch.shape[0]} does not divide by WORLD_SIZE {world_size}")
        return batch[rank::world_size]
    if isinstance(batch, (tuple, list)):
        return type(batch)(shard_batch(b, rank, world_size) for b in batch)
    if isinstance(batch, dict):
        return {k: shard_batch(v, rank, world_size) for k, v in batch.items()}
    if isinstance(batch, SceneBatch):
        if len(batch) % world_size:
            raise ValueError(f"global batch of {len(batch)} does not divide by WORLD_SIZE {world_size}")
        return SceneBatch(batch.scenes[rank::world_size], {k: v[rank::world_size] for k, v in batch.tensors.items()})
    if hasattr(batch, "index") and hasattr(batch, "batch_size"):
        if batch.batch_size % world_size:
            raise ValueError(f"global batch of {batch.batch_size} does not divide by WORLD_SIZE {world_size}")
        return batch.index(torch.arange(rank, batch.batch_size, world_size))
    raise TypeError(f"shard_batch: cannot split a {type(batch).__name__} across ranks")


class _LossModule(torch.nn.Module):
    """Lets DDP see the loss function as ``forward`` (its gradient hooks need a forward call)."""

    def __init__(self, module: torch.nn.Module):
        super().__init__()
        self.module = module
        self.fn: Callable[[Any], dict[str, torch.Tensor]] | None = None

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        return self.fn(batch)


class _NoLog:
    def log(self, step: int, **metrics: Any) -> None:
        return None

    def close(self) -> None:
        return None


def sum_losses(out: dict[str, torch.Tensor]) -> torch.Tensor:
    """Sum of the ``loss_*`` entries (each already weighted by the loss function)."""
    terms = [v for k, v in out.items() if k.startswith("loss_")]
    if not terms:
        raise ValueError(f"loss function returned no 'loss_*' entry, keys: {sorted(out)}")
    return torch.stack([t.float() for t in terms]).sum()


def _scalars(out: dict[str, Any]) -> dict[str, torch.Tensor]:
    return {k: v.detach().float().reshape(()) for k, v in out.items() if torch.is_tensor(v) and v.numel() == 1}


class Trainer:
    """AdamW over ``module``'s trainable parameters, with logging, checkpoints and exact resume.

    ``extra_files`` is called at every checkpoint and returns files to store beside the weights
    (e.g. a tokenizer). ``state_dict_fn`` picks what to save (default: the whole module).
    ``generators`` are the torch generators the loss or data draw from (saved and restored).
    """

    def __init__(
        self,
        module: torch.nn.Module,
        cfg: OptimConfig,
        run_dir: Path | str,
        *,
        stage: str,
        config: Any,
        parent: str | Path | None = None,
        extra_files: Callable[[], dict[str, bytes]] | None = None,
        state_dict_fn: Callable[[], dict[str, torch.Tensor]] | None = None,
        resume: bool = True,
        generators: dict[str, torch.Generator] | None = None,
    ):
        self.module, self.cfg, self.stage, self.config, self.parent = module, cfg, stage, config, parent
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoint"
        self.extra_files = extra_files or (lambda: {})
        self.state_dict_fn = state_dict_fn or module.state_dict
        self.generators = dict(generators or {})
        self.rank, self.world_size = init_distributed()
        if self.world_size > 1 and torch.cuda.is_available() and next(module.parameters()).is_cuda:
            module.to(torch.device("cuda", torch.cuda.current_device()))
        params = [p for p in module.parameters() if p.requires_grad]
        if not params:
            raise ValueError(f"{stage}: the module has no trainable parameters")
        self.optim = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0  # batches of `epoch` already used
        self.window: dict[str, list[float]] = {}
        self.final_eval_done = False
        self.resume_changes: list[dict[str, Any]] = []
        self.last_metrics: dict[str, float] = {}
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._lock = None
        if self.rank == 0:
            # a second job into this folder stops here, before it touches the first one's files
            self._lock = lock_run_dir(self.run_dir)
            recover_checkpoint(self.ckpt_dir)
            clean_stale_tmp(self.run_dir)
        self._barrier()
        resumed = resume and (self.ckpt_dir / "trainer.pt").is_file()
        if self.world_size > 1:  # each rank draws its own noise (its own slice of every batch)
            torch.manual_seed(torch.initial_seed() + self.rank)
            for g in self.generators.values():
                g.manual_seed(g.initial_seed() + self.rank)
        if resumed:
            self._resume()
        if self.rank == 0:
            atomic_write_json(self.run_dir / "config.json", to_jsonable(config))
            self.logger: Any = MetricsLogger(self.run_dir, resume_step=self.step if resumed else None)
        else:
            self.logger = _NoLog()
        self._ddp = None
        if self.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel

            self._ddp = DistributedDataParallel(_LossModule(module), find_unused_parameters=True)

    def _barrier(self) -> None:
        if self.world_size > 1:
            import torch.distributed as dist

            dist.barrier()

    # ------------------------------------------------------------------------------ checkpoints
    def _resume(self) -> None:
        ckpt = load_checkpoint(self.ckpt_dir, stage=self.stage)
        changes = config_changes(ckpt.config, self.config)
        refused = refused_changes(changes, self.cfg.resume_override)
        if refused:
            shown = ", ".join(f"{k} {changes[k][0]!r} -> {changes[k][1]!r}" for k in refused[:6])
            raise ConfigMismatch(
                f"{self.ckpt_dir}: cannot resume with a different config ({shown}); use the same "
                f"arguments, a new --out, or --optim.resume-override {' '.join(refused)}"
            )
        missing, unexpected = self.module.load_state_dict(ckpt.state_dict, strict=False)
        if unexpected or [k for k in missing if k in dict(self.module.named_parameters())]:
            raise CheckpointError(
                f"{self.ckpt_dir}: checkpoint does not fit the model "
                f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
            )
        state = ckpt.trainer_state() or {}
        if "optim" in state:
            self.optim.load_state_dict(state["optim"])
        self.step = int(state.get("step", ckpt.meta["step"]))
        self.epoch = int(state.get("epoch", 0))
        self.batch_in_epoch = int(state.get("batch_in_epoch", 0))
        self.window = {k: v.tolist() for k, v in state.get("window", {}).items()}
        self.final_eval_done = bool(int(state.get("final_eval_done", 0)))
        ranks = state.get("rng_ranks") or []
        if len(ranks) == self.world_size > 1:
            set_rng_state(ranks[self.rank], self.generators, str(self.ckpt_dir / "trainer.pt"))
        elif isinstance(state.get("rng"), dict):
            set_rng_state(state["rng"], self.generators, str(self.ckpt_dir / "trainer.pt"))
        elif "rng" in state:  # an older trainer.pt: the torch CPU state only
            torch.set_rng_state(state["rng"])
        self.last_metrics = {k: v for k, v in ckpt.meta.get("metrics", {}).items() if v is not None}
        self.resume_changes = list(ckpt.meta.get("resume_changes", []))
        if changes:
            self.resume_changes.append({"step": self.step, "changed": {k: list(v) for k, v in changes.items()}})

    def save(self) -> Path | None:
        """Write the checkpoint (rank 0; other ranks wait for it)."""
        path = None
        rng_ranks = []
        if self.world_size > 1:  # every rank's RNG, so a resumed DDP run draws what it would have
            import torch.distributed as dist

            rng_ranks = [None] * self.world_size
            dist.all_gather_object(rng_ranks, rng_state(self.generators))
        if self.rank == 0:
            state = {
                "rng_ranks": rng_ranks,
                "optim": self.optim.state_dict(),
                "step": torch.tensor(self.step),
                "epoch": torch.tensor(self.epoch),
                "batch_in_epoch": torch.tensor(self.batch_in_epoch),
                "rng": rng_state(self.generators),
                "window": {k: torch.tensor(v, dtype=torch.float64) for k, v in self.window.items()},
                "final_eval_done": torch.tensor(int(self.final_eval_done)),
            }
            path = save_checkpoint(
                self.ckpt_dir,
                state_dict=self.state_dict_fn(),
                config=self.config,
                stage=self.stage,
                step=self.step,
                metrics=self.last_metrics,
                parent=self.parent,
                trainer_state=state,
                extra_files=self.extra_files(),
                meta_extra={
                    "resume_changes": self.resume_changes,
                    "world_size": self.world_size,
                    "final_eval_pending": bool(getattr(self, "_eval_pending", False) and not self.final_eval_done),
                },
            )
        self._barrier()
        fault_point("after-checkpoint", self.stage)
        return path

    # ------------------------------------------------------------------------------ the loop
    def fit(
        self,
        loss_fn: Callable[[Any], dict[str, torch.Tensor]],
        batches: Callable[[int], Iterable[Any]],
        eval_fn: Callable[[], dict[str, float]] | None = None,
        eval_every: int = 0,
        desc: str | None = None,
    ) -> dict[str, float]:
        """Train until ``cfg.steps``. ``batches(epoch)`` yields one epoch of (global) batches, the
        same sequence every time it is called with the same epoch.

        Returns the last logged metrics. ``eval_fn`` runs every ``eval_every`` steps and at the end;
        its values are logged under ``eval/``.
        """
        cfg = self.cfg
        self._eval_pending = eval_fn is not None
        if self.step < cfg.steps:
            self._train(loss_fn, batches, eval_fn, eval_every, desc)
        if eval_fn is not None and not self.final_eval_done:
            self._evaluate(eval_fn)
            self.final_eval_done = True
            self.save()
        self.logger.close()
        if self._lock is not None:
            self._lock.release()
        return self.last_metrics

    def _train(self, loss_fn, batches, eval_fn, eval_every, desc) -> None:
        cfg = self.cfg
        self.module.train()
        self.final_eval_done = False
        if self._ddp is not None:
            self._ddp.module.fn = loss_fn
        forward = self._ddp if self._ddp is not None else loss_fn
        bar = tqdm(
            total=cfg.steps,
            initial=self.step,
            desc=desc or self.stage,
            dynamic_ncols=True,
            leave=False,
            disable=self.rank != 0,
        )
        bad_in_a_row = 0
        t0 = time.time()
        while self.step < cfg.steps:
            n_batches = 0
            for i, batch in enumerate(batches(self.epoch)):
                n_batches += 1
                if i < self.batch_in_epoch:
                    continue  # used before the resume
                self.batch_in_epoch = i + 1
                for group in self.optim.param_groups:
                    group["lr"] = cfg.lr_at(self.step)
                out = forward(shard_batch(batch, self.rank, self.world_size))
                loss = sum_losses(out)
                self.optim.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(
                    self.module.parameters(), cfg.grad_clip if cfg.grad_clip > 0 else math.inf
                )
                scalars = self._mean_over_ranks({**_scalars(out), "loss": loss.detach().float()})
                if not (math.isfinite(scalars["loss"]) and math.isfinite(float(grad_norm))):
                    bad_in_a_row += 1
                    self._skip(scalars, float(grad_norm), bad_in_a_row, i)
                    continue
                bad_in_a_row = 0
                self.optim.step()
                self.step += 1
                for k, v in scalars.items():
                    self.window.setdefault(k, []).append(v)
                self.window.setdefault("grad_norm", []).append(float(grad_norm))
                bar.update(1)
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    self.last_metrics = {k: sum(v) / len(v) for k, v in self.window.items()}
                    self.last_metrics["lr"] = cfg.lr_at(self.step - 1)
                    self.last_metrics["steps_per_s"] = cfg.log_every / max(time.time() - t0, 1e-9)
                    t0 = time.time()
                    self.window.clear()
                    self.logger.log(self.step, **self.last_metrics)
                    bar.set_postfix(loss=f"{self.last_metrics['loss']:.4f}")
                if eval_fn is not None and eval_every and self.step % eval_every == 0 and self.step < cfg.steps:
                    self._evaluate(eval_fn)
                if self.step % cfg.ckpt_every == 0 or self.step == cfg.steps:
                    self.save()
                if self.step >= cfg.steps:
                    break
            else:
                if n_batches == 0:
                    raise ValueError(
                        f"{self.stage}: epoch {self.epoch} yielded no batches (too few scenes for the batch size?)"
                    )
                self.epoch += 1
                self.batch_in_epoch = 0
                continue
            break
        bar.close()

    def _mean_over_ranks(self, scalars: dict[str, torch.Tensor]) -> dict[str, float]:
        keys = sorted(scalars)
        vec = torch.stack([scalars[k].cpu().double() for k in keys])
        if self.world_size > 1:
            import torch.distributed as dist

            dev = next(self.module.parameters()).device if dist.get_backend() == "nccl" else torch.device("cpu")
            vec = vec.to(dev)
            dist.all_reduce(vec)
            vec = vec.cpu() / self.world_size
        return {k: float(v) for k, v in zip(keys, vec.tolist())}

    def _skip(self, scalars: dict[str, float], grad_norm: float, bad_in_a_row: int, batch_index: int) -> None:
        """A non-finite loss or gradient: no update; log it; stop after ``max_nonfinite`` in a row."""
        self.optim.zero_grad(set_to_none=True)
        where = f"step {self.step + 1} (epoch {self.epoch}, batch {batch_index})"
        what = {k: v for k, v in scalars.items() if not math.isfinite(v)} or {"grad_norm": grad_norm}
        warnings.warn(
            f"{self.stage}: non-finite {what} at {where}; step skipped ({bad_in_a_row} in a row)", stacklevel=3
        )
        self.logger.log(
            self.step + 1,
            skipped_nonfinite=1,
            nonfinite_in_a_row=bad_in_a_row,
            grad_norm=grad_norm,
            **{k: v for k, v in scalars.items()},
        )
        if bad_in_a_row >= self.cfg.max_nonfinite:
            self.logger.close()
            if self._lock is not None:
                self._lock.release()
            meta = self.ckpt_dir / "meta.json"
            kept = (
                f"the last good checkpoint is {self.ckpt_dir} (step {json.loads(meta.read_text())['step']})"
                if meta.is_file()
                else "no checkpoint was written yet"
            )
            raise TrainingDiverged(
                f"{self.stage}: {bad_in_a_row} non-finite losses or gradients in a row, last at {where} "
                f"({what}); stopped, {kept}. Lower --optim.lr or check the data"
            )

    def _evaluate(self, eval_fn: Callable[[], dict[str, float]]) -> None:
        self.module.eval()
        with torch.no_grad():
            metrics = eval_fn()
        self.module.train()
        self.last_metrics.update({f"eval/{k}": float(v) for k, v in metrics.items()})
        self.logger.log(self.step, **{f"eval/{k}": v for k, v in metrics.items()})
