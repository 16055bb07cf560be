"""Run logging: ``metrics.jsonl`` always, TensorBoard when asked for (DESIGN §7).

TensorBoard is opt-in: ``coworld-rl COMMAND --tensorboard`` (any training command) sets
``COWORLD_TENSORBOARD=1``, and every :class:`MetricsLogger` created without an explicit
``tensorboard=`` then also writes ``RUN/<stage>/tensorboard`` (needs the ``tensorboard`` extra).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

from coworld_rl.data import atomic_write_bytes
from coworld_rl.integrity import lock_run_dir


def _clean(v: Any) -> Any:
    if hasattr(v, "item"):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class MetricsLogger:
    """Append one JSON object per logged step to ``run_dir/metrics.jsonl``.

    On resume (``resume_step``) rows after the resumed step are dropped, so the file always
    describes one consistent history. The logger holds the run folder's lock
    (:func:`~coworld_rl.integrity.lock_run_dir`) until :meth:`close`: a second process logging into
    the same folder is refused before it drops a row.
    """

    def __init__(self, run_dir: Path | str, resume_step: int | None = None, tensorboard: bool | None = None):
        self.path = Path(run_dir) / "metrics.jsonl"
        self._lock = lock_run_dir(self.path.parent)  # before anything is dropped: one writer per run folder
        if resume_step is not None and self.path.exists():
            kept = [row for row in read_metrics(self.path) if row.get("step", 0) <= resume_step]
            atomic_write_bytes(self.path, "".join(json.dumps(row) + "\n" for row in kept).encode())
        elif resume_step is None and self.path.exists():
            self.path.unlink()
        self._file = open(self.path, "a")
        self._tb = None
        if tensorboard is None:
            tensorboard = tensorboard_requested()
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.path.parent / "tensorboard"))
        self._t0 = time.time()

    def log(self, step: int, **metrics: Any) -> dict[str, Any]:
        row = {
            "step": int(step),
            "time": round(time.time() - self._t0, 3),
            **{k: _clean(v) for k, v in metrics.items()},
        }
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()
        if self._tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and k != "step":
                    self._tb.add_scalar(k, v, step)
        return row

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()
        self._lock.release()

    def __enter__(self) -> MetricsLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


TENSORBOARD_ENV = "COWORLD_TENSORBOARD"


def tensorboard_requested() -> bool:
    """True when ``--tensorboard`` was given to the command line (``COWORLD_TENSORBOARD=1``)."""
    return os.environ.get(TENSORBOARD_ENV, "") not in ("", "0")


def read_metrics(path: Path | str) -> list[dict[str, Any]]:
    """Rows of a ``metrics.jsonl`` file (or of ``DIR/metrics.jsonl``).

    A torn last line (a run killed mid-write) is dropped with a warning naming the file; a bad
    line anywhere else is a ``ValueError`` naming the file and line.
    """
    import warnings

    path = Path(path)
    if path.is_dir():
        path = path / "metrics.jsonl"
    lines = path.read_text().splitlines()
    rows = []
    for i, ln in enumerate(lines):
        if not ln.strip():
            continue
        try:
            rows.append(json.loads(ln))
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:
                warnings.warn(
                    f"{path}: dropped a torn last line ({len(ln)} characters; the run was interrupted mid-write)",
                    stacklevel=2,
                )
                break
            raise ValueError(f"{path}: line {i + 1} is not valid JSON: {e}") from None
    return rows
