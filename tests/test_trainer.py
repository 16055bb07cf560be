"""The shared supervised loop: loss falls, checkpoints are atomic, a killed run resumes."""

import torch

from coworld_rl.checkpoint import load_checkpoint
from coworld_rl.runlog import read_metrics
from coworld_rl.trainer import OptimConfig, Trainer


def _data(epoch):
    g = torch.Generator().manual_seed(epoch)
    for _ in range(4):
        x = torch.randn(16, 3, generator=g)
        yield x, x @ torch.tensor([1.0, -2.0, 0.5])


def _loss(model):
    def fn(batch):
        x, y = batch
        err = model(x).squeeze(-1) - y
        return {"loss_mse": (err**2).mean(), "mae": err.abs().mean()}

    return fn


def test_loss_falls_and_checkpoint_written(tmp_path):
    model = torch.nn.Linear(3, 1)
    cfg = OptimConfig(steps=60, lr=0.05, warmup_steps=0, log_every=10, ckpt_every=25)
    out = Trainer(model, cfg, tmp_path, stage="toy", config=cfg).fit(_loss(model), _data)
    rows = read_metrics(tmp_path)
    assert rows[-1]["step"] == 60 and rows[-1]["loss_mse"] < 0.1 * rows[0]["loss_mse"]
    assert out["mae"] == rows[-1]["mae"]
    ck = load_checkpoint(tmp_path / "checkpoint", stage="toy")
    assert ck.meta["step"] == 60 and torch.equal(ck.state_dict["weight"], model.weight.detach())


def test_resume_continues_from_last_checkpoint(tmp_path):
    cfg = OptimConfig(steps=20, lr=0.05, warmup_steps=0, log_every=5, ckpt_every=10)
    model = torch.nn.Linear(3, 1)
    Trainer(model, cfg, tmp_path, stage="toy", config=cfg).fit(_loss(model), _data)
    # a longer run in the same folder starts at step 20, with the saved weights
    cfg2 = OptimConfig(steps=30, lr=0.05, warmup_steps=0, log_every=5, ckpt_every=10)
    model2 = torch.nn.Linear(3, 1)
    tr = Trainer(model2, cfg2, tmp_path, stage="toy", config=cfg2)
    assert tr.step == 20 and torch.equal(model2.weight, model.weight)
    tr.fit(_loss(model2), _data)
    steps = [r["step"] for r in read_metrics(tmp_path)]
    assert steps == [5, 10, 15, 20, 25, 30]


def test_finished_run_needs_same_config_and_all_steps(tmp_path):
    from coworld_rl.trainer import finished_run

    cfg = OptimConfig(steps=10, lr=0.05, warmup_steps=0, log_every=5, ckpt_every=5)
    assert not finished_run(tmp_path, "toy", cfg, cfg.steps)
    model = torch.nn.Linear(3, 1)
    Trainer(model, cfg, tmp_path, stage="toy", config=cfg).fit(_loss(model), _data)
    assert finished_run(tmp_path, "toy", cfg, cfg.steps)
    assert not finished_run(tmp_path, "other-stage", cfg, cfg.steps)
    longer = OptimConfig(steps=20, lr=0.05, warmup_steps=0, log_every=5, ckpt_every=5)
    assert not finished_run(tmp_path, "toy", longer, longer.steps)
