"""Scene shards on disk, the manifest, and batching scenes into torch tensors.

On-disk format (one data directory)::

    DATA/
      manifest.json            format version, per-shard counts, scenario mix, events, sha256
      train-00000.npz          one shard: up to ``shard_size`` scenes of one split
      test-00000.npz
      ...

A shard is an uncompressed-or-compressed ``.npz`` (loaded with ``allow_pickle=False``) holding, for
its ``M`` scenes:

* every array field of :class:`~coworld_rl.types.Scene`, stacked along a new leading axis and
  zero-padded to the shard's largest ``N`` (agents), ``L`` (lanes) and ``P`` (points per lane);
* ``n_agents (M,)``, ``n_lanes (M,)``, ``n_points (M,)`` int32: the true sizes, used to trim;
* ``scalars``: a 0-d unicode array holding JSON, a list of the M scenes' scalar fields.

Shards are written to a temporary name and renamed (atomic); the manifest is rewritten the same
way after each shard, so a killed collection leaves only complete, checksummed shards behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import warnings
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coworld_rl.types import SPLITS, Observation, Scene, SceneValidationError

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SUBSETS = ("auto", "all", "challenging")
"""Scene subsets :func:`load_scenes` accepts (see there)."""

_PAD_AXES = {  # field -> {axis (without the leading M axis): size name}
    "agents": {1: "N"},
    "agents_valid": {1: "N"},
    "agents_velocity": {1: "N"},
    "lanes": {0: "L", 1: "P"},
    "lanes_valid": {0: "L", 1: "P"},
    "lane_widths": {0: "L", 1: "P"},
    "lane_on_route": {0: "L"},
    "lane_on_centerline": {0: "L"},
    "lane_in_junction": {0: "L"},
    "lane_speed_limit": {0: "L"},
}


# ----------------------------------------------------------------------------------- atomic I/O
def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace`` (atomic on POSIX)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:  # e.g. ENOSPC: name the file (write() errors carry no filename)
        tmp.unlink(missing_ok=True)
        raise OSError(e.errno, f"cannot write {path}: {e.strerror or e}", str(path)) from e
    fsync_path(path.parent)  # the rename itself survives a crash once the folder is synced


def fsync_path(path: Path) -> None:
    """fsync a file or a folder (so a rename inside it survives a crash)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


_TMP_RE = re.compile(r"^\..+\.(tmp|old)-(\d+)(\.[^.]*)?$")


def clean_stale_tmp(folder: Path | str) -> list[Path]:
    """Remove ``.NAME.tmp-PID`` / ``.NAME.old-PID`` files and folders in ``folder`` left by dead
    processes (an ``.old`` folder is kept when it is the only copy of its checkpoint). Returns them."""
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        m = _TMP_RE.match(p.name)
        if not m or int(m.group(2)) == os.getpid() or _pid_alive(int(m.group(2))):
            continue
        if m.group(1) == "old":
            target = folder / p.name[1:].rsplit(".old-", 1)[0]
            if not target.exists():
                continue  # the only copy: recover_checkpoint moves it back
        shutil.rmtree(p) if p.is_dir() else p.unlink()
        removed.append(p)
    return removed


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(Path(path), (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------------------- tensor caches
def write_tensor_cache(path: Path | str, tensors: dict[str, Any], key: dict[str, str]) -> None:
    """Store torch ``tensors`` at ``path`` (safetensors, written atomically) with ``key`` as its metadata."""
    from safetensors.torch import save

    atomic_write_bytes(Path(path), save({k: v.contiguous() for k, v in tensors.items()}, metadata=key))


def read_tensor_cache(path: Path | str, key: dict[str, str]) -> tuple[dict[str, Any], dict[str, str]] | None:
    """``(tensors, metadata)`` of the cache at ``path`` when its metadata matches every entry of ``key``;
    None when it is missing, stale or unreadable (a torn file is recomputed, never trusted)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file, safe_open

    path = Path(path)
    if not path.is_file():
        return None
    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
        if any(meta.get(k) != v for k, v in key.items()):
            return None
        return load_file(str(path)), meta
    except (OSError, SafetensorError):
        return None


# ----------------------------------------------------------------------------------- shards
def _pad(arr: np.ndarray, sizes: dict[int, int]) -> np.ndarray:
    width = [(0, 0)] * arr.ndim
    for axis, size in sizes.items():
        width[axis] = (0, size - arr.shape[axis])
    return np.pad(arr, width) if any(w != (0, 0) for w in width) else arr


def encode_shard(scenes: Sequence[Scene], fields: Sequence[str] = Scene.ARRAY_FIELDS) -> dict[str, np.ndarray]:
    """Stack scenes into the shard arrays described in the module doc (``fields``: which array fields)."""
    if not scenes:
        raise ValueError("encode_shard: no scenes")
    n = [s.agents.shape[1] for s in scenes]
    lanes = [s.lanes.shape[0] for s in scenes]
    points = [s.lanes.shape[1] for s in scenes]
    maxima = {"N": max(n), "L": max(lanes), "P": max(points)}
    out: dict[str, np.ndarray] = {}
    for name in fields:
        axes = _PAD_AXES.get(name, {})
        out[name] = np.stack([_pad(getattr(s, name), {a: maxima[k] for a, k in axes.items()}) for s in scenes])
    out["n_agents"] = np.asarray(n, np.int32)
    out["n_lanes"] = np.asarray(lanes, np.int32)
    out["n_points"] = np.asarray(points, np.int32)
    out["scalars"] = np.asarray(json.dumps([s.scalars() for s in scenes]))
    return out


def write_shard(path: Path, scenes: Sequence[Scene], compress: bool = True) -> str:
    """Write scenes to ``path`` atomically; returns the file's sha256."""
    import io

    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **encode_shard(scenes))
    data = buf.getvalue()
    atomic_write_bytes(Path(path), data)
    return hashlib.sha256(data).hexdigest()


def read_shard(path: Path, expected_sha256: str | None = None) -> list[Scene]:
    """Read and validate every scene of one shard.

    Raises :class:`SceneValidationError` naming the file (and field) when the shard is truncated,
    corrupted, fails its checksum or lacks a field.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneValidationError(f"{path}: shard file is missing")
    if expected_sha256 is not None and sha256_file(path) != expected_sha256:
        raise SceneValidationError(f"{path}: sha256 does not match the manifest (truncated or corrupted shard)")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [
                k for k in (*Scene.ARRAY_FIELDS, "n_agents", "n_lanes", "n_points", "scalars") if k not in z.files
            ]
            if missing:
                raise SceneValidationError(f"{path}: shard lacks field(s) {missing}")
            arrays = {k: z[k] for k in z.files}
    except SceneValidationError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise SceneValidationError(f"{path}: unreadable shard (truncated or corrupted): {e}") from e
    try:
        scalars = json.loads(str(arrays["scalars"]))
    except json.JSONDecodeError as e:
        raise SceneValidationError(f"{path}: field 'scalars' is not valid JSON: {e}") from e
    m = len(scalars)
    for name in (*Scene.ARRAY_FIELDS, "n_agents", "n_lanes", "n_points"):
        if arrays[name].shape[:1] != (m,):
            raise SceneValidationError(f"{path}: field {name!r} has {arrays[name].shape[:1]} scenes, 'scalars' has {m}")
    scenes = []
    for i, sc in enumerate(scalars):
        sizes = {"N": int(arrays["n_agents"][i]), "L": int(arrays["n_lanes"][i]), "P": int(arrays["n_points"][i])}
        fields: dict[str, Any] = {}
        for name in Scene.ARRAY_FIELDS:
            a = arrays[name][i]
            for axis, key in _PAD_AXES.get(name, {}).items():
                a = a.take(np.arange(sizes[key]), axis=axis)
            fields[name] = a
        try:
            sc = dict(sc)
            sc["events"] = tuple(sc.get("events", ()))
            scene = Scene(**sc, **fields)
        except TypeError as e:
            raise SceneValidationError(f"{path}: scene {i}: bad or missing scalar field: {e}") from e
        except SceneValidationError as e:
            raise SceneValidationError(f"{path}: scene {i}: {e}") from e
        scenes.append(scene)
    return scenes


# ----------------------------------------------------------------------------------- manifest
def read_manifest(data_dir: Path) -> dict[str, Any]:
    path = Path(data_dir) / MANIFEST
    if not path.is_file():
        raise SceneValidationError(f"{path}: no manifest; run `coworld-rl collect` to create the data directory")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SceneValidationError(f"{path}: manifest is not valid JSON: {e}") from e
    for key in ("format_version", "shards"):
        if key not in manifest:
            raise SceneValidationError(f"{path}: manifest lacks field {key!r}")
    if manifest["format_version"] != FORMAT_VERSION:
        raise SceneValidationError(
            f"{path}: field 'format_version' is {manifest['format_version']}, this library reads {FORMAT_VERSION}"
        )
    return manifest


def write_manifest(data_dir: Path, manifest: dict[str, Any]) -> None:
    manifest = dict(manifest, format_version=FORMAT_VERSION)
    atomic_write_json(Path(data_dir) / MANIFEST, manifest)


def resolve_subset(data_dir: Path | str, subset: str) -> str:
    """``auto`` -> ``challenging`` when the manifest lists it, else ``all`` (with a warning);
    ``all`` and ``challenging`` pass through."""
    if subset != "auto":
        return subset
    if read_manifest(Path(data_dir)).get("challenging"):
        return "challenging"
    warnings.warn(f"{data_dir}: manifest has no 'challenging' list; using all scenes", stacklevel=3)
    return "all"


def load_scenes(
    data_dir: Path | str,
    split: str,
    subset: str = "all",
    limit: int | None = None,
    verify: bool = True,
) -> list[Scene]:
    """Load validated scenes of ``split`` (one of :data:`~coworld_rl.types.SPLITS`: ``train`` /
    ``val`` / ``test``) from a data directory.

    ``subset`` is ``all``, ``challenging`` or ``auto``. ``challenging`` keeps the scenes listed as
    such in the manifest (written by the scorer's filter, ``coworld_rl.rewards``); it raises when
    the filter has not been run. ``auto`` is ``challenging`` when listed, else ``all`` (warned). ``verify`` checks each
    shard's sha256 against the manifest.
    """
    data_dir = Path(data_dir)
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if subset not in SUBSETS:
        raise ValueError(f"subset must be one of {SUBSETS}, got {subset!r}")
    subset = resolve_subset(data_dir, subset)
    manifest = read_manifest(data_dir)
    keep: set[str] | None = None
    if subset == "challenging":
        ch = manifest.get("challenging")
        if not ch or split not in ch.get("scene_ids", {}):
            raise SceneValidationError(
                f"{data_dir / MANIFEST}: no 'challenging' list for split {split!r}; the scene filter has not run "
                "(it runs inside `coworld-rl collect`)"
            )
        keep = set(ch["scene_ids"][split])
    scenes: list[Scene] = []
    listed = 0
    for shard in manifest["shards"]:
        if shard.get("split") != split:
            continue
        got = read_shard(data_dir / shard["file"], shard.get("sha256") if verify else None)
        n = shard.get("num_scenes", shard.get("count"))
        if n is not None and len(got) != n:
            raise SceneValidationError(f"{data_dir / shard['file']}: holds {len(got)} scenes, the manifest says {n}")
        listed += len(got)
        scenes.extend(s for s in got if keep is None or s.scene_id in keep)
        if limit is not None and len(scenes) >= limit:
            return scenes[:limit]
    _check_complete(data_dir, manifest, split, listed, keep, scenes)
    return scenes


def _check_complete(
    data_dir: Path, manifest: dict[str, Any], split: str, listed: int, keep: set[str] | None, scenes: list[Scene]
) -> None:
    """A data set smaller than its manifest says is an error (a dropped or shrunk shard), never a
    silently smaller evaluation."""
    where = data_dir / MANIFEST
    counted = manifest.get("counts", {}).get(split)
    if counted is not None and listed != counted:
        raise SceneValidationError(
            f"{where}: field 'counts' says {counted} {split} scenes, its shards hold {listed} "
            "(a shard was dropped or shrunk); re-run `coworld-rl collect` on this directory"
        )
    if keep is not None and len(scenes) != len(keep):
        raise SceneValidationError(
            f"{where}: {len(keep) - len(scenes)} of {len(keep)} challenging {split} scenes listed in "
            "'challenging' are in no shard; re-run `coworld-rl collect` on this directory"
        )
    pending = manifest.get("pending")  # manifests before it have only 'complete'
    if split in (pending or []) and listed == 0:
        raise SceneValidationError(
            f"{where}: split {split!r} is not collected yet (field 'pending'); run "
            f"`coworld-rl collect --splits {split}` on this directory"
        )
    short = split in pending if pending is not None else manifest.get("complete") is False
    if short:
        warnings.warn(
            f"{where}: {split} is short of its target (collect stopped before it): {len(scenes)} scenes", stacklevel=3
        )


# ----------------------------------------------------------------------------------- batching
@dataclass
class SceneBatch:
    """Scenes padded and stacked as torch tensors (float32 unless noted). Shapes:

    ``history (B, H, 3)``, ``velocity (B, 2)``, ``acceleration (B, 2)``, ``yaw_rate (B,)``,
    ``steering (B,)``, ``ego_size (B, 2)``, ``command (B,) int64``, ``future (B, T, 3)``,
    ``agents (B, S, N, 5)``, ``agents_valid (B, S, N) bool``, ``agents_velocity (B, S, N, 2)``,
    ``lanes (B, L, P, 2)``, ``lanes_valid (B, L, P) bool``, ``lane_widths (B, L, P)``,
    ``lane_on_route / lane_on_centerline / lane_in_junction (B, L) bool``,
    ``lane_speed_limit (B, L)``, ``history_frames (B, H, 3, h, w) uint8``,
    ``future_frames (B, F, 3, h, w) uint8``, ``reference_progress (B,)`` (NaN where not cached).
    ``scenes`` keeps the source records (ids, scenario, prompts): Scenes, or Observations in a
    planner's batch (which then lacks every future field; see :class:`~coworld_rl.types.Observation`).
    """

    scenes: list[Scene]
    tensors: dict[str, Any]

    def __getattr__(self, name: str):
        try:
            return self.__dict__["tensors"][name]
        except KeyError:
            raise AttributeError(name) from None

    def __len__(self) -> int:
        return len(self.scenes)

    @property
    def image(self):
        """(B, 3, h, w) uint8: current frames."""
        return self.tensors["history_frames"][:, -1]

    def to(self, device) -> SceneBatch:
        return SceneBatch(self.scenes, {k: v.to(device) for k, v in self.tensors.items()})


def collate(scenes: Sequence[Scene] | Sequence[Observation], frames: bool = True) -> SceneBatch:
    """Pad and stack scenes (or planner :class:`~coworld_rl.types.Observation` s) into a
    :class:`SceneBatch` (see its shapes). ``frames=False`` skips the image tensors (the scorer does
    not need them). A batch of Observations holds only their fields (``agents (B, 1, N, 5)``, no
    ``future``, ``future_frames`` or ``reference_progress``)."""
    import torch

    if not scenes:
        raise ValueError("collate: no scenes")
    kind = type(scenes[0])
    if any(type(s) is not kind for s in scenes):
        raise TypeError("collate: a batch mixes Scenes and Observations")
    names = [n for n in kind.ARRAY_FIELDS if frames or not n.endswith("_frames")]
    arrays = encode_shard(scenes, names)
    tensors = {name: torch.from_numpy(np.ascontiguousarray(arrays[name])) for name in names}
    for name in ("yaw_rate", "steering", "reference_progress"):
        if name in kind.SCALAR_FIELDS:
            tensors[name] = torch.tensor([getattr(s, name) for s in scenes], dtype=torch.float32)
    tensors["command"] = torch.tensor([int(s.command) for s in scenes], dtype=torch.int64)
    return SceneBatch(list(scenes), tensors)


def iterate_batches(
    scenes: Sequence[Scene],
    batch_size: int,
    shuffle: bool = False,
    seed: int = 0,
    drop_last: bool = False,
    frames: bool = True,
) -> Iterable[SceneBatch]:
    """Yield :class:`SceneBatch` es over ``scenes`` (optionally shuffled with a seeded generator)."""
    order = np.arange(len(scenes))
    if shuffle:
        np.random.default_rng(seed).shuffle(order)
    for start in range(0, len(order), batch_size):
        idx = order[start : start + batch_size]
        if drop_last and len(idx) < batch_size:
            break
        yield collate([scenes[i] for i in idx], frames=frames)
