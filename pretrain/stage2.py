"""``coworld-rl pretrain stage2``: multi-expert representation learning (paper §3.3).

::

    coworld-rl pretrain stage2 --data DIR --out runs/NAME [--teachers DIR] [--stage1 DIR] [--experts EgoT+Sem]

Trains the expert-token VLM (:mod:`coworld_rl.models.vlm`) with the objective of
:mod:`coworld_rl.models.vlm.stage2`. ``--teachers`` (a ``pretrain teachers`` run) is needed by the
sem/geo groups, ``--stage1`` (a Stage 1 run) by the dyn group; the world model trains with L_dyn.
``--experts`` picks a Table 4 configuration: ``EgoT``, ``EgoT+Geo``, ``EgoT+Sem``, ``EgoT+Sem+Dyn``,
``EgoT+Geo+Sem``, ``all`` (the default keeps the ``--vlm.use-*`` flags).

Run folder ``OUT/stage2/{config.json, metrics.jsonl, checkpoint/, teacher_targets.safetensors}``;
the checkpoint holds ``vlm.*`` (+ ``world_model.*``) weights, ``tokenizer.json``, ``qwen_config.json``
and ``vlm_extra.json``, and is a planner for ``coworld-rl eval --planner``. A killed run resumes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from coworld_rl.checkpoint import find_checkpoint
from coworld_rl.config import cli, seed_everything
from coworld_rl.data import SUBSETS, collate, iterate_batches, load_scenes
from coworld_rl.models.teachers import Teachers
from coworld_rl.models.vlm import (
    ExpertVLM,
    Stage2LossConfig,
    Stage2Model,
    TargetCache,
    TextTokenizer,
    VLMConfig,
    build_vlm,
    driving_prompt,
)
from coworld_rl.models.wm import WorldModel
from coworld_rl.pretrain.stage1 import cached_latents
from coworld_rl.pretrain.teachers import load_train_scenes
from coworld_rl.trainer import OptimConfig, Trainer, finished_run
from coworld_rl.types import observe

TABLE4: dict[str, tuple[bool, bool, bool]] = {
    # name: (use_sem, use_geo, use_dyn); EgoT (trajectory) is always on
    "EgoT": (False, False, False),
    "EgoT+Geo": (False, True, False),
    "EgoT+Sem": (True, False, False),
    "EgoT+Sem+Dyn": (True, False, True),
    "EgoT+Geo+Sem": (True, True, False),
    "all": (True, True, True),
}
"""Table 4's expert-token configurations (paper: PDMS 83.7, 85.1, 85.2, 87.3, 87.7, 88.7)."""


@dataclass
class Stage2Config:
    """``pretrain stage2`` options."""

    data: Path = Path("data/tiny")
    """Data directory written by ``coworld-rl collect``."""
    out: Path = Path("runs/tiny")
    """Run folder; Stage 2 goes to ``OUT/stage2``."""
    teachers: Path | None = None
    """``pretrain teachers`` run (or checkpoint) folder; needed by the sem/geo groups."""
    stage1: Path | None = None
    """Stage 1 run (or checkpoint) folder; needed by the dyn group."""
    experts: str = ""
    """Table 4 configuration (one of TABLE4's names); empty keeps the vlm.use_* flags."""
    subset: str = "auto"
    """Training scenes: ``auto`` (challenging when the manifest lists it, else all, warned), ``challenging`` or
    ``all``."""
    limit: int = 0
    """Use at most this many training scenes (0 = all)."""
    eval_scenes: int = 64
    """Val scenes for the in-training ADE check (0 disables; test is never read in training)."""
    eval_every: int = 100
    """Steps between in-training ADE checks."""
    cache_targets: bool = True
    """Keep the pooled teacher targets on disk (``OUT/stage2/teacher_targets.safetensors``)."""
    threads: int = 1
    """torch CPU threads."""
    device: str = "cpu"
    """Torch device."""
    vlm: VLMConfig = field(default_factory=VLMConfig)
    """The VLM and its expert tokens."""
    loss: Stage2LossConfig = field(default_factory=Stage2LossConfig)
    """Loss weights."""
    optim: OptimConfig = field(
        default_factory=lambda: OptimConfig(
            steps=400, batch_size=16, lr=1e-3, warmup_steps=30, log_every=10, ckpt_every=100
        )
    )
    """Optimisation."""

    def __post_init__(self) -> None:
        if self.experts:
            if self.experts not in TABLE4:
                raise ValueError(f"Stage2Config.experts must be one of {sorted(TABLE4)}, got {self.experts!r}")
            self.vlm.use_sem, self.vlm.use_geo, self.vlm.use_dyn = TABLE4[self.experts]
        if self.subset not in SUBSETS:
            raise ValueError(f"Stage2Config.subset must be one of {SUBSETS}, got {self.subset!r}")

    def check_inputs(self) -> None:
        """The enabled groups have their inputs (checked at run time, so presets stay buildable)."""
        if (self.vlm.use_sem or self.vlm.use_geo) and self.teachers is None:
            raise SystemExit(
                f"pretrain stage2: configuration {self.vlm.label} needs --teachers (a `pretrain teachers` "
                f"run); or pick one without Sem/Geo, e.g. --experts EgoT"
            )
        if self.vlm.use_dyn and self.stage1 is None:
            raise SystemExit(
                f"pretrain stage2: configuration {self.vlm.label} needs --stage1 (a Stage 1 run); "
                f"or pick one without Dyn, e.g. --experts EgoT+Geo+Sem"
            )


def tiny() -> Stage2Config:
    return Stage2Config()


def full() -> Stage2Config:
    return Stage2Config(
        data=Path("data/full"),
        out=Path("runs/full"),
        device="cuda",
        threads=8,
        eval_scenes=512,
        eval_every=2000,
        vlm=VLMConfig(
            model_id="Qwen/Qwen3-VL-2B-Instruct",
            patch_size=16,
            image_size=448,
            n_sem=16,
            n_geo=16,
            n_dyn=16,
            n_traj=8,
            head_hidden=1024,
            expert_token="<|box_start|>",
            pad_token="<|endoftext|>",
        ),
        optim=OptimConfig(steps=40000, batch_size=32, lr=2e-5, warmup_steps=1000, ckpt_every=2000),
    )


def load_world_model(stage1: Path, device: str):
    """The Stage 1 world model (``coworld_rl.models.wm.WorldModel``), trainable."""
    wm = WorldModel.from_checkpoint(stage1, device=device).train()
    wm.requires_grad_(False)
    wm.dit.requires_grad_(True)  # the DiT trains with L_dyn (paper Stage 2); the VAE stays frozen
    return wm


def _vlm_for_run(cfg: Stage2Config, scenes, run_dir: Path) -> ExpertVLM:
    """A fresh VLM; on resume the stored tokenizer is reused so token ids stay the same."""
    tok_file = run_dir / "checkpoint" / "tokenizer.json"
    if tok_file.is_file() and not cfg.vlm.model_id:
        return ExpertVLM(cfg.vlm, TextTokenizer.from_json(tok_file.read_text()))
    prompts = [
        driving_prompt(
            s.command, torch.from_numpy(s.history), torch.from_numpy(s.velocity), torch.from_numpy(s.acceleration)
        )
        for s in scenes
    ]
    return build_vlm(cfg.vlm, prompts)


def train_stage2(cfg: Stage2Config) -> Path:
    """Train Stage 2; returns the checkpoint folder."""
    cfg.check_inputs()
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.optim.seed)
    run_dir = Path(cfg.out) / "stage2"
    if finished_run(run_dir, ExpertVLM.STAGE, cfg, cfg.optim.steps):
        print(f"stage2: {run_dir} is finished with this config ({cfg.optim.steps} steps); nothing to do")
        return run_dir / "checkpoint"
    scenes = load_train_scenes(cfg.data, cfg.subset, limit=cfg.limit)
    if len(scenes) < cfg.optim.batch_size:
        raise SystemExit(f"{cfg.data}: {len(scenes)} training scenes < batch_size {cfg.optim.batch_size}")
    # held-out metrics on val (data collected before the val split has none: no eval); test is never read here
    val = load_scenes(cfg.data, "val", "all", limit=cfg.eval_scenes) if cfg.eval_scenes else []

    vlm = _vlm_for_run(cfg, scenes, run_dir)
    vlm.set_traj_stats(torch.stack([torch.from_numpy(s.future) for s in scenes]))
    targets, teachers = None, None
    parents = []
    if cfg.vlm.use_sem or cfg.vlm.use_geo:
        teachers = Teachers.from_checkpoint(cfg.teachers, device=cfg.device)
        tdir = find_checkpoint(cfg.teachers)
        parents.append(str(tdir))
        meta = {"teachers": str(tdir.resolve()), "teachers_mtime": (tdir / "model.safetensors").stat().st_mtime}
        targets = TargetCache(teachers, cfg.vlm.n_tokens("sem"), cfg.vlm.n_tokens("geo"), meta)
        targets.fill(scenes, path=run_dir / "teacher_targets.safetensors" if cfg.cache_targets else None)
    world_model = None
    if cfg.vlm.use_dyn:
        world_model = load_world_model(cfg.stage1, cfg.device)
        parents.append(str(find_checkpoint(cfg.stage1)))
    vlm.add_projections(
        teachers.d_jepa if teachers else None,
        teachers.d_geo if teachers else None,
        int(world_model.cond_dim) if world_model is not None else None,
    )
    model = Stage2Model(vlm, cfg.loss, targets, world_model).to(cfg.device)
    if world_model is not None:  # the VAE is frozen: encode every clip once, before the timed loop
        ids = {s.scene_id for s in scenes}
        cached = {k: v for k, v in cached_latents(cfg.stage1, world_model.vae).items() if k in ids}
        print(f"stage2: {model.add_latents(cached)} of {len(scenes)} clips' latents from Stage 1's cache", flush=True)
        for b in iterate_batches([s for s in scenes if s.scene_id not in cached], 32):
            model.latents(b.to(cfg.device))

    trainer = Trainer(
        model,
        cfg.optim,
        run_dir,
        stage=ExpertVLM.STAGE,
        config=cfg,
        parent=";".join(parents) or None,
        extra_files=vlm.extra_files,
    )

    def batches(epoch):
        return iterate_batches(scenes, cfg.optim.batch_size, shuffle=True, seed=cfg.optim.seed + epoch, drop_last=True)

    def eval_fn():
        ade, fde, n = 0.0, 0.0, 0
        for b in iterate_batches(val, 32):  # the planner sees Observations; the future is the target only
            err = (
                vlm.plan(collate(observe(b.scenes)).to(cfg.device))[..., :2] - b.future.to(cfg.device)[..., :2]
            ).norm(dim=-1)
            ade, fde, n = ade + float(err.mean(1).sum()), fde + float(err[:, -1].sum()), n + len(b)
        return {"val_ade_m": ade / n, "val_fde_m": fde / n}

    metrics = trainer.fit(
        model.loss, batches, eval_fn=eval_fn if val else None, eval_every=cfg.eval_every, desc=f"stage2 {vlm.cfg.label}"
    )
    print(
        f"stage2 {vlm.cfg.label}: {trainer.step} steps, "
        + ", ".join(f"{k}={v:.4g}" for k, v in metrics.items() if "loss" in k or "ade" in k or "cos" in k)
    )
    print(f"checkpoint: {trainer.ckpt_dir}")
    return trainer.ckpt_dir


PRESETS = {"tiny": tiny, "full": full}
run = train_stage2
"""The job's ``run(cfg)``: :func:`train_stage2`."""


def main(argv: list[str] | None = None) -> int:
    run(cli(PRESETS, argv, prog="coworld-rl pretrain stage2", description=__doc__))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
