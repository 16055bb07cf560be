"""Checkpoints: one folder per run stage (DESIGN §3).

::

    CKPT/
      config.json          the resolved dataclass config of the run that wrote it
      model.safetensors    weights (normaliser buffers included)
      meta.json            stage, step, metrics, parents (paths relative to the run folder, with the
                           sha256 of their weights), library version
      trainer.pt           optional optimiser / RNG / data-position state for resuming;
                           read with ``torch.load(weights_only=True)`` only

Writing: the folder is built as ``.CKPT.tmp-<pid>`` (every file and the folder fsynced), then the
old folder is renamed to ``.CKPT.old-<pid>``, the new one into place, and the old one removed. A
kill between the two renames leaves no ``CKPT/`` but a complete ``.CKPT.old-<pid>``:
:func:`checkpoint_dir` (used by every loader) reads that copy, and :func:`recover_checkpoint` (run
by the trainer before it resumes) moves it back. Stale ``.tmp-<pid>`` files of dead processes are
removed by :func:`clean_stale_tmp`. Nothing is ever unpickled.

Parents: ``meta.json`` stores ``parents: [{"path": relative, "sha256": ...}]`` relative to the
run-stage folder (``CKPT/..``), so a moved or copied run tree keeps pointing at its own parents.
:func:`load_checkpoint` resolves them, refuses one whose weights' sha256 differs, and exposes the
resolved absolute path(s) as ``meta["parent"]`` (``;``-joined when several). Old metas with an
absolute ``parent`` and no checksum are read as before.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from coworld_rl import __version__
from coworld_rl.data import clean_stale_tmp, fsync_path  # noqa: F401  (re-exported: the trainer and stages use them)


class CheckpointError(RuntimeError):
    """A checkpoint folder is missing, incomplete, of the wrong stage, or does not fit the model."""


# ----------------------------------------------------------------------------------- fault points
def fault_point(name: str, tag: str = "") -> None:
    """Fault injection for the kill tests: ``COWORLD_RL_FAULT=name[@tag][:n]`` SIGKILLs this process
    the ``n``-th time (default 1st) it reaches point ``name`` (with ``tag``, e.g. the stage). A no-op
    unless the variable is set."""
    spec = os.environ.get("COWORLD_RL_FAULT")
    if not spec:
        return
    want, _, n = spec.partition(":")
    want_name, _, want_tag = want.partition("@")
    if want_name != name or (want_tag and want_tag != tag):
        return
    key = f"{name}@{tag}"
    count = _FAULT_COUNTS[key] = _FAULT_COUNTS.get(key, 0) + 1
    if count == int(n or 1):
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


_FAULT_COUNTS: dict[str, int] = {}


# ----------------------------------------------------------------------------------- file system
def _old_copies(path: Path) -> list[Path]:
    return sorted(
        (p for p in path.parent.glob(f".{path.name}.old-*") if (p / "meta.json").is_file()),
        key=lambda p: p.stat().st_mtime_ns,
        reverse=True,
    )


def checkpoint_dir(path: Path | str) -> Path:
    """``path``, or, when a kill between the two renames of :func:`save_checkpoint` left none, its
    complete ``.old`` copy (read in place)."""
    path = Path(path)
    if not path.exists():
        old = _old_copies(path)
        if old:
            return old[0]
    return path


def recover_checkpoint(path: Path | str) -> Path:
    """Finish an interrupted swap: move a lone ``.old`` copy back to ``path``; drop stale copies."""
    path = Path(path)
    old = _old_copies(path)
    if not path.exists() and old:
        warnings.warn(
            f"{path}: recovered the previous checkpoint from {old[0].name} (a save was interrupted)", stacklevel=2
        )
        os.replace(old[0], path)
        fsync_path(path.parent)
    clean_stale_tmp(path.parent)
    return path


def sha256_of(path: Path) -> str:
    """sha256 of a file (cached per path, inode, size and mtime: weights are hashed once per process).
    The inode is part of the key because a checkpoint rewritten within the clock's granularity keeps
    the path, size and mtime of the file it replaced (a rename brings a new inode)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    if key not in _SHA_CACHE:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        _SHA_CACHE[key] = h.hexdigest()
    return _SHA_CACHE[key]


_SHA_CACHE: dict[tuple, str] = {}


def to_jsonable(obj: Any) -> Any:
    """Dataclasses (nested), paths and tuples -> JSON-ready values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and obj != obj:
        return None
    return obj


def json_key(**parts: Any) -> dict:
    """``parts`` as plain JSON (:func:`to_jsonable`, keys sorted): the key that says whether a stored
    result was made with the same settings (the sweep's and ablations' trials, closed-loop results)."""
    return json.loads(json.dumps(to_jsonable(parts), sort_keys=True))


def _parent_list(parent: str | Path | Sequence[str | Path] | None) -> list[Path]:
    if parent is None or parent == "":
        return []
    if isinstance(parent, (str, Path)):
        return [Path(p) for p in str(parent).split(";") if p]
    return [Path(p) for p in parent]


def _weights_of(ckpt: Path) -> Path:
    """The weights file of a checkpoint folder, or of a run folder's ``checkpoint/``."""
    for w in (ckpt / "model.safetensors", ckpt / "checkpoint" / "model.safetensors"):
        if w.is_file():
            return w
    return ckpt / "model.safetensors"


def _parent_entry(parent: Path, stage_dir: Path) -> dict[str, Any]:
    """``{"path": relative to stage_dir, "sha256": of its weights}`` (sha None when it has none)."""
    parent = Path(parent).resolve()
    weights = _weights_of(parent)
    return {
        "path": os.path.relpath(parent, stage_dir.resolve()),
        "sha256": sha256_of(weights) if weights.is_file() else None,
    }


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(
    path: Path | str,
    *,
    state_dict: dict[str, torch.Tensor],
    config: Any,
    stage: str,
    step: int,
    metrics: dict[str, float] | None = None,
    parent: str | Path | Sequence[str | Path] | None = None,
    trainer_state: dict[str, Any] | None = None,
    extra_files: dict[str, bytes] | None = None,
    meta_extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint folder atomically and return its path.

    ``parent``: the checkpoint(s) this one was trained from (a path, a ``;``-joined string or a
    list); stored relative to ``path.parent`` with their sha256. ``extra_files`` are copied
    verbatim into the folder (e.g. a tokenizer's JSON); ``meta_extra`` adds keys to meta.json.
    An ``OSError`` (e.g. a full disk) is re-raised naming the file being written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    current = tmp
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        tensors = {k: v.detach().contiguous().cpu() for k, v in state_dict.items()}
        bad = [k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
        if bad:  # a diverged update must never replace the last good checkpoint
            kept = f"the last good checkpoint {path} is kept" if path.exists() else "no checkpoint is written"
            raise CheckpointError(
                f"{path}: refusing to write non-finite weights ({len(bad)} of {len(tensors)} tensors hold NaN/inf, "
                f"e.g. {bad[:3]}); {kept}"
            )
        current = tmp / "model.safetensors"
        save_file(tensors, str(current))
        fsync_path(current)
        parents = [_parent_entry(p, path.parent) for p in _parent_list(parent)]
        meta = {
            "stage": stage,
            "step": int(step),
            "metrics": to_jsonable(metrics or {}),
            "parent": ";".join(p["path"] for p in parents) or None,
            "parents": parents,
            "library_version": __version__,
            **to_jsonable(meta_extra or {}),
        }
        files = {
            "config.json": (json.dumps(to_jsonable(config), indent=2, sort_keys=True) + "\n").encode(),
            **(extra_files or {}),
        }
        if trainer_state is not None:
            current = tmp / "trainer.pt"
            with open(current, "wb") as f:
                torch.save(trainer_state, f)
                f.flush()
                os.fsync(f.fileno())
        # every other file of the folder is checked against these when it is read back (load_checkpoint)
        meta["files"] = {
            name: hashlib.sha256(data).hexdigest() for name, data in files.items() if isinstance(data, bytes)
        }
        for name in ("model.safetensors", "trainer.pt"):
            if (tmp / name).is_file():
                meta["files"][name] = sha256_of(tmp / name)
        files["meta.json"] = (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()
        for name, data in files.items():
            current = tmp / name
            _write_file(current, data)
        fsync_path(tmp)
        current = path
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        if old.exists():
            shutil.rmtree(old)
        if path.exists():
            os.replace(path, old)
        fault_point("checkpoint-swap", stage)  # the window the .old recovery covers
        os.replace(tmp, path)
        fsync_path(path.parent)
        if old.exists():
            shutil.rmtree(old)
    except OSError as e:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        raise OSError(e.errno, f"cannot write checkpoint file {current}: {e.strerror or e}", str(current)) from e
    return path


@dataclasses.dataclass
class Checkpoint:
    """A loaded checkpoint: weights, the run's config as a dict, and meta."""

    path: Path
    state_dict: dict[str, torch.Tensor]
    config: dict[str, Any]
    meta: dict[str, Any]

    @property
    def stage(self) -> str:
        return self.meta["stage"]

    def trainer_state(self) -> dict[str, Any] | None:
        f = self.path / "trainer.pt"
        if not f.is_file():
            return None
        verify_files(self.path, self.meta, ("trainer.pt",))
        try:
            return torch.load(f, weights_only=True, map_location="cpu")
        except Exception as e:  # torch raises RuntimeError / EOFError / UnpicklingError on a damaged file
            raise CheckpointError(f"{f}: unreadable trainer state (truncated or corrupted): {type(e).__name__}") from e


def verify_files(path: Path, meta: dict[str, Any], names: Sequence[str]) -> None:
    """Check the files ``names`` of the checkpoint folder ``path`` against the sha256 that
    ``meta.json`` recorded for them (``files``; checkpoints written before it carry none)."""
    recorded = meta.get("files") or {}
    for name in names:
        want = recorded.get(name)
        if want and (path / name).is_file() and sha256_of(path / name) != want:
            raise CheckpointError(
                f"{path / name}: contents do not match the sha256 in meta.json (damaged or edited file)"
            )


def resolve_parents(path: Path, meta: dict[str, Any], verify: bool = True) -> list[Path]:
    """The parent checkpoint paths of a checkpoint at ``path`` (absolute). New metas store them
    relative to ``path.parent`` with a sha256, checked here when ``verify``; old metas store
    absolute paths and are returned as they are."""
    entries = meta.get("parents")
    if entries is None:  # an old meta: absolute path(s), no checksum
        return _parent_list(meta.get("parent"))
    out = []
    for e in entries:
        p = (path.parent / e["path"]).resolve()
        weights = _weights_of(p)
        if verify and e.get("sha256") and weights.is_file() and sha256_of(weights) != e["sha256"]:
            raise CheckpointError(
                f"{path / 'meta.json'}: parent {p} has different weights than when this checkpoint was "
                "written (sha256 mismatch); it was retrained or replaced"
            )
        out.append(p)
    return out


def load_checkpoint(
    path: Path | str, stage: str | tuple[str, ...] | None = None, verify_parents: bool = True
) -> Checkpoint:
    """Load a checkpoint folder; ``stage`` checks that it was written by the expected stage.

    Raises :class:`CheckpointError` with the folder and the missing or bad file named. The
    returned ``meta["parent"]`` holds the resolved absolute parent path(s) (see the module doc).
    """
    path = checkpoint_dir(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: checkpoint folder does not exist")
    for name in ("config.json", "model.safetensors", "meta.json"):
        if not (path / name).is_file():
            raise CheckpointError(f"{path}: checkpoint is incomplete, {name} is missing")
    try:
        config = json.loads((path / "config.json").read_text())
        meta = json.loads((path / "meta.json").read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: config.json or meta.json is not valid JSON: {e}") from e
    verify_files(path, meta, ("config.json", "model.safetensors"))
    try:
        state = load_file(str(path / "model.safetensors"))
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"{path / 'model.safetensors'}: unreadable weights: {e}") from e
    if stage is not None:
        wanted = (stage,) if isinstance(stage, str) else stage
        if meta.get("stage") not in wanted:
            raise CheckpointError(f"{path}: meta.json says stage {meta.get('stage')!r}, expected one of {wanted}")
    parents = resolve_parents(path, meta, verify=verify_parents)
    meta["parent"] = ";".join(str(p) for p in parents) or None
    return Checkpoint(path, state, config, meta)


def find_checkpoint(path: Path | str) -> Path:
    """Accept a checkpoint folder or a run-stage folder holding ``checkpoint/``."""
    path = Path(path)
    for cand in (path, path / "checkpoint"):
        c = checkpoint_dir(cand)
        if (c / "meta.json").is_file():
            return c
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint or run folder")
    for cand in (path, path / "checkpoint"):
        if (cand / "model.safetensors").is_file():
            raise CheckpointError(f"{cand / 'meta.json'}: missing (incomplete checkpoint)")
    raise CheckpointError(
        f"{path}: neither a checkpoint folder (meta.json, model.safetensors) nor a run folder with checkpoint/ inside"
    )


def recorded_parent_shas(meta: dict[str, Any]) -> set[str]:
    """The weights' sha256 of every parent ``meta.json`` recorded (empty for old metas)."""
    return {e["sha256"] for e in meta.get("parents") or [] if e.get("sha256")}


def locate_recorded(
    recorded: str | Path | None,
    field: str,
    where: Path,
    run_root: Path,
    prefer: Sequence[Path] = (),
    sha256s: set[str] | None = None,
) -> Path:
    """A path a checkpoint recorded (a config or meta ``field`` of the file ``where``), found again
    after its run folder was moved or copied: the first that exists of ``prefer`` (e.g. the
    sha-checked relative parents of ``meta.json``), the recorded path itself, then its last one,
    two and three parts below ``run_root`` (``runs/NAME/stage2`` for a Stage 3 checkpoint in
    ``runs/NAME/stage3/checkpoint``). With ``sha256s`` (the parents' checksums that ``meta.json``
    recorded, :func:`recorded_parent_shas`) a path counts only when its weights match one of them:
    a run never loads another run's retrained parent through a recorded absolute path. Raises one
    :class:`CheckpointError` line naming the field and every path tried."""
    tried = [Path(p) for p in prefer]
    if recorded:
        rec = Path(recorded)
        tried.append(rec)
        tails = (rec.parts[-k:] for k in range(1, min(3, len(rec.parts)) + 1))
        tried += [run_root.joinpath(*t) for t in tails if t[0] != rec.anchor]  # never the root "/" itself
    differ = []
    for p in tried:
        if not p.exists():
            continue
        weights = _weights_of(p)
        if sha256s and not (weights.is_file() and sha256_of(weights) in sha256s):
            differ.append(str(p))
            continue
        return p.resolve()
    listed = ", ".join(dict.fromkeys(str(p) for p in tried)) or "nothing"
    if differ:
        raise CheckpointError(
            f"{where}: field {field!r}: no path holds the parent weights recorded in meta.json (sha256); "
            f"these hold other weights: {', '.join(dict.fromkeys(differ))}; tried {listed}"
        )
    raise CheckpointError(
        f"{where}: field {field!r} is {str(recorded) if recorded else recorded!r}; none of these exists: {listed}"
    )
