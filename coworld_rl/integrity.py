"""Integrity helpers: what keeps a run from losing or corrupting its work (the planner side is
:mod:`coworld_rl.sealed`).

* **Run-folder lock.** :func:`lock_run_dir` takes an exclusive ``flock`` on ``RUN/.lock``: a second
  process writing into the same run folder stops at once with one line naming the folder and the
  holder's pid; the lock goes with the process (``flock`` is released when its file closes).
* **Checksummed tensor files.** :func:`write_checked_tensors` / :func:`read_checked_tensors` store a
  sha256 of the tensors' bytes in the safetensors metadata and refuse a file whose contents differ.
* **Finite float knobs.** :func:`nonfinite_fields` walks a (nested) dataclass config and names every
  float field holding NaN or inf; the CLI and ``apply_overrides`` refuse them at parse time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import weakref
from pathlib import Path
from typing import Any

from coworld_rl.data import read_tensor_cache, write_tensor_cache


# ----------------------------------------------------------------------------------- run lock
class RunLockedError(ValueError):
    """Another process holds the run folder's lock."""


LOCK_FILE = ".lock"
_HELD: dict[str, list] = {}  # resolved folder -> [fd, count]: re-entrant within one process


class RunLock:
    """An exclusive lock on a run folder (see :func:`lock_run_dir`); :meth:`release` or garbage
    collection gives it back (the process's exit always does)."""

    def __init__(self, key: str):
        self.key, self._released = key, False
        self._finalizer = weakref.finalize(self, _release, key)

    def release(self) -> None:
        if not self._released:
            self._released = True
            self._finalizer()

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _release(key: str) -> None:
    held = _HELD.get(key)
    if held is None:
        return
    held[1] -= 1
    if held[1] <= 0:
        _HELD.pop(key, None)
        os.close(held[0])  # closing the file drops the flock


def lock_run_dir(path: Path | str) -> RunLock:
    """Lock the run folder ``path`` (created) for this process; raises :class:`RunLockedError`
    naming the folder and the holder's pid when another process holds it. Re-entrant in one process."""
    import fcntl

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    key = str(path.resolve())
    if key in _HELD:
        _HELD[key][1] += 1
        return RunLock(key)
    fd = os.open(path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
        finally:
            os.close(fd)
        raise RunLockedError(
            f"{path}: run folder is in use by another process (pid {holder}); wait for it to end or use another --out"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD[key] = [fd, 1]
    return RunLock(key)


# ----------------------------------------------------------------------------------- checksummed tensors
DIGEST_KEY = "content_sha256"


def tensor_digest(tensors: dict[str, Any]) -> str:
    """sha256 over the names, dtypes, shapes and bytes of ``tensors`` (sorted by name)."""
    import torch

    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class TrainingDiverged(FloatingPointError):
    """Too many non-finite losses or gradients in a row, or weights gone NaN; the last good checkpoint is kept."""


class IntegrityError(ValueError):
    """A file's contents do not match the checksum stored with it."""


def write_checked_tensors(path: Path | str, tensors: dict[str, Any], meta: dict[str, str]) -> None:
    """Write ``tensors`` (safetensors, atomic) with ``meta`` and their :func:`tensor_digest`."""
    write_tensor_cache(path, tensors, {**meta, DIGEST_KEY: tensor_digest(tensors)})


def read_checked_tensors(path: Path | str, meta: dict[str, str]) -> dict[str, Any]:
    """The tensors of a :func:`write_checked_tensors` file whose metadata matches ``meta``; raises
    :class:`IntegrityError` naming the file when it is missing, unreadable, stale or damaged."""
    hit = read_tensor_cache(path, meta)
    if hit is None:
        raise IntegrityError(f"{path}: missing, unreadable or written for other settings")
    tensors, stored = hit
    want = stored.get(DIGEST_KEY)
    if want is None:
        raise IntegrityError(f"{path}: carries no checksum ({DIGEST_KEY!r} metadata); written by an older version")
    if tensor_digest(tensors) != want:
        raise IntegrityError(f"{path}: contents do not match their sha256 (damaged file)")
    return tensors


def nonfinite_tensors(tensors: dict[str, Any]) -> list[str]:
    """Names of the floating tensors of ``tensors`` that hold NaN or inf."""
    import torch

    return [k for k, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]


# ----------------------------------------------------------------------------------- NaN guards
def nonfinite_step(loss: Any, grad_norm: Any, optim: Any) -> bool:
    """The NaN guard of every RL update path: True (and the gradients dropped, no optimiser step)
    when the loss or the gradient norm is NaN / inf."""
    import torch

    if bool(torch.isfinite(loss.detach()).all()) and bool(torch.isfinite(torch.as_tensor(grad_norm)).all()):
        return False
    optim.zero_grad(set_to_none=True)
    return True


def check_finite_params(module: Any, where: str) -> None:
    """Raise :class:`TrainingDiverged` naming ``where`` when a parameter of
    ``module`` went NaN / inf (the run stops before such weights reach a checkpoint; the last good
    one stays)."""
    import torch

    bad = [n for n, p in module.named_parameters() if not bool(torch.isfinite(p).all())]
    if bad:
        raise TrainingDiverged(f"{where}: {len(bad)} parameters hold NaN/inf (e.g. {bad[:3]}); stopped")


# ----------------------------------------------------------------------------------- devices
def check_device(device: str, flag: str = "--device") -> str:
    """``device`` if this torch can use it, else a one-line ``ValueError`` naming ``flag`` (e.g.
    ``cuda:7`` on a CPU-only torch, or on a machine with fewer GPUs)."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"{flag} {device!r} is not a torch device: {e}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{flag} {device!r}: this torch has no CUDA (CPU-only build, or no GPU visible); use cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{flag} {device!r}: only {torch.cuda.device_count()} CUDA device(s) are visible")
    elif dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ValueError(f"{flag} {device!r}: MPS is not available here; use cpu")
    return device


# ----------------------------------------------------------------------------------- float knobs
def nonfinite_fields(cfg: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """``(dotted.field, value)`` of every float (or float inside a tuple / list) of the dataclass
    ``cfg`` and its nested dataclasses that is NaN or inf."""
    out: list[tuple[str, Any]] = []
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        return out
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name, None)
        name = prefix + f.name
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            out += nonfinite_fields(v, name + ".")
        elif isinstance(v, float) and not math.isfinite(v):
            out.append((name, v))
        elif isinstance(v, (tuple, list)) and any(isinstance(x, float) and not math.isfinite(x) for x in v):
            out.append((name, v))
    return out


def flag_name(field: str) -> str:
    """The command-line flag of a dotted config field (``sde.noise_level`` -> ``--sde.noise-level``)."""
    return "--" + field.replace("_", "-")


__all__ = [
    "IntegrityError",
    "RunLock",
    "RunLockedError",
    "nonfinite_tensors",
    "flag_name",
    "lock_run_dir",
    "nonfinite_fields",
    "nonfinite_tensors",
    "read_checked_tensors",
    "tensor_digest",
    "write_checked_tensors",
]
