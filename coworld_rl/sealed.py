"""What a planner is handed: opaque scene ids and owned, read-only arrays (a leaf module: types uses it).

* **Opaque ids.** :func:`public_id` turns a scene's internal id (``family-variant-sSEED-e…-t…``,
  which names the seed a future could be re-simulated from) into the token a planner sees: a keyed
  hash (HMAC-SHA256), stable across runs and processes, that encodes neither seed nor variant. The
  scorer keeps the mapping; :func:`noise_key` gives noise-seeded planners (HMEF's
  :func:`~coworld_rl.models.hmef.model.scene_noise`) the internal id a token was minted from in this
  process, so their draws, and every table row, are those of the internal id.
* **Owned, read-only arrays.** :func:`owned_readonly` copies an array into a fresh read-only bytes
  buffer: no view reaches the scene store, and ``flags.writeable = True`` is refused by numpy (the
  array does not own its memory and its base is immutable).
"""

from __future__ import annotations

import hashlib
import hmac
import os
from typing import Any

import numpy as np

# ----------------------------------------------------------------------------------- opaque ids
ID_KEY_ENV = "COWORLD_ID_KEY"
"""Environment variable holding the key of :func:`public_id` (any string). The default key is a
library constant: tokens are then stable everywhere but a planner that knows the key could
enumerate the id space; an evaluation host that wants tokens nobody can invert sets its own key."""
_DEFAULT_KEY = b"coworld-rl/observation-id/v1"
PUBLIC_PREFIX = "obs-"
_MINTED: dict[str, str] = {}  # token -> internal id, this process only (the scorer's side)


def _key() -> bytes:
    k = os.environ.get(ID_KEY_ENV)
    return k.encode() if k else _DEFAULT_KEY


def public_id(internal: str) -> str:
    """The opaque token a planner sees for ``internal`` (``obs-`` + 24 hex digits of
    HMAC-SHA256(key, internal)); a token passes through unchanged."""
    if internal.startswith(PUBLIC_PREFIX):
        return internal
    token = PUBLIC_PREFIX + hmac.new(_key(), internal.encode(), hashlib.sha256).hexdigest()[:24]
    _MINTED[token] = internal
    return token


def noise_key(scene_id: str) -> str:
    """The id a noise-seeded planner seeds from: the internal id behind a token minted in this
    process (so draws are those of the scene, whatever token the planner was shown), else the id."""
    return _MINTED.get(scene_id, scene_id)


# ----------------------------------------------------------------------------------- owned arrays
def owned_readonly(a: Any, dtype: Any = None) -> np.ndarray:
    """A read-only copy of ``a`` backed by its own immutable ``bytes`` (C order): shares no memory
    with ``a`` and cannot be made writeable again."""
    a = np.asarray(a) if dtype is None else np.asarray(a, dtype)
    out = np.frombuffer(np.ascontiguousarray(a).tobytes(), dtype=a.dtype)
    return out.reshape(a.shape)
