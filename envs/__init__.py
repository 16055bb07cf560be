"""coworld_rl.envs — driving scenes from highway-env (NAVSIM-style), and the ``collect`` command.

Pipeline (one episode)::

    run_episode(family, variant, seed, ScenarioConfig)   -> EpisodeLog   (scenarios/, 10 Hz)
    cut_episode(log, CutConfig, split, episode)          -> [Scene]      (cutting.py, render.py)
    coworld_rl.rewards.metric_cache / is_challenging     -> filter        (collect.py)
    coworld_rl.data.write_shard / write_manifest         -> shards        (collect.py)

Scenario families and variants (``family/variant``; see :mod:`coworld_rl.envs.scenarios`)
---------------------------------------------------------------------------------------------
* ``highway/plain`` — IDM/MOBIL traffic, 3–4 lanes, low to high density (few survive the filter).
* ``highway/braking_leader`` — the ego's leader (lane changes off) brakes hard, 4–6.5 m/s² to
  0–60 % of its speed, twice per episode; scenes are cut 0, 0.5 and 1 s after braking starts.
* ``highway/cut_in`` — a neighbour 12–35 m ahead cuts into the ego lane and slows (scripted,
  its own MOBIL off); scenes 0–1 s after the cut-in starts.
* ``highway/obstacle`` — a stopped obstacle in the ego lane forces a lane change (or a stop).
* ``merge/ramp`` (the ego merges from the on-ramp, yielding for a gap) and ``merge/main`` (a
  ramp car merges in front of the ego).
* ``intersection/{left,straight,right}`` — highway-env's 4-way intersection with priorities and
  spawning traffic; ``roundabout/{left,straight,right}`` — the two-lane roundabout.

The expert ego is IDM + MOBIL along its route with braking capped at 3.5 m/s², acceleration at
2 m/s², a jerk limit, soft yielding (never inside a junction), slowing before curves (2.5 m/s²
lateral) and an "urgent" MOBIL that merges out of a lane blocked by an obstacle
(:mod:`coworld_rl.envs.vehicles`). Traffic is reactive (IDM/MOBIL). The spawn
transient is skipped (``warmup_s``) and scenes are oversampled in interaction windows.
highway-env pitfalls handled here: we step ``road.act(); road.step(0.1)`` ourselves (no
``env.step``: no ``int(sim/policy)`` truncation, no merge/roundabout ``_rewards`` crash with
continuous actions), intersection IDM parameters are written on a private subclass and restored
(:func:`~coworld_rl.envs.vehicles.guard_idm_class_attrs`), and frames keep highway-env's y-right
handedness (:mod:`coworld_rl.frames`). The simulation runs highway-env's own rules on a faster
path that gives the same logs bit for bit (``Episode(fast=False)`` is the plain library, and the
tests compare the two): vectorised road queries (:mod:`~coworld_rl.envs.fastroad`) and the
per-lane and per-vehicle functions on Python floats (:mod:`~coworld_rl.envs.kernels`).

Map: every lane of the road network, sampled every 2 m and cropped to a window around the ego
(highway lanes are 10 km long), plus straight *connector* lanes over the 5.6–7.7 m gaps that
highway-env's roundabout leaves between its entry/exit lanes and the ring (cars drive across
them; without connectors the expert's own path leaves the drivable area at every entry/exit;
connectors are 2 m wider than a lane, since cars cross the gap on a curve). The expert's centre at
its 8 future poses lies inside these lanes, and its box corners within 0.35 m (a rear corner
swings out in tight exit curves) — tested.

Scenes (every 0.5 s; every :class:`~coworld_rl.types.Scene` field) are in the ego frame of
their time, vehicle-centre poses. Frames are ego-centred top-down rasters drawn with numpy
(ego at the centre pointing up; each frame centred on the ego *at that frame's time*).
Acceleration is d|v|/dt along the heading; the command comes from the route at junctions and
from the expert's lane change within its 4 s future elsewhere.

Data directory (``coworld-rl collect --preset tiny --out DIR``)
-------------------------------------------------------------
``DIR/{train,test}-NNNNN.npz`` shards in :mod:`coworld_rl.data`'s format, one per seed range
(``episodes_per_shard`` consecutive seeds; train seeds from 0, test seeds from 10,000,000), and
``DIR/manifest.json`` with: ``config`` (the settings that determine the contents), ``shards``
(file, split, index, seeds, num_scenes, sha256, scenario / variant / event counts, the ids the
filter kept, worker timing), ``counts``, ``scenario_mix``, ``variant_mix``, ``events``,
``event_scenes``, ``expert_crashed``, ``seed_ranges`` and ``challenging`` = ``{cv_max, expert_min,
scene_ids: {train, test}, counts, kept_fraction_by_scenario, kept_fraction_by_variant}``, which
``load_scenes(DIR, split, subset="challenging")`` reads. A re-run verifies checksums and rewrites
nothing; a killed run resumes from its complete shards.
"""

from coworld_rl.data import load_scenes


def _register() -> None:
    """Gymnasium ids (``gymnasium.make("coworld/Planning-v0", family=..., variant=...)``); the env
    modules are imported only when an env is made."""
    from gymnasium.envs.registration import register, registry

    if "coworld/Planning-v0" not in registry:
        register(id="coworld/Planning-v0", entry_point="coworld_rl.envs.planning:PlanningEnv")
    if "coworld/SceneReplay-v0" not in registry:  # one open-loop plan per logged scene (envs/replay.py)
        register(id="coworld/SceneReplay-v0", entry_point="coworld_rl.envs.replay:SceneReplayGymEnv")


_register()

__all__ = ["load_scenes"]
