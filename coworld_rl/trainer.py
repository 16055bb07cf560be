"""The supervised training loop shared by the VAE, teachers and Stages 1–3.

Every supervised job is the same loop: draw a batch, sum the ``loss_*`` terms its loss function
returns, step AdamW, log, checkpoint, resume. The stages differ only in the module and the loss
function, so they pass those in and keep one readable loop here::

    trainer = Trainer(model, cfg.optim, run_dir, stage="stage1", config=cfg, parent=vae_ckpt)
    trainer.fit(loss_fn=lambda batch: model.loss(batch), batches=lambda epoch: iterate_batches(...))

Run folder: ``run_dir/{config.json, metrics.jsonl, checkpoint/}``. ``checkpoint/`` is rewritten
atomically every ``ckpt_every`` steps and at the end, with the optimiser state in ``trainer.pt``
(read with ``weights_only=True``). A killed run started again with the same ``run_dir`` resumes
from the last checkpoint: weights, optimiser, step counter and the data epoch (batches restart at
the start of that epoch, reshuffled by its seed).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import torch
from tqdm.auto import tqdm

from coworld_rl.checkpoint import load_checkpoint, save_checkpoint, to_jsonable
from coworld_rl.runlog import MetricsLogger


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

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"OptimConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ValueError(f"OptimConfig.lr must be > 0, got {self.lr}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"OptimConfig.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")

    def lr_at(self, step: int) -> float:
        if step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        frac = (step - self.warmup_steps) / max(1, self.steps - self.warmup_steps)
        return self.lr * (self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))


def finished_run(run_dir: Path | str, stage: str, config: Any, steps: int) -> bool:
    """True when ``run_dir/checkpoint`` is a finished ``stage`` run (at least ``steps`` steps) written
    with exactly ``config``: a repeated command can then skip its preparation and training.

    Any difference in the config (more steps, other data, other sizes) returns False, and the job
    runs as usual (the :class:`Trainer` resumes from the checkpoint).
    """
    ckpt = Path(run_dir) / "checkpoint"
    try:
        meta = json.loads((ckpt / "meta.json").read_text())
        saved = json.loads((ckpt / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if meta.get("stage") != stage or int(meta.get("step", 0)) < steps or not (ckpt / "model.safetensors").is_file():
        return False
    return saved == json.loads(json.dumps(to_jsonable(config), sort_keys=True))


def sum_losses(out: dict[str, torch.Tensor]) -> torch.Tensor:
    """Sum of the ``loss_*`` entries (each already weighted by the loss function)."""
    terms = [v for k, v in out.items() if k.startswith("loss_")]
    if not terms:
        raise ValueError(f"loss function returned no 'loss_*' entry, keys: {sorted(out)}")
    return torch.stack([t.float() for t in terms]).sum()


class Trainer:
    """AdamW over ``module``'s trainable parameters, with logging, checkpoints and resume.

    ``extra_files`` is called at every checkpoint and returns files to store beside the weights
    (e.g. a tokenizer). ``state_dict_fn`` picks what to save (default: the whole module).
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
    ):
        self.module, self.cfg, self.stage, self.config, self.parent = module, cfg, stage, config, parent
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoint"
        self.extra_files = extra_files or (lambda: {})
        self.state_dict_fn = state_dict_fn or module.state_dict
        params = [p for p in module.parameters() if p.requires_grad]
        if not params:
            raise ValueError(f"{stage}: the module has no trainable parameters")
        self.optim = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.step = 0
        self.epoch = 0
        self.last_metrics: dict[str, float] = {}
        self.run_dir.mkdir(parents=True, exist_ok=True)
        resumed = resume and (self.ckpt_dir / "trainer.pt").is_file()
        if resumed:
            self._resume()
        (self.run_dir / "config.json").write_text(json.dumps(to_jsonable(config), indent=2, sort_keys=True) + "\n")
        self.logger = MetricsLogger(self.run_dir, resume_step=self.step if resumed else None)

    # ------------------------------------------------------------------------------ checkpoints
    def _resume(self) -> None:
        ckpt = load_checkpoint(self.ckpt_dir, stage=self.stage)
        missing, unexpected = self.module.load_state_dict(ckpt.state_dict, strict=False)
        if unexpected or [k for k in missing if k in dict(self.module.named_parameters())]:
            raise RuntimeError(f"{self.ckpt_dir}: checkpoint does not fit the model (missing {missing[:5]}, unexpected {unexpected[:5]})")
        state = ckpt.trainer_state() or {}
        if "optim" in state:
            self.optim.load_state_dict(state["optim"])
        self.step = int(state.get("step", ckpt.meta["step"]))
        self.epoch = int(state.get("epoch", 0))
        if "rng" in state:
            torch.set_rng_state(state["rng"])

    def save(self) -> Path:
        return save_checkpoint(
            self.ckpt_dir,
            state_dict=self.state_dict_fn(),
            config=self.config,
            stage=self.stage,
            step=self.step,
            metrics=self.last_metrics,
            parent=self.parent,
            trainer_state={"optim": self.optim.state_dict(), "step": torch.tensor(self.step),
                           "epoch": torch.tensor(self.epoch), "rng": torch.get_rng_state()},
            extra_files=self.extra_files(),
        )

    # ------------------------------------------------------------------------------ the loop
    def fit(
        self,
        loss_fn: Callable[[Any], dict[str, torch.Tensor]],
        batches: Callable[[int], Iterable[Any]],
        eval_fn: Callable[[], dict[str, float]] | None = None,
        eval_every: int = 0,
        desc: str | None = None,
    ) -> dict[str, float]:
        """Train until ``cfg.steps``. ``batches(epoch)`` yields one epoch of batches.

        Returns the last logged metrics. ``eval_fn`` runs every ``eval_every`` steps and at the end;
        its values are logged under ``eval/``.
        """
        cfg = self.cfg
        if self.step >= cfg.steps:
            return self.last_metrics
        self.module.train()
        bar = tqdm(total=cfg.steps, initial=self.step, desc=desc or self.stage, dynamic_ncols=True, leave=False)
        window: dict[str, list[float]] = {}
        t0 = time.time()
        while self.step < cfg.steps:
            for batch in batches(self.epoch):
                for group in self.optim.param_groups:
                    group["lr"] = cfg.lr_at(self.step)
                out = loss_fn(batch)
                loss = sum_losses(out)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"{self.stage}: non-finite loss at step {self.step}: "
                                             f"{ {k: float(v) for k, v in out.items() if torch.is_tensor(v) and v.numel() == 1} }")
                self.optim.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = (torch.nn.utils.clip_grad_norm_(self.module.parameters(), cfg.grad_clip)
                             if cfg.grad_clip > 0 else torch.tensor(0.0))
                self.optim.step()
                self.step += 1
                for k, v in out.items():
                    if torch.is_tensor(v) and v.numel() == 1:
                        window.setdefault(k, []).append(float(v.detach()))
                window.setdefault("loss", []).append(float(loss.detach()))
                window.setdefault("grad_norm", []).append(float(grad_norm))
                bar.update(1)
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    self.last_metrics = {k: sum(v) / len(v) for k, v in window.items()}
                    self.last_metrics["lr"] = cfg.lr_at(self.step - 1)
                    self.last_metrics["steps_per_s"] = cfg.log_every / max(time.time() - t0, 1e-9)
                    t0 = time.time()
                    window.clear()
                    self.logger.log(self.step, **self.last_metrics)
                    bar.set_postfix(loss=f"{self.last_metrics['loss']:.4f}")
                if eval_fn is not None and eval_every and self.step % eval_every == 0 and self.step < cfg.steps:
                    self._evaluate(eval_fn)
                if self.step % cfg.ckpt_every == 0 or self.step == cfg.steps:
                    self.save()
                if self.step >= cfg.steps:
                    break
            else:
                self.epoch += 1
                continue
            break
        bar.close()
        if eval_fn is not None:
            self._evaluate(eval_fn)
            self.save()
        self.logger.close()
        return self.last_metrics

    def _evaluate(self, eval_fn: Callable[[], dict[str, float]]) -> None:
        self.module.eval()
        with torch.no_grad():
            metrics = eval_fn()
        self.module.train()
        self.last_metrics.update({f"eval/{k}": float(v) for k, v in metrics.items()})
        self.logger.log(self.step, **{f"eval/{k}": v for k, v in metrics.items()})
