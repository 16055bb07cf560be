"""PDMS-shaped rewards for RL, built from the scorer's named sub-metrics.

The default reward is PDMS itself, NAVSIM's structure kept::

    r = NC · DAC · (w_EP·EP + w_TTC·TTC + w_C·C) / (w_EP + w_TTC + w_C)

with NAVSIM's weights 5 / 5 / 2. Reward-ablation sweeps pick a **named variant**
(:data:`VARIANTS`) or write their own **formula** of gates and weights::

    pdms            the scorer's PDMS, exactly            epdms         the scorer's EPDMS, exactly
    ep-heavy        nc*dac*(10*ep + 5*ttc + 2*comfort)    (progress weight 10, as ReCogDrive trains)
    no-ttc          nc*dac*(5*ep + 2*comfort)             no-comfort    nc*dac*(5*ep + 5*ttc)
    collision-only  nc*dac                                progress-only nc*dac*(ep)

A formula is a product of gates (sub-metric names) and at most one parenthesised weighted sum
``(w1*m1 + w2*m2 + ...)``, which is divided by its weight total so the reward stays in [0, 1].
It is parsed by :func:`parse_formula` (a small grammar, never ``eval``); the names are the
scorer's sub-metrics (:data:`SUB_METRICS`). EP is always the pairwise, reference-normalised
progress of the scorer (never normalised over the group).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass

import torch

SUB_METRICS = ("nc", "dac", "ddc", "ttc", "ep", "comfort", "lk", "hc", "ec", "ttc_v2", "ep_v2")
"""Names a formula may use (per-candidate sub-scores of :func:`coworld_rl.rewards.score`, each in [0, 1])."""

VARIANTS: dict[str, str | None] = {
    "pdms": None,  # the scorer's own aggregate
    "epdms": None,
    "ep-heavy": "nc*dac*(10*ep + 5*ttc + 2*comfort)",
    "no-ttc": "nc*dac*(5*ep + 2*comfort)",
    "no-comfort": "nc*dac*(5*ep + 5*ttc)",
    "collision-only": "nc*dac",
    "progress-only": "nc*dac*(ep)",
}
"""Named reward variants: ``None`` = the scorer's aggregate of that name, else a formula."""

REWARD_METRICS = (*VARIANTS, "shaped", "formula")
LOGGED_PARTS = ("nc", "dac", "ttc", "ep", "comfort", "pdms", "epdms")


@dataclass(frozen=True)
class Formula:
    """``reward = prod(gates) · Σ w_m·m / Σ w_m`` (no weighted sum: ``prod(gates)``)."""

    gates: tuple[str, ...]
    weights: tuple[tuple[str, float], ...]

    def names(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(self.gates + tuple(n for n, _ in self.weights)))

    def __call__(self, parts: Mapping[str, torch.Tensor]) -> torch.Tensor:
        first = parts[self.names()[0]]
        out = torch.ones_like(first, dtype=torch.float32)
        for g in self.gates:
            out = out * parts[g].float()
        if self.weights:
            total = sum(w for _, w in self.weights)
            out = out * sum(w * parts[n].float() for n, w in self.weights) / total
        return out


_NAME = "|".join(sorted(SUB_METRICS, key=len, reverse=True))
_TERM = re.compile(rf"^(?:(\d+(?:\.\d*)?|\.\d+)\*?)?({_NAME})$")


def parse_formula(text: str) -> Formula:
    """Parse ``"nc*dac*(10*ep + 5*ttc + 2*comfort)"``; a bad formula is a one-line ValueError."""
    s = re.sub(r"\s+", "", text.lower())
    if not s:
        raise ValueError("reward formula is empty")
    groups = re.findall(r"\(([^()]*)\)", s)
    if len(groups) > 1:
        raise ValueError(f"reward formula {text!r}: at most one (weighted sum) group, got {len(groups)}")
    rest = re.sub(r"\([^()]*\)", "", s)
    if "(" in rest or ")" in rest:
        raise ValueError(f"reward formula {text!r}: unbalanced or nested parentheses")
    gates = tuple(g for g in rest.split("*") if g)
    if rest.count("*") + 1 - (1 if groups else 0) != len(gates):
        raise ValueError(f"reward formula {text!r}: factors must be joined by single '*'")
    for g in gates:
        if g not in SUB_METRICS:
            raise ValueError(f"reward formula {text!r}: unknown gate {g!r}; choose from {SUB_METRICS}")
    weights: list[tuple[str, float]] = []
    for term in groups[0].split("+") if groups else []:
        m = _TERM.match(term)
        if not m:
            raise ValueError(
                f"reward formula {text!r}: bad term {term!r}; write WEIGHT*NAME with NAME in {SUB_METRICS}"
            )
        w = float(m.group(1)) if m.group(1) else 1.0
        if w <= 0:
            raise ValueError(f"reward formula {text!r}: weight of {m.group(2)!r} must be > 0, got {w}")
        weights.append((m.group(2), w))
    if groups and not weights:
        raise ValueError(f"reward formula {text!r}: the parenthesised sum is empty")
    return Formula(gates, tuple(weights))


@dataclass
class RewardConfig:
    """Which reward RL optimises: a named variant, ``formula`` (the ``formula`` field), or ``shaped`` (the weights
    below)."""

    metric: str = "pdms"
    """A variant of :data:`VARIANTS` (``pdms``, ``epdms``, ``ep-heavy``, ``no-ttc``, ``no-comfort``,
    ``collision-only``, ``progress-only``), ``formula`` or ``shaped``."""
    formula: str = ""
    """With ``metric=formula``: gates and one weighted sum, e.g. ``nc*dac*(10*ep + 5*ttc + 2*comfort)``."""
    use_nc: bool = True
    """``shaped``: multiply by no-at-fault-collision."""
    use_dac: bool = True
    """``shaped``: multiply by drivable-area compliance."""
    w_ep: float = 5.0
    """``shaped``: weight of ego progress."""
    w_ttc: float = 5.0
    """``shaped``: weight of time-to-collision."""
    w_comfort: float = 2.0
    """``shaped``: weight of comfort."""

    def __post_init__(self) -> None:
        if self.metric not in REWARD_METRICS:
            raise ValueError(f"RewardConfig.metric must be one of {REWARD_METRICS}, got {self.metric!r}")
        if min(self.w_ep, self.w_ttc, self.w_comfort) < 0 or self.w_ep + self.w_ttc + self.w_comfort <= 0:
            raise ValueError(
                "RewardConfig weights must be >= 0 with a positive sum, got "
                f"w_ep={self.w_ep}, w_ttc={self.w_ttc}, w_comfort={self.w_comfort}"
            )
        if self.metric == "formula":
            parse_formula(self.formula)
        elif self.formula:
            raise ValueError(f"RewardConfig.formula is only read with metric='formula', got metric={self.metric!r}")

    def resolved(self) -> Formula | str:
        """The scorer aggregate's name (``pdms`` / ``epdms``) or the :class:`Formula` to apply."""
        if self.metric == "formula":
            return parse_formula(self.formula)
        if self.metric == "shaped":
            gates = tuple(g for g, on in (("nc", self.use_nc), ("dac", self.use_dac)) if on)
            weights = tuple(
                (n, w) for n, w in (("ep", self.w_ep), ("ttc", self.w_ttc), ("comfort", self.w_comfort)) if w > 0
            )
            return Formula(gates, weights)
        text = VARIANTS[self.metric]
        return self.metric if text is None else parse_formula(text)


def reward_config(spec: str) -> RewardConfig:
    """A variant name (``ep-heavy``) or a formula (``nc*(ep)``) as a :class:`RewardConfig`."""
    spec = spec.strip()
    if spec in VARIANTS:
        return RewardConfig(metric=spec)
    return RewardConfig(metric="formula", formula=spec)


def reward_parts(result: Mapping[str, torch.Tensor], cfg: RewardConfig) -> dict[str, torch.Tensor]:
    """``{"reward": (B, G), parts...}`` from a scorer result (each entry (B, G)); parts are the
    logged sub-metrics plus any the formula reads."""
    how = cfg.resolved()
    names = LOGGED_PARTS if isinstance(how, str) else tuple(dict.fromkeys(LOGGED_PARTS + how.names()))
    parts = {k: result[k].float() for k in names}
    reward = parts[how] if isinstance(how, str) else how(parts)
    return {"reward": reward, **parts}
