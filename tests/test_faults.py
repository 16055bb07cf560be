"""Faults a careful user would try, and what the library does with each (issues 12 and 31).

``docs/faults.md`` lists every fault with its outcome and the test here that tries it
(``test_fault_table_names_existing_tests`` checks the table against this file, whatever runs and in
whatever order). In every one the data and the last good checkpoint survive and nothing is silently
dropped or shrunk:

* kills of real processes (SIGKILL, no clean-up) after a checkpoint and inside the checkpoint swap,
  for the shared trainer, the teachers and Stage 3: the resumed runs end bit-identical (weights and
  metrics) to runs never killed;
* a resume with a changed config (refused, naming the field; allowed and recorded with an override);
* a torn last line in metrics.jsonl; stale ``.tmp-PID`` files; a damaged ``trainer.pt``; a missing
  ``meta.json``; a full disk while checkpointing;
* a NaN loss (skipped, logged; too many in a row stop with the last good checkpoint kept);
* a moved and a copied run tree (parents resolve inside the tree; a changed parent is refused);
* a deleted and a damaged shard under ``collect`` (rebuilt from their seeds), a data set smaller
  than its manifest, positions of 1e9 in a shard; the bad-flag cases of the CLI (one line, no
  traceback unless ``--debug``);
* (issue 31) NaN / inf float flags and unusable devices refused at parse time; a DAgger replay file
  with flipped bits, a damaged checkpoint file, non-finite weights, NaN losses in every RL update
  path; two jobs into one run folder; a copied run whose parent is gone (no unchecked absolute
  path); empty, truncated, 0-byte and text npz files for ``score``; a negative EP reference; a
  stopped plan in every scorer dtype, fast and not.

The module also runs as a script (``python tests/test_faults.py ROOT``): the three kill jobs, one
after another, in a fresh process that the test kills.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from coworld_rl.checkpoint import CheckpointError, find_checkpoint, load_checkpoint, save_checkpoint
from coworld_rl.runlog import read_metrics
from coworld_rl.trainer import ConfigMismatch, OptimConfig, Trainer, TrainingDiverged

TESTS = Path(__file__).resolve().parent


# ============================================================================ the three kill jobs
def toy_job(root: Path) -> None:
    """The shared trainer on a toy regression that draws from every RNG (torch, a generator, numpy,
    python, dropout); 4 batches per epoch, checkpoints at epoch ends, logging windows across them."""
    torch.manual_seed(0), np.random.seed(0), random.seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Dropout(0.2), torch.nn.Linear(8, 1))
    gen = torch.Generator().manual_seed(1)
    cfg = OptimConfig(steps=14, batch_size=8, lr=0.02, warmup_steps=2, log_every=3, ckpt_every=4)

    def batches(epoch):
        g = torch.Generator().manual_seed(epoch)
        for _ in range(4):
            x = torch.randn(8, 3, generator=g)
            yield x, x @ torch.tensor([1.0, -2.0, 0.5])

    def loss(batch):
        x, y = batch
        x = x + 0.01 * torch.randn(x.shape, generator=gen) + float(np.random.normal()) * 1e-3 + random.random() * 1e-3
        err = model(x).squeeze(-1) - y
        return {"loss_mse": (err**2).mean(), "mae": err.abs().mean()}

    tr = Trainer(model, cfg, root / "toy", stage="toy", config=cfg, generators={"noise": gen})
    tr.fit(loss, batches, eval_fn=lambda: {"w0": float(model[0].weight[0, 0])}, eval_every=5)


SMALL_TEACHERS = dict(
    jepa=dict(image_size=32, patch_size=8, hidden_size=32, num_layers=1, pred_hidden_size=32, pred_num_layers=1),
    geo=dict(image_size=32, width=8, feature_dim=16, raster_size=8, view_metres=64.0),
)


def teachers_job(root: Path, data: Path) -> None:
    """``pretrain teachers`` on 8 scenes, batch 4: every checkpoint falls on an epoch end."""
    from coworld_rl.models.teachers import GeoConfig, JEPAConfig, TeachersConfig
    from coworld_rl.pretrain.teachers import TeachersRunConfig, train_teachers

    t = TeachersConfig(jepa=JEPAConfig(**SMALL_TEACHERS["jepa"]), geo=GeoConfig(**SMALL_TEACHERS["geo"]))
    train_teachers(
        TeachersRunConfig(
            data=data,
            out=root,
            subset="all",
            limit=8,
            teachers=t,
            threads=1,
            optim=OptimConfig(steps=6, batch_size=4, lr=1e-3, warmup_steps=1, log_every=1, ckpt_every=2),
        )
    )


def stage3_job(root: Path, data: Path) -> None:
    """Stage 3 on fake frozen models (tests/test_stage3.py), 2 batches per epoch, evaluation every 3 steps."""
    sys.path.insert(0, str(TESTS))
    from test_stage3 import FakeTeachers, FakeVLM

    from coworld_rl.models import hmef as H
    from coworld_rl.pretrain import stage3

    model = H.HMEFConfig(d_model=32, n_heads=4, n_layers=1, expert_layers=1, n_latents=2, mlp_ratio=2.0)
    cfg = stage3.Stage3Config(
        data=data,
        stage2=data.parent / "stage2",
        teachers=data.parent / "teachers",
        out=root,
        subset="all",
        model=model,
        threads=1,
        feature_batch=16,
        eval_every=3,
        optim=OptimConfig(steps=8, batch_size=16, lr=1e-3, warmup_steps=2, log_every=2, ckpt_every=2),
    )
    stage3.train(cfg, FakeVLM.from_checkpoint(None), FakeTeachers())


def run_jobs(root: Path) -> None:
    data = root.parent / "data"
    toy_job(root)
    teachers_job(root, data)
    stage3_job(root, data)


def _volatile(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in ("time", "steps_per_s")}


def assert_same_run(a: Path, b: Path) -> None:
    wa, wb = (
        load_file(str(a / "checkpoint" / "model.safetensors")),
        load_file(str(b / "checkpoint" / "model.safetensors")),
    )
    assert wa.keys() == wb.keys()
    differ = [k for k in wa if not torch.equal(wa[k], wb[k])]
    assert not differ, f"{b.name}: {len(differ)} of {len(wa)} tensors differ after resume, e.g. {differ[:3]}"
    assert [_volatile(r) for r in read_metrics(a)] == [_volatile(r) for r in read_metrics(b)]
    ma, mb = (json.loads((p / "checkpoint" / "meta.json").read_text()) for p in (a, b))
    assert _volatile(ma["metrics"]) == _volatile(mb["metrics"]) and ma["step"] == mb["step"]


@pytest.fixture(scope="module")
def kill_data(tmp_path_factory) -> Path:
    sys.path.insert(0, str(TESTS))
    from test_stage3 import write_data_and_fake_parents

    from coworld_rl.testing import synthetic_scenes

    tmp = tmp_path_factory.mktemp("kill")
    train, test = synthetic_scenes(40, seed=1), [s.replace(split="test") for s in synthetic_scenes(8, seed=2)]
    write_data_and_fake_parents(tmp, train, test)
    return tmp


def _run_script(root: Path, fault: str | None) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    env.pop("COWORLD_RL_FAULT", None)
    if fault:
        env["COWORLD_RL_FAULT"] = fault
    return subprocess.run([sys.executable, __file__, str(root)], env=env, capture_output=True, text=True, timeout=300)


def test_killed_jobs_resume_bit_exact(kill_data):
    """SIGKILL after a checkpoint at an epoch end (toy: step 8; teachers: step 2), and inside the
    checkpoint swap (Stage 3, 2nd save: no ``checkpoint/`` on disk, only its ``.old`` copy); each
    restart resumes, and the finished runs equal runs never killed."""
    import threading

    killed = kill_data / "killed"
    stage3_ckpt = killed / "stage3" / "checkpoint"
    results: list = []

    def chain():  # the killed processes, one after another, beside the reference run (2 cores)
        for fault in ("after-checkpoint@toy:2", "after-checkpoint@teachers:1", "checkpoint-swap@stage3:2"):
            results.append((fault, _run_script(killed, fault).returncode))
        results.append(("swap window", stage3_ckpt.exists(), bool(list(stage3_ckpt.parent.glob(".checkpoint.old-*")))))
        p = _run_script(killed, None)
        results.append(("restart", p.returncode, p.stderr[-3000:]))

    t = threading.Thread(target=chain)
    t.start()
    run_jobs(kill_data / "reference")
    t.join()
    for fault, rc in results[:3]:
        assert rc == -9, (fault, rc)  # really killed (SIGKILL)
    assert results[3][1:] == (False, True), "the Stage 3 kill should land between the two renames"
    assert results[4][1] == 0, results[4][2]
    assert stage3_ckpt.is_dir() and not list(stage3_ckpt.parent.glob(".checkpoint.*-*"))  # recovered, cleaned
    for job in ("toy", "teachers", "stage3"):
        assert_same_run(kill_data / "reference" / job, killed / job)
    ref = json.loads((kill_data / "reference" / "stage3" / "summary.json").read_text())["metrics"]
    got = json.loads((killed / "stage3" / "summary.json").read_text())["metrics"]
    assert ref["eval/ade"] == got["eval/ade"]


# ============================================================================ trainer and checkpoints
def _toy(tmp_path: Path, steps: int = 6, **kw):
    cfg = OptimConfig(steps=steps, batch_size=8, lr=0.05, warmup_steps=0, log_every=2, ckpt_every=2, **kw)
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)

    def batches(epoch):
        g = torch.Generator().manual_seed(epoch)
        for _ in range(3):
            x = torch.randn(8, 3, generator=g)
            yield x, x.sum(-1)

    def loss(batch):
        return {"loss_mse": ((model(batch[0]).squeeze(-1) - batch[1]) ** 2).mean()}

    return model, cfg, batches, loss


def test_resume_with_a_changed_config_is_refused_or_recorded(tmp_path):
    model, cfg, batches, loss = _toy(tmp_path)
    Trainer(model, cfg, tmp_path, stage="toy", config=cfg).fit(loss, batches)
    changed = OptimConfig(**{**cfg.__dict__, "lr": 0.01, "steps": 8})
    with pytest.raises(ConfigMismatch, match=r"lr 0\.05 -> 0\.01.*--optim.resume-override lr"):
        Trainer(model, changed, tmp_path, stage="toy", config=changed)
    allowed = OptimConfig(**{**changed.__dict__, "resume_override": ("lr",)})
    Trainer(model, allowed, tmp_path, stage="toy", config=allowed).fit(loss, batches)
    meta = json.loads((tmp_path / "checkpoint" / "meta.json").read_text())
    assert meta["step"] == 8 and meta["resume_changes"][0]["changed"]["lr"] == [0.05, 0.01]


def test_torn_metrics_line_and_stale_tmp_files(tmp_path):
    model, cfg, batches, loss = _toy(tmp_path)
    Trainer(model, cfg, tmp_path, stage="toy", config=cfg).fit(loss, batches)
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 7, "lo')  # killed mid-write
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)  # a process that has exited
    stale = [tmp_path / f".checkpoint.tmp-{pid}", tmp_path / f".config.json.tmp-{pid}"]
    stale[0].mkdir()
    stale[1].write_text("{")
    longer = OptimConfig(**{**cfg.__dict__, "steps": 8})
    with pytest.warns(UserWarning, match=r"metrics.jsonl: dropped a torn last line"):
        Trainer(model, longer, tmp_path, stage="toy", config=longer).fit(loss, batches)
    assert [r["step"] for r in read_metrics(tmp_path)] == [2, 4, 6, 8]
    assert not any(p.exists() for p in stale)


def test_damaged_trainer_state_missing_meta_and_full_disk(tmp_path, monkeypatch):
    import errno

    import coworld_rl.checkpoint as C

    model, cfg, batches, loss = _toy(tmp_path)
    Trainer(model, cfg, tmp_path / "a", stage="toy", config=cfg).fit(loss, batches)
    pt = tmp_path / "a" / "checkpoint" / "trainer.pt"
    pt.write_bytes(pt.read_bytes()[:200])
    longer = OptimConfig(**{**cfg.__dict__, "steps": 8})
    with pytest.raises(CheckpointError, match=r"trainer.pt: contents do not match the sha256 in meta.json"):
        Trainer(model, longer, tmp_path / "a", stage="toy", config=longer)  # a truncated file, caught by its checksum
    (tmp_path / "b").mkdir()
    save_checkpoint(tmp_path / "b", state_dict={"x": torch.zeros(1)}, config={}, stage="s", step=1)
    (tmp_path / "b" / "meta.json").unlink()
    with pytest.raises(CheckpointError, match=r"b/meta.json: missing"):
        find_checkpoint(tmp_path / "b")

    def full_disk(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    good = load_checkpoint(tmp_path / "a" / "checkpoint").state_dict
    monkeypatch.setattr(C, "save_file", full_disk)
    with pytest.raises(OSError, match=r"cannot write checkpoint file .*model.safetensors: No space left") as e:
        save_checkpoint(
            tmp_path / "a" / "checkpoint", state_dict={"weight": torch.ones(1, 3)}, config={}, stage="toy", step=9
        )
    from coworld_rl.cli import one_line

    assert "model.safetensors" in one_line(e.value) and "\n" not in one_line(e.value)
    kept = load_checkpoint(tmp_path / "a" / "checkpoint").state_dict  # the last good checkpoint is untouched
    assert all(torch.equal(good[k], kept[k]) for k in good) and not list((tmp_path / "a").glob(".checkpoint.tmp-*"))


def test_nan_loss_is_skipped_then_stops_keeping_the_last_checkpoint(tmp_path):
    model, cfg, batches, loss = _toy(tmp_path, steps=20, max_nonfinite=3)
    calls = {"n": 0}

    def poisoned(batch):
        calls["n"] += 1
        out = loss(batch)
        if calls["n"] == 3 or calls["n"] >= 8:  # one NaN, then NaN for good
            out["loss_mse"] = out["loss_mse"] * float("nan")
        return out

    tr = Trainer(model, cfg, tmp_path, stage="toy", config=cfg)
    with (
        pytest.warns(UserWarning, match="non-finite"),
        pytest.raises(TrainingDiverged, match=r"3 non-finite .* at step 7 .*\(step 6\)"),
    ):
        tr.fit(poisoned, batches)
    rows = read_metrics(tmp_path)
    assert sum(r.get("skipped_nonfinite", 0) for r in rows) == 4
    meta = json.loads((tmp_path / "checkpoint" / "meta.json").read_text())
    assert meta["step"] == 6 and all(
        torch.isfinite(v).all() for v in load_checkpoint(tmp_path / "checkpoint").state_dict.values()
    )


def test_moved_and_copied_runs_keep_their_own_parents(tmp_path):
    import shutil

    a = tmp_path / "runA"
    save_checkpoint(a / "stage2" / "checkpoint", state_dict={"w": torch.zeros(2)}, config={}, stage="stage2", step=1)
    save_checkpoint(
        a / "stage3" / "checkpoint",
        state_dict={"w": torch.ones(2)},
        config={},
        stage="stage3",
        step=1,
        parent=a / "stage2" / "checkpoint",
    )
    assert json.loads((a / "stage3" / "checkpoint" / "meta.json").read_text())["parent"] == "../stage2/checkpoint"
    b = tmp_path / "runB"
    a.rename(b)  # moved
    assert load_checkpoint(b / "stage3" / "checkpoint").meta["parent"] == str((b / "stage2" / "checkpoint").resolve())
    c = tmp_path / "runC"
    shutil.copytree(b, c)  # copied: points at its own copy, not the original
    assert load_checkpoint(c / "stage3" / "checkpoint").meta["parent"] == str((c / "stage2" / "checkpoint").resolve())
    save_checkpoint(
        c / "stage2" / "checkpoint", state_dict={"w": torch.full((2,), 5.0)}, config={}, stage="stage2", step=2
    )
    with pytest.raises(
        CheckpointError, match=r"runC/stage3/checkpoint/meta.json: parent .*runC/stage2/checkpoint has different"
    ):
        load_checkpoint(c / "stage3" / "checkpoint")
    meta = json.loads((b / "stage3" / "checkpoint" / "meta.json").read_text())  # an old meta: absolute, no checksum
    meta.pop("parents")
    meta["parent"] = "/old/place/stage2/checkpoint"
    (b / "stage3" / "checkpoint" / "meta.json").write_text(json.dumps(meta))
    assert load_checkpoint(b / "stage3" / "checkpoint").meta["parent"] == "/old/place/stage2/checkpoint"


# ============================================================================ data: nothing lost
def _collect_cfg(out: Path, **kw):
    from coworld_rl.envs.collect import CollectConfig
    from coworld_rl.envs.cutting import CutConfig
    from coworld_rl.envs.render import RenderConfig

    base = dict(
        out=out,
        workers=0,
        scenes=8,
        val_scenes=1,
        test_scenes=1,
        episodes_per_shard=1,
        filter=False,
        progress=False,
        mix={"highway/braking_leader": 1.0},
        cut=CutConfig(render=RenderConfig(image_size=16)),
    )
    return CollectConfig(**{**base, **kw})


def test_collect_rebuilds_deleted_and_damaged_shards(tmp_path):
    from coworld_rl.data import load_scenes, read_manifest
    from coworld_rl.envs.collect import collect

    cfg = _collect_cfg(tmp_path / "d", scenes=30)
    m1 = collect(cfg)
    train = sorted((s for s in m1["shards"] if s["split"] == "train"), key=lambda s: s["num_scenes"])
    # the shards left still hold more than the target: the old collect then made nothing and dropped them
    assert m1["complete"] and sum(s["num_scenes"] for s in train[1:]) >= cfg.scenes
    ids = [s.scene_id for s in load_scenes(cfg.out, "train")]
    deleted, damaged = (cfg.out / train[i]["file"] for i in (0, 1))
    deleted.unlink()
    damaged.write_bytes(damaged.read_bytes()[:100])
    m2 = collect(cfg)
    assert m2["complete"] and m2["_run"]["shards_made"] == 2
    assert [s["file"] for s in read_manifest(cfg.out)["shards"]] == [s["file"] for s in m1["shards"]]
    assert [s.scene_id for s in load_scenes(cfg.out, "train")] == ids  # rebuilt from the same seeds


def test_smaller_data_set_than_manifest_is_an_error(tmp_path):
    from coworld_rl.data import load_scenes, read_manifest, write_manifest
    from coworld_rl.envs.collect import collect
    from coworld_rl.types import SceneValidationError

    cfg = _collect_cfg(tmp_path / "d", scenes=2)
    collect(cfg)
    m = read_manifest(cfg.out)
    dropped = dict(m, shards=[s for s in m["shards"] if s["split"] != "train" or s["index"] != 0])
    write_manifest(cfg.out, dropped)  # what the old collect did to a damaged shard
    with pytest.raises(SceneValidationError, match="counts"):
        load_scenes(cfg.out, "train")


def test_positions_of_1e9_in_a_shard_name_the_file_and_field(tmp_path):
    from coworld_rl.data import read_shard, write_shard
    from coworld_rl.testing import synthetic_scenes
    from coworld_rl.types import SceneValidationError

    path = tmp_path / "train-00000.npz"
    write_shard(path, synthetic_scenes(2))
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["agents"][1, 5, 0, 0] = 1e9
    np.savez(path, **arrays)
    with pytest.raises(SceneValidationError, match=r"train-00000.npz: scene 1: .*field 'agents' holds 1e\+09"):
        read_shard(path)


def _fake_command(monkeypatch, exc: BaseException):
    import types

    from coworld_rl import cli

    mod = types.ModuleType("fake_cmd")

    def main(argv):
        raise exc

    mod.main = main
    monkeypatch.setitem(sys.modules, "fake_cmd", mod)
    monkeypatch.setitem(cli.COMMANDS, "boom", ("fake_cmd:main", "raises"))
    return cli


def test_cli_errors_are_one_line_unless_debug(monkeypatch, capsys):
    import errno

    cases = [
        CheckpointError("/r/stage3/checkpoint/trainer.pt: unreadable trainer state (truncated or corrupted)"),
        OSError(errno.ENOSPC, "No space left on device", "/r/stage3/checkpoint/model.safetensors"),
        ValueError("RLConfig.lr must be > 0, got -1.0"),
    ]
    for exc in cases:
        cli = _fake_command(monkeypatch, exc)
        assert cli.main(["boom"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err and err.startswith("coworld-rl boom: ")
        assert ("trainer.pt" in err) or ("model.safetensors: No space left" in err) or ("RLConfig.lr" in err)
    with pytest.raises(ValueError, match="RLConfig.lr"):  # --debug: the traceback
        cli.main(["boom", "--debug"])
    cli = _fake_command(monkeypatch, KeyError("a bug"))
    with pytest.raises(KeyError):  # not an input error: the traceback stays
        cli.main(["boom"])


def test_readme_bool_flags_and_rl_lr_validation():
    from coworld_rl.config import cli
    from coworld_rl.envs.collect import PRESETS as COLLECT
    from coworld_rl.rl.train import PRESETS as RL
    from coworld_rl.rl.train import RLConfig

    assert cli(RL, ["--reward.use-dac", "False"]).reward.use_dac is False  # the README's own flag
    assert cli(RL, ["--reward.use-dac=true"]).reward.use_dac is True
    assert cli(COLLECT, ["--no-filter"]).filter is False and cli(COLLECT, ["--filter", "False"]).filter is False
    with pytest.raises(ValueError, match="RLConfig.lr must be > 0, got -1"):
        RLConfig(lr=-1.0)


def _children(pid: int) -> set[int]:
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.add(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_killing_collect_kills_its_pool_workers(tmp_path):
    """SIGKILL of the main collect process once its workers run: they die with it (PR_SET_PDEATHSIG),
    so none goes on writing shards that no manifest lists."""
    import signal
    import time

    out = tmp_path / "d"
    code = (
        f"import sys; sys.path.insert(0, {str(TESTS)!r})\n"
        "if __name__ == '__main__':\n"
        "    from test_faults import _collect_cfg\n"
        "    from coworld_rl.envs.collect import collect\n"
        f"    collect(_collect_cfg(__import__('pathlib').Path({str(out)!r}), workers=2, scenes=10_000))\n"
    )
    script = tmp_path / "run_collect.py"
    script.write_text(code)
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and not list(out.glob("*.npz")):  # workers are up and armed
            assert p.poll() is None, "collect ended early"
            time.sleep(0.2)
        workers = _children(p.pid)
        assert len(workers) >= 2
        p.send_signal(signal.SIGKILL)
        p.wait()
        time.sleep(2.0)

        def alive():
            return [w for w in workers if _running(w)]

        assert not alive(), f"pool workers {alive()} outlived the killed collect"
        # Counted once the workers are dead: a worker may finish a shard in the instant between the
        # kill and its own death signal, which is no orphan at work.
        shards = set(out.glob("*.npz"))
        time.sleep(6.0)  # a busy orphan (one _children missed) would finish its 1-episode shard by now
        assert set(out.glob("*.npz")) == shards, "a worker wrote a shard after collect was killed"
    finally:
        if p.poll() is None:
            p.kill()


# ============================================================================ issue 31
def test_float_flags_refuse_nan_and_inf_at_parse_naming_the_flag():
    from coworld_rl.config import apply_overrides, cli
    from coworld_rl.rl import closed_loop, train

    with pytest.raises(SystemExit, match=r"--reward\.w-ep nan.*finite"):
        cli(train.PRESETS, ["--reward.metric", "shaped", "--reward.w-ep", "nan"], prog="coworld-rl rl")
    with pytest.raises(SystemExit, match=r"--sde\.noise-level inf"):
        cli(closed_loop.PRESETS, ["--sde.noise-level", "inf"], prog="coworld-rl rl --mode closed-loop")
    with pytest.raises(SystemExit, match=r"--sde\.noise-level nan"):
        cli(train.PRESETS, ["--sde.noise-level", "nan"])
    with pytest.raises(ValueError, match=r"sweep --vary: sde\.noise_level must be a finite number, got 'nan'"):
        apply_overrides(train.tiny(), "sde.noise_level=nan", where="sweep --vary")
    assert cli(train.PRESETS, ["--sde.noise-level", "0.5"]).sde.noise_level == 0.5


def test_unusable_device_is_one_line_at_parse():
    from coworld_rl.eval import evaluate

    if torch.cuda.is_available():
        pytest.skip("a CUDA torch: cuda:7 may exist")
    with pytest.raises(SystemExit, match=r"--device 'cuda:7': this torch has no CUDA") as e:
        evaluate.main(["--device", "cuda:7"])
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="no CUDA"):
        evaluate.run(evaluate.EvalConfig(device="cuda:7"))


def _flip_last_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01  # in the tensor data (the header comes first), so the file still parses
    path.write_bytes(bytes(data))


def test_dagger_replay_with_flipped_bits_is_refused(tmp_path):
    from tensordict import TensorDict

    from coworld_rl.rl.dagger import LABEL_KEY, REPLAY_DIR, load_replay, save_replay_part

    td = TensorDict(
        {"features": TensorDict({"ego": torch.randn(4, 6)}, batch_size=[4]), LABEL_KEY: torch.randn(4, 8, 3)},
        batch_size=[4],
    )
    save_replay_part(tmp_path, 1, td)
    assert torch.equal(load_replay(tmp_path, 1)[LABEL_KEY], td[LABEL_KEY])
    _flip_last_byte(tmp_path / REPLAY_DIR / "00001.safetensors")
    with pytest.raises(CheckpointError, match=r"00001\.safetensors: contents do not match their sha256"):
        load_replay(tmp_path, 1)
    td[LABEL_KEY][0, 0, 0] = float("nan")
    with pytest.raises(CheckpointError, match="NaN/inf"):
        save_replay_part(tmp_path, 2, td)
    assert not (tmp_path / REPLAY_DIR / "00002.safetensors").exists()


def test_damaged_checkpoint_files_and_non_finite_weights(tmp_path):
    ck = tmp_path / "run" / "checkpoint"
    good = {"w": torch.arange(6.0)}
    save_checkpoint(ck, state_dict=good, config={"a": 1}, stage="toy", step=1, trainer_state={"step": torch.tensor(1)})
    files = json.loads((ck / "meta.json").read_text())["files"]
    assert set(files) == {"config.json", "model.safetensors", "trainer.pt"}
    with pytest.raises(CheckpointError, match=r"refusing to write non-finite weights .*'w'.*last good checkpoint"):
        save_checkpoint(ck, state_dict={"w": torch.full((6,), float("nan"))}, config={}, stage="toy", step=2)
    assert torch.equal(load_checkpoint(ck).state_dict["w"], good["w"])  # the last good one, untouched
    _flip_last_byte(ck / "model.safetensors")
    with pytest.raises(CheckpointError, match=r"model\.safetensors: contents do not match the sha256"):
        load_checkpoint(ck)
    save_checkpoint(ck, state_dict=good, config={}, stage="toy", step=1, trainer_state={"step": torch.tensor(1)})
    _flip_last_byte(ck / "trainer.pt")
    with pytest.raises(CheckpointError, match=r"trainer\.pt: contents do not match"):
        load_checkpoint(ck).trainer_state()


class _NaNLoss(torch.nn.Module):
    """Stands in for the GRPO / PPO / DAgger loss modules: every loss entry is NaN."""

    def __init__(self):
        super().__init__()
        self.actor = torch.nn.Linear(2, 2)
        self.critic = torch.nn.Linear(2, 1)
        self.calls = 0

    @property
    def policy(self):  # the attribute paths the update functions read
        return self

    chain_loss = policy

    def forward(self, td):
        self.calls += 1
        nan = (self.actor.weight.sum() + self.critic.weight.sum()) * float("nan")
        return {"loss_x": nan, "approx_kl": torch.zeros(())}

    value_terms = forward

    def dagger_terms(self, td):
        return {"loss_dagger": self.actor.weight.sum() * float("nan")}


def test_every_rl_update_path_skips_nan_steps_and_keeps_the_weights():
    from types import SimpleNamespace

    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from coworld_rl.rl import closed_loop, dagger, train

    loss = _NaNLoss()
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    optim = torch.optim.AdamW(loss.parameters(), lr=0.1)
    td = TensorDict({"x": torch.zeros(8, 2)}, batch_size=[8])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=4)
    rb.extend(td)
    logs = train.update(loss, optim, rb, 8, 4, SimpleNamespace(inner_epochs=1, grad_clip=1.0))
    assert logs["train/skipped_nonfinite"] == 2 and logs["train/minibatches"] == 0
    cfg = SimpleNamespace(ppo=SimpleNamespace(epochs=1, minibatch=4, grad_clip=1.0, target_kl=0.0))
    logs = closed_loop.update(loss, optim, td, cfg, torch.Generator().manual_seed(0), critic_only=False)
    assert logs["train/skipped_nonfinite"] == 2
    logs = dagger.replay_update(loss, optim, TensorDict({}, batch_size=[8]), 3, 4, 1.0, torch.Generator())
    assert logs["replay/skipped_nonfinite"] == 3
    assert all(torch.equal(v, before[k]) for k, v in loss.state_dict().items())


_LOCKER = """
import sys
from coworld_rl.runlog import MetricsLogger
try:
    MetricsLogger(sys.argv[1], tensorboard=False)
except Exception as e:
    print(type(e).__name__, e)
    sys.exit(3)
"""


def test_a_second_job_into_one_run_folder_is_refused_and_loses_nothing(tmp_path):
    model, cfg, batches, loss = _toy(tmp_path, steps=4)
    tr = Trainer(model, cfg, tmp_path, stage="toy", config=cfg)
    tr.logger.log(1, loss=1.0)
    tr.logger.log(2, loss=0.5)
    p = subprocess.run([sys.executable, "-c", _LOCKER, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 3 and f"{tmp_path}: run folder is in use by another process (pid {os.getpid()})" in p.stdout
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2]  # the first job's rows survive
    tr.fit(loss, batches)  # the lock is released when the job ends
    p = subprocess.run([sys.executable, "-c", _LOCKER, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr


def test_a_copied_run_loads_parents_only_through_their_sha256(tmp_path):
    import shutil

    from coworld_rl.models.hmef.planner import frozen_parents

    a = tmp_path / "runA"
    for stage in ("stage2", "teachers"):
        save_checkpoint(a / stage / "checkpoint", state_dict={"w": torch.zeros(2)}, config={}, stage=stage, step=1)
    save_checkpoint(
        a / "stage3" / "checkpoint",
        state_dict={"w": torch.ones(2)},
        config={"stage3": {"stage2": str(a / "stage2"), "teachers": str(a / "teachers")}},
        stage="stage3",
        step=1,
        parent=[a / "stage2" / "checkpoint", a / "teachers" / "checkpoint"],
    )
    c = tmp_path / "runC"
    shutil.copytree(a, c)
    shutil.rmtree(c / "stage2")
    found = frozen_parents(load_checkpoint(c / "stage3" / "checkpoint"))
    assert found["teachers"] == (c / "teachers" / "checkpoint").resolve()
    assert found["stage2"] == (a / "stage2").resolve()  # the recorded path holds the recorded weights
    save_checkpoint(a / "stage2" / "checkpoint", state_dict={"w": torch.ones(2)}, config={}, stage="stage2", step=2)
    with pytest.raises(CheckpointError, match=r"field 'stage3.stage2': no path holds the parent weights"):
        frozen_parents(load_checkpoint(c / "stage3" / "checkpoint"))


@pytest.mark.parametrize("kind", ["empty", "zero-bytes", "truncated", "text", "object"])
def test_score_refuses_bad_npz_in_one_line(tmp_path, kind):
    from coworld_rl.eval.score import read_trajectories

    path = tmp_path / "t.npz"
    if kind == "empty":
        np.savez(path, scene_ids=np.array([], dtype=str), trajectories=np.zeros((0, 8, 3)))
    elif kind == "zero-bytes":
        path.write_bytes(b"")
    elif kind == "truncated":
        np.savez(path, scene_ids=np.array(["a", "b"]), trajectories=np.zeros((2, 8, 3)))
        path.write_bytes(path.read_bytes()[:300])
    elif kind == "text":
        path.write_text("scene_ids,trajectories\na,0\n")
    else:
        np.savez(path, scene_ids=np.array(["a"], dtype=object), trajectories=np.zeros((1, 8, 3)))
    with pytest.raises(SystemExit) as e:
        read_trajectories(path)
    msg = str(e.value)
    assert msg.startswith(f"score: {path}") and "\n" not in msg and "allow_pickle" not in msg, msg


def test_json_files_never_hold_bare_nan(tmp_path):
    from coworld_rl.data import atomic_write_json

    atomic_write_json(tmp_path / "s.json", {"pdms": float("nan"), "ci": [float("inf"), 0.5]})
    text = (tmp_path / "s.json").read_text()
    got = json.loads(text, parse_constant=lambda c: pytest.fail(f"bare {c} in JSON"))
    assert got == {"pdms": None, "ci": [None, 0.5]}


def test_reference_progress_must_be_finite_and_non_negative():
    from coworld_rl.rewards import ScoringContext, metric_cache, score
    from coworld_rl.testing import synthetic_scenes

    ctx = ScoringContext.from_scenes(metric_cache([s.replace(split="test") for s in synthetic_scenes(2, seed=5)]))
    plans = torch.zeros(2, 1, 8, 3)
    for bad in ([-1.0, 10.0], [float("nan"), 1.0], [float("inf"), 1.0]):
        with pytest.raises(ValueError, match="reference_progress must be finite metres >= 0"):
            score(ctx, plans, reference_progress=bad)
    assert torch.isfinite(score(ctx, plans, reference_progress=[0.0, 12.0])["pdms"]).all()


def test_a_stopped_plan_scores_the_same_in_every_dtype_fast_or_not():
    from coworld_rl.rewards import ScoringContext, metric_cache, score
    from coworld_rl.testing import synthetic_scenes

    ctx = ScoringContext.from_scenes(metric_cache([s.replace(split="test") for s in synthetic_scenes(3, seed=5)]))
    ref = score(ctx, torch.zeros(3, 1, 8, 3, dtype=torch.float64))
    keys = ("nc", "dac", "ddc", "ttc", "comfort", "lk", "pdms")
    for traj_dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.int32):
        for sim_dtype in (torch.float32, torch.float64, None):
            for fast in (False, True):
                got = score(ctx, torch.zeros(3, 1, 8, 3, dtype=traj_dtype), sim_dtype=sim_dtype, fast=fast)
                where = (traj_dtype, sim_dtype, fast)
                assert torch.isfinite(got["pdms"]).all(), where
                for k in keys:
                    assert torch.allclose(got[k], ref[k], atol=1e-4), (where, k)
    with pytest.raises(ValueError, match="sim_dtype must be torch.float32 or torch.float64"):
        score(ctx, torch.zeros(3, 1, 8, 3), sim_dtype=torch.float16)


def test_fault_table_names_existing_tests():
    """Order-independent: every row of docs/faults.md names a test that exists, and every test of
    this file appears in the table."""
    import ast
    import re

    table = (TESTS.parent / "docs" / "faults.md").read_text()
    named = re.findall(r"`tests/(test_\w+\.py)::(test_\w+)`", table)
    assert named, "docs/faults.md names no test"
    defined: dict[str, set[str]] = {}
    for file in {f for f, _ in named} | {"test_faults.py"}:
        tree = ast.parse((TESTS / file).read_text())
        defined[file] = {n.name for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("test_")}
    missing = [f"{f}::{t}" for f, t in named if t not in defined[f]]
    assert not missing, f"docs/faults.md names tests that do not exist: {missing}"
    unlisted = sorted(defined["test_faults.py"] - {t for f, t in named if f == "test_faults.py"})
    assert not unlisted, f"tests of test_faults.py missing from docs/faults.md: {unlisted}"


if __name__ == "__main__":
    torch.set_num_threads(1)
    run_jobs(Path(sys.argv[1]))
