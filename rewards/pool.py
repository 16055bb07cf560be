"""A persistent worker process for ``score(..., fast=True)``: the second CPU core on one call.

Most of the scorer's ops are on tensors of 10^3-10^5 elements, where torch's intra-op threads add
more synchronisation than work (see :data:`~coworld_rl.rewards.scorer.FAST`). Candidates are
independent, so :func:`parallel_raw` instead splits the G candidates of a call: the caller scores
its share while ``workers - 1`` spawned processes score theirs, each on one intra-op thread.
The per-candidate arithmetic is the same as in one process (the candidates are already scored in
chunks), so the sub-metrics are too (``bench/scorer.py --workers 2`` compares).

IPC is in memory only: a pipe per worker, with tensors passed through shared memory by
``torch.multiprocessing``'s reductions. A context is sent to a worker once and cached there (by a
token kept in ``ctx.extras``; the last :data:`CONTEXTS_KEPT`), so a call ships only the
candidates' plans ``(B, G_w, T, 3)`` and returns one packed ``(K, B, G_w)`` tensor. The worker
builds the context's fast-path tables (lane sub-cells) itself on its first call with it.
"""

from __future__ import annotations

import atexit
import itertools
import sys
import traceback
import types
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import torch

from coworld_rl.rewards.heap import keep_freed_heap

CONTEXTS_KEPT = 4
"""Contexts a worker keeps (least recently used first out)."""
_tokens = itertools.count()
_pool: list | None = None


def _worker(conn, raw: Callable, settings: dict) -> None:
    """Worker loop: ``(token, ctx or None, args)`` in, ``("ok", packed)`` or ``("err", text)`` out.
    ``raw`` is the scorer's chunked sub-metric function and ``settings`` its ``FAST`` dict, handed
    in by the caller (spawn pickles the function by name) so that this module never imports the scorer."""
    torch.set_num_threads(settings["threads"] or 1)
    if settings["keep_heap"]:
        keep_freed_heap(settings["keep_heap"])
    contexts: OrderedDict = OrderedDict()
    while True:
        msg = conn.recv()
        if msg is None:
            return
        token, ctx, (traj, prev, keep_states, sim_dtype) = msg
        try:
            if ctx is not None:
                contexts[token] = ctx
                while len(contexts) > CONTEXTS_KEPT:
                    contexts.popitem(last=False)
            contexts.move_to_end(token)
            conn.send(("ok", _pack(raw(contexts[token], traj, prev, keep_states, True, sim_dtype))))
        except Exception:  # report to the caller, keep serving
            conn.send(("err", traceback.format_exc()))


def _pack(raw: dict[str, Any]) -> tuple[list[str], torch.Tensor, list[str], torch.Tensor | None]:
    """One ``(K, B, G)`` tensor for the sub-metrics (and one ``(K', B, G, S)`` for the states):
    one shared-memory transfer each instead of one per key."""
    keys = [k for k in raw if k != "states"]
    states = raw.get("states")
    skeys = list(states) if states else []
    return (
        keys,
        torch.stack([raw[k].to(torch.float64) for k in keys]),
        skeys,
        (torch.stack([states[k] for k in skeys]) if states else None),
    )


def _unpack(packed) -> dict[str, Any]:
    keys, vals, skeys, svals = packed
    out: dict[str, Any] = dict(zip(keys, vals.unbind(0)))
    if svals is not None:
        out["states"] = dict(zip(skeys, svals.unbind(0)))
    return out


def _start(n: int, raw: Callable, settings: dict) -> list:
    """``n`` spawned worker processes: ``[(process, connection, tokens sent)]``; the tokens mirror
    the worker's context cache (same least-recently-used rule, same order of uses)."""
    import torch.multiprocessing as tmp

    mp = tmp.get_context("spawn")
    workers = []
    for _ in range(n):
        parent, child = mp.Pipe()
        p = mp.Process(target=_worker, args=(child, raw, dict(settings)), daemon=True)
        # the worker needs only this module: hide the caller's __main__ from spawn, which would
        # otherwise re-run the caller's script in the child (and fail without a __main__ guard)
        main = sys.modules["__main__"]
        sys.modules["__main__"] = types.ModuleType("__main__")
        try:
            p.start()
        finally:
            sys.modules["__main__"] = main
        child.close()
        workers.append([p, parent, OrderedDict()])
    return workers


def shutdown() -> None:
    """Stop the worker processes (they are started again on the next parallel call)."""
    global _pool
    for p, conn, _ in _pool or []:
        try:
            conn.send(None)
            p.join(timeout=5)
        except (OSError, EOFError):
            pass
        if p.is_alive():
            p.terminate()
    _pool = None


atexit.register(shutdown)


def worker_pids() -> list[int]:
    """Process ids of the running worker processes (none before the first parallel call)."""
    return [p.pid for p, _, _ in _pool or [] if p.is_alive()]


def _workers(n: int, raw: Callable, settings: dict) -> list:
    global _pool
    if _pool is not None and (len(_pool) != n or not all(p.is_alive() for p, _, _ in _pool)):
        shutdown()
    if _pool is None:
        _pool = _start(n, raw, settings)
    return _pool


def parallel_raw(
    ctx,
    traj: torch.Tensor,
    previous_states: dict | None,
    keep_states: bool,
    sim_dtype,
    n_procs: int,
    local: Callable,
    settings: dict,
) -> dict[str, Any]:
    """``_chunked_raw(ctx, traj, ...)`` with the G candidates of ``traj (B, G, T, 3)`` split over
    the caller (``local``, which scores the first share) and ``n_procs - 1`` worker processes, which
    run the same ``local`` with ``settings`` (the scorer's ``FAST``: threads, heap) when they start.
    Returns the same dict of ``(B, G)`` tensors (``states``: dict of ``(B, G, S)``)."""
    g = traj.shape[1]
    bounds = [round(g * i / n_procs) for i in range(n_procs + 1)]
    token = ctx.extras.setdefault("_pool_token", next(_tokens))
    pool = _workers(n_procs - 1, local, settings)

    def part(x, i):
        return x if x.shape[1] == 1 else x[:, bounds[i] : bounds[i + 1]]

    prev_parts = [
        None if previous_states is None else {k: part(v, i) for k, v in previous_states.items() if torch.is_tensor(v)}
        for i in range(n_procs)
    ]
    for i, (_proc, conn, sent) in enumerate(pool, start=1):
        # a contiguous copy: only this share's plans go to shared memory, not the caller's whole tensor
        args = (traj[:, bounds[i] : bounds[i + 1]].contiguous(), prev_parts[i], keep_states, sim_dtype)
        conn.send((token, None if token in sent else ctx, args))
        sent[token] = True
        sent.move_to_end(token)
        while len(sent) > CONTEXTS_KEPT:
            sent.popitem(last=False)
    parts = [local(ctx, traj[:, : bounds[1]], prev_parts[0], keep_states, True, sim_dtype)]
    errors = []
    for _proc, conn, _sent in pool:
        status, payload = conn.recv()
        if status == "ok":
            parts.append(_unpack(payload))
        else:
            errors.append(payload)
    if errors:
        raise RuntimeError("score: a scorer worker process failed:\n" + errors[0])
    out: dict[str, Any] = {}
    for k in parts[0]:
        if k == "states":
            out[k] = {s: torch.cat([q[k][s] for q in parts], 1) for s in parts[0][k]}
        else:
            out[k] = torch.cat([q[k].to(parts[0][k].dtype) for q in parts], 1)
    return out
