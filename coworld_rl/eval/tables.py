"""Markdown tables in the paper's layouts (values x100, one decimal).

Table 1 (NAVSIM v1, PDMS): ``| Method | NC | DAC | TTC | Comf. | EP | PDMS |``.
Table 2 (NAVSIM v2, EPDMS): ``| Method | NC | DAC | DDC | TL | EP | TTC | LK | HC | EC | EPDMS* | EPDMS |``.

Rows are ``(name, metrics)`` where ``metrics`` maps sub-metric keys to means in [0, 1] (e.g. the
``overall`` block of ``summary.json``). Table 2 reads ``ep_v2`` / ``ttc_v2`` / ``tlc`` /
``epdms_star`` when present and falls back to ``ep`` / ``ttc`` / 1 / "--". RL and quickstart
print their "w/o RL" and "w/ RL" rows through the same functions. Rows of privileged reference
planners carry :data:`PRIVILEGED_MARK` in their name (:func:`row_name`) and the table a
:data:`PRIVILEGED_NOTE` footnote.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

TABLE1_COLUMNS: tuple[tuple[str, str], ...] = (
    ("NC", "nc"),
    ("DAC", "dac"),
    ("TTC", "ttc"),
    ("Comf.", "comfort"),
    ("EP", "ep"),
    ("PDMS", "pdms"),
)
TABLE2_COLUMNS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("NC", ("nc",)),
    ("DAC", ("dac",)),
    ("DDC", ("ddc",)),
    ("TL", ("tlc",)),
    ("EP", ("ep_v2", "ep")),
    ("TTC", ("ttc_v2", "ttc")),
    ("LK", ("lk",)),
    ("HC", ("hc",)),
    ("EC", ("ec",)),
    ("EPDMS*", ("epdms_star",)),
    ("EPDMS", ("epdms",)),
)

Row = tuple[str, Mapping[str, float]]


def _cell(value: float | None) -> str:
    return "--" if value is None else f"{100.0 * float(value):.1f}"


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" if i == 0 else "---:" for i in range(len(header))) + "|",
    ]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def table1(rows: Sequence[Row]) -> str:
    """Paper Table 1 layout (PDMS and its sub-metrics, x100)."""
    return _markdown(
        ["Method"] + [c for c, _ in TABLE1_COLUMNS],
        [[name] + [_cell(m.get(k)) for _, k in TABLE1_COLUMNS] for name, m in rows],
    )


def table2(rows: Sequence[Row]) -> str:
    """Paper Table 2 layout (EPDMS and its sub-metrics, x100). TL is 1 (no traffic lights)."""
    out = []
    for name, m in rows:
        cells = [name]
        for col, keys in TABLE2_COLUMNS:
            val = next((m[k] for k in keys if k in m), None)
            if val is None and col == "TL":
                val = 1.0
            cells.append(_cell(val))
        out.append(cells)
    return _markdown(["Method"] + [c for c, _ in TABLE2_COLUMNS], out)


PRIVILEGED_MARK = " †"
"""Appended to the name of a privileged row (a reference planner that reads the whole Scene)."""
PRIVILEGED_NOTE = (
    "† privileged reference: reads the whole Scene (log replay: the expert's future; PDM-Closed: picks "
    "its proposal by scoring against the logged agents), not the planner Observation."
)


def row_name(name: str, privileged: bool) -> str:
    """``name`` with the privileged mark when ``privileged``."""
    return name + PRIVILEGED_MARK if privileged and not name.endswith(PRIVILEGED_MARK) else name


# (row name, eval folder under OUT/eval, --planner value relative to OUT or a reference name): the
# rows of the results table (quickstart's, `coworld-rl plot`'s bars). quickstart's eval step scores every run folder
# below that exists: the pipeline trains stage2, stage3 and rl;
# closed-loop RL and the SB3 baselines get their rows once trained into OUT
# (`coworld-rl rl ppo`, `coworld-rl baseline sb3`), by `quickstart --steps eval`.
RESULT_ROWS = (
    ("Log replay (human)", "log-replay", "log-replay"),
    ("Constant velocity", "constant-velocity", "constant-velocity"),
    ("PDM-Closed-style", "pdm-closed", "pdm-closed"),
    ("VLM only (Stage 2)", "stage2", "@stage2"),
    ("HMEF w/o RL (Stage 3)", "stage3", "@stage3"),
    ("HMEF w/ RL", "rl", "@rl"),
    ("HMEF w/ closed-loop RL", "rl-closed", "@rl-closed"),
    ("SB3 PPO (from scratch)", "sb3-ppo", "@sb3-ppo"),
    ("SB3 SAC (from scratch)", "sb3-sac", "@sb3-sac"),
)


def results_table(out: Path) -> tuple[str, dict]:
    """Table 1 / Table 2 rows from every ``OUT/eval/*/summary.json`` that exists (:data:`RESULT_ROWS`):
    ``(markdown, {row name: metrics, count, episodes, pdms_ci95})``."""
    rows, found = [], {}
    for name, folder, _ in RESULT_ROWS:
        path = out / "eval" / folder / "summary.json"
        extras = out / "eval" / folder / "extras.json"
        if not path.is_file():
            continue
        summary = json.loads(path.read_text())
        metrics = dict(summary["overall"])
        if extras.is_file():
            metrics.update(json.loads(extras.read_text())["overall"])
        name = row_name(name, bool(summary.get("privileged")))
        rows.append((name, metrics))
        found[name] = {
            "count": summary["count"],
            "episodes": summary.get("episodes"),
            "pdms_ci95": summary.get("pdms_ci95"),
            **metrics,
        }
    n = next(iter(found.values()))["count"] if found else 0
    episodes = next(iter(found.values())).get("episodes") if found else None
    ci = "\n".join(
        f"- {name}: PDMS 95% interval [{100 * r['pdms_ci95'][0]:.1f}, {100 * r['pdms_ci95'][1]:.1f}]"
        for name, r in found.items()
        if r.get("pdms_ci95")
    )
    where = f"{n} scenes" + (f" from {episodes} episodes" if episodes else "")
    text = (
        f"Tiny-preset results on the challenging test split ({where}), values x100.\n\n"
        "## Table 1 layout (NAVSIM v1, PDMS)\n\n"
        + table1(rows)
        + "\n\n## Table 2 layout (NAVSIM v2, EPDMS)\n\n"
        + table2(rows)
        + f"\n\n{PRIVILEGED_NOTE}\n"
        + (f"\nEpisode-clustered bootstrap intervals:\n\n{ci}\n" if ci else "")
    )
    return text, found
