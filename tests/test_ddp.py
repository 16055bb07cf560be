"""Scale-out: the trainer under DDP (2 CPU processes, gloo on 127.0.0.1) matches one process on the
same global batch (the Ray paths are in ``test_ray.py``)."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch

from coworld_rl.runlog import read_metrics
from coworld_rl.trainer import OptimConfig, Trainer, shard_batch

CFG = OptimConfig(steps=12, batch_size=8, lr=0.05, warmup_steps=0, log_every=1, ckpt_every=6)


def _toy_fit(run_dir: Path) -> None:
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))

    def batches(epoch):
        g = torch.Generator().manual_seed(epoch)
        for _ in range(3):
            x = torch.randn(CFG.batch_size, 3, generator=g)
            yield {"x": x, "y": torch.sin(x).sum(-1)}

    def loss(batch):
        err = model(batch["x"]).squeeze(-1) - batch["y"]
        return {"loss_mse": (err**2).mean(), "mae": err.abs().mean()}

    Trainer(model, CFG, run_dir, stage="toy", config=CFG).fit(loss, batches)


def _rank_main(rank: int, world_size: int, port: int, run_dir: str) -> None:
    os.environ.update(
        RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world_size), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    torch.set_num_threads(1)
    _toy_fit(Path(run_dir))
    # both ranks done before either tears gloo down: rank 1 once aborted (SIGABRT, "terminate called
    # without an active exception") destroying its group while rank 0 was still finishing
    torch.distributed.barrier()
    torch.distributed.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_shard_batch_strides_every_kind():
    from coworld_rl.data import collate
    from coworld_rl.testing import synthetic_scenes

    x = torch.arange(8)
    assert shard_batch((x, {"a": x}), 1, 2)[1]["a"].tolist() == [1, 3, 5, 7]
    b = shard_batch(collate(synthetic_scenes(4)), 0, 2)
    assert len(b) == 2 and b.history.shape[0] == 2
    with pytest.raises(ValueError, match="divide"):
        shard_batch(torch.arange(5), 0, 2)


def test_two_process_ddp_matches_one_process(tmp_path):
    _toy_fit(tmp_path / "single")
    torch.multiprocessing.spawn(_rank_main, args=(2, _free_port(), str(tmp_path / "ddp")), nprocs=2, join=True)
    single, ddp = read_metrics(tmp_path / "single"), read_metrics(tmp_path / "ddp")
    assert [r["step"] for r in ddp] == list(range(1, CFG.steps + 1))  # rank 0 alone logged
    for a, b in zip(single, ddp):
        for k in ("loss", "loss_mse", "mae", "grad_norm"):
            assert abs(a[k] - b[k]) <= 1e-5 * max(1.0, abs(a[k])), (a["step"], k, a[k], b[k])
    meta = json.loads((tmp_path / "ddp" / "checkpoint" / "meta.json").read_text())
    assert meta["world_size"] == 2 and meta["step"] == CFG.steps
    from safetensors.torch import load_file

    w1, w2 = (load_file(str(tmp_path / d / "checkpoint" / "model.safetensors")) for d in ("single", "ddp"))
    assert all(torch.allclose(w1[k], w2[k], atol=1e-5) for k in w1)
