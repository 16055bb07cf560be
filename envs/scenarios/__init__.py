"""Scenario families and their variants, built on highway-env road networks and run at 10 Hz.

Every episode is fully determined by ``(family, variant, seed, config)``. We never call
``env.step``: the scenario builds a highway-env ``Road`` (reusing the env classes' ``_make_road``
on a bare holder object, so no observation/reward code runs — which also sidesteps the
merge/roundabout ``_rewards`` crash with continuous actions and the ``int(sim/policy)`` frame
truncation), puts an :class:`~coworld_rl.envs.vehicles.ExpertVehicle` in as the ego and steps
``road.act(); road.step(0.1)`` itself. The result is an :class:`EpisodeLog`: every vehicle's
world pose at every 0.1 s tick plus the scripted events, from which :mod:`coworld_rl.envs.cutting`
cuts scenes.

Variants (``family/variant``):

* ``highway/plain`` — IDM/MOBIL traffic, 3–4 lanes, density from low to high; no script.
* ``highway/braking_leader`` — the ego's leader (found within 70 m, lane changes off) brakes hard
  (4–6.5 m/s² down to 0–60 % of its speed); twice per episode, 4 s apart.
* ``highway/cut_in`` — a car in an adjacent lane 6–35 m ahead of the ego cuts into the ego's lane
  and slows down (scripted; its own MOBIL is off); twice per episode.
* ``highway/obstacle`` — a stopped obstacle in the ego's lane 110–170 m ahead forces a lane change
  (or a stop when the neighbour lanes are full).
* ``merge/ramp`` — the ego comes from the on-ramp and must find a gap (yield) before the merge lane
  ends; ``merge/main`` — the ego drives the main road's right lane while a ramp car merges in front.
* ``intersection/{left,straight,right}`` — highway-env's 4-way intersection with priorities
  (RegulatedRoad) and spawning traffic; the ego's route turns as named.
* ``roundabout/{left,straight,right}`` — highway-env's two-lane roundabout with entering and
  circulating traffic; the ego leaves by the named exit.

Modules: :mod:`~coworld_rl.envs.scenarios.config` (variants and settings),
:mod:`~coworld_rl.envs.scenarios.log` (what an
episode records), :mod:`~coworld_rl.envs.scenarios.common` (the builders' shared machinery), one builder per family
(:mod:`~coworld_rl.envs.scenarios.highway`, :mod:`~coworld_rl.envs.scenarios.merge`,
:mod:`~coworld_rl.envs.scenarios.intersection`,
:mod:`~coworld_rl.envs.scenarios.roundabout`) and :mod:`~coworld_rl.envs.scenarios.episode` (the one simulation loop).
"""

from coworld_rl.envs.scenarios.config import (
    ALL_VARIANTS,
    DEFAULT_LANE_WIDTH,
    VARIANTS,
    ExpertConfig,
    HighwayConfig,
    IntersectionConfig,
    MergeConfig,
    RoundaboutConfig,
    ScenarioConfig,
    config_dict,
)
from coworld_rl.envs.scenarios.episode import Episode, run_episode, sample_variant
from coworld_rl.envs.scenarios.log import EpisodeLog, ScriptEvent

__all__ = [
    "ALL_VARIANTS",
    "DEFAULT_LANE_WIDTH",
    "VARIANTS",
    "Episode",
    "EpisodeLog",
    "ExpertConfig",
    "HighwayConfig",
    "IntersectionConfig",
    "MergeConfig",
    "RoundaboutConfig",
    "ScenarioConfig",
    "ScriptEvent",
    "config_dict",
    "run_episode",
    "sample_variant",
]
