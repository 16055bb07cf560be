"""Scene generation: validity of real cut scenes, determinism, frames, shards, resume, filter."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

from coworld_rl.envs.collect import CollectConfig, collect
from coworld_rl.envs.cutting import CutConfig, SceneCutter, cut_episode
from coworld_rl.envs.render import RenderConfig
from coworld_rl.envs.scenarios import HighwayConfig, ScenarioConfig, run_episode
from coworld_rl.frames import world_to_ego_points
from coworld_rl.types import S_STATES, T_PLAN, Command, SceneValidationError

SMALL = CutConfig(render=RenderConfig(image_size=32, meters_per_pixel=1.0))


def _seg_dist(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-9)[None], 0, 1)
    q = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - q, axis=-1).min(1)


@pytest.fixture(scope="module")
def scenes_by_family():
    out = {}
    for fam, var, seed in [
        ("highway", "braking_leader", 0),
        ("merge", "main", 1),
        ("intersection", "left", 0),
        ("roundabout", "right", 0),
    ]:
        log = run_episode(fam, var, seed)
        scenes, _ = cut_episode(log, SMALL, "train", episode=seed)
        out[fam] = (log, scenes)
    return out


def test_real_scenes_valid_and_consistent(scenes_by_family):
    for fam, (log, scenes) in scenes_by_family.items():
        assert scenes, f"{fam}: no scenes cut"
        end = (log.num_ticks - 1) * log.dt
        for s in scenes:
            s.validate()
            assert s.scenario == fam
            assert s.time >= log.warmup_s - 1e-9 and s.time + 4.0 <= end + 1e-9  # future inside the episode
            assert s.history_frames.shape == (4, 3, 32, 32) and s.future_frames.shape == (T_PLAN, 3, 32, 32)
            assert s.agents.shape[0] == S_STATES and np.isfinite(s.agents).all()
            assert np.abs(s.history[-1]).max() < 1e-4
            # ego-centred frames: the centre pixel is the ego (green)
            c = s.image[:, 15:17, 15:17].reshape(3, -1)
            assert ((c[1] > 200) & (c[0] < 100)).all(), f"{fam}: image centre is not the ego: {c}"
            # acceleration is d|v|/dt along heading: bounded by the expert caps (no lane-change spikes)
            assert -6.1 <= s.acceleration[0] <= 6.1
            # agents are within range at some state, zero where invalid
            assert (s.agents[~s.agents_valid] == 0).all()
            # lanes: cropped window, valid prefix, route flags
            assert s.lane_on_route.any() and s.lane_on_centerline.any()
            assert (np.abs(s.lanes[s.lanes_valid]) <= 200).all()
            # the expert's box (centre and corners) stays on the lane areas: the map matches the
            # simulator (roundabout connectors included), so its own DAC can only fail in tracking
            f = s.future.astype(np.float64)
            c, sn = np.cos(f[:, 2]), np.sin(f[:, 2])
            length, width = s.ego_size
            pts = [f[:, :2]] + [
                np.stack([f[:, 0] + c * dx - sn * dy, f[:, 1] + sn * dx + c * dy], -1)
                for dx in (length / 2, -length / 2)
                for dy in (width / 2, -width / 2)
            ]
            pts = np.concatenate(pts)
            d = np.full(len(pts), np.inf)
            for i in range(len(s.lanes)):
                n = int(s.lanes_valid[i].sum())
                d = np.minimum(d, _seg_dist(pts, s.lanes[i, :n]) - s.lane_widths[i, 0] / 2)
            assert (d[:T_PLAN] <= 0.05).all(), f"{s.scene_id}: expert centre off the lanes by {d[:T_PLAN].max():.2f} m"
            # corners: highway-env steers the centre along the lane, so in tight curves (roundabout
            # exits) a rear corner swings out by up to ~0.3 m
            assert (d <= 0.35).all(), f"{s.scene_id}: expert box off the lanes by {d.max():.2f} m"


def test_junction_commands_follow_route(scenes_by_family):
    _, scenes = scenes_by_family["intersection"]
    assert scenes[0].command == int(Command.LEFT)
    _, scenes = scenes_by_family["roundabout"]
    assert scenes[0].command == int(Command.RIGHT)
    lanes_in_junction = [s.lane_in_junction.any() for s in scenes]
    assert any(lanes_in_junction)


def test_scripted_events_tagged(scenes_by_family):
    log, scenes = scenes_by_family["highway"]
    assert [e.name for e in log.events] and all(e.name == "leader_braking" for e in log.events)
    tagged = [s for s in scenes if "leader_braking" in s.events]
    assert len(tagged) >= 3
    # scenes are cut 0-1 s after the braking starts
    starts = [e.time for e in log.events]
    assert any(abs(s.time - t0) < 1e-6 for s in tagged for t0 in starts)


def _lanes_loop(cut: SceneCutter, k: int, origin: np.ndarray) -> list[tuple]:
    """The lane rows as the per-lane loop computed them before the cutter's lanes were vectorised."""
    from coworld_rl.envs.cutting import centerline_lanes

    back, front, side = cut.cfg.lane_window
    centre = set(centerline_lanes(cut.log, tuple(cut.log.ego_lane[k]), cut.lanes_by_rb))
    rows = []
    for ln, poly in zip(cut.lanes, cut.poly):
        e = world_to_ego_points(poly, origin)
        m = (e[:, 0] >= back) & (e[:, 0] <= front) & (np.abs(e[:, 1]) <= side)
        if m.sum() < 2:
            continue
        edges = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
        starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
        j = int(np.argmax(ends - starts))
        seg = e[starts[j] : ends[j]]
        if len(seg) < 2:
            continue
        rb = tuple(ln.index[:2])
        if ln.connects is not None:
            on_centre = all(tuple(c) in centre or (c[0], c[1], None) in centre for c in ln.connects) or (
                tuple(ln.connects[0]) in centre and ln.connects[1][:2] in {tuple(c[:2]) for c in centre}
            )
            rows.append((seg, ln.width, cut._on_route(ln), on_centre, True, ln.speed_limit))
        else:
            rows.append(
                (
                    seg,
                    ln.width,
                    rb in cut.route_rbs,
                    tuple(ln.index) in centre,
                    rb in cut.log.junction_roadblocks,
                    ln.speed_limit,
                )
            )
    return rows


def test_vectorised_lanes_equal_the_per_lane_loop(scenes_by_family):
    """The cutter's lane rows (one transform for all lanes, runs by array ops) are the loop's, bit for bit,
    also with a window that cuts lanes into several runs."""
    for cfg in (SMALL, CutConfig(lane_window=(-10.0, 25.0, 6.0), lane_step=0.5)):
        for fam, (log, _) in scenes_by_family.items():
            cut = SceneCutter(log, cfg, "train", 0)
            for k in range(15, log.num_ticks, 9):
                got, want = cut._lanes(k, log.pose[k, 0]), _lanes_loop(cut, k, log.pose[k, 0])
                assert len(got["lanes"]) == len(want), (fam, k)
                for i, (seg, width, route, centre, junction, limit) in enumerate(want):
                    n = len(seg)
                    np.testing.assert_array_equal(got["lanes"][i, :n], seg.astype(np.float32))
                    assert got["lanes_valid"][i].sum() == n and got["lane_widths"][i, 0] == np.float32(width)
                    assert (got["lane_on_route"][i], got["lane_on_centerline"][i], got["lane_in_junction"][i]) == (
                        route,
                        centre,
                        junction,
                    )
                    assert got["lane_speed_limit"][i] == np.float32(limit)
    # lanes that leave and re-enter the window (several runs, equal longest runs): wavy synthetic lanes
    log, _ = scenes_by_family["highway"]
    cut = SceneCutter(log, CutConfig(lane_window=(-40.0, 150.0, 3.0)), "train", 0)
    x = np.arange(-60.0, 200.0, 2.0)
    cut.poly = [np.stack([x, a * np.sin(x / p)], 1) for a, p in ((5.0, 7.0), (4.0, 3.0), (0.5, 5.0), (9.0, 11.0))]
    cut.poly.append(np.stack([x[:1], x[:1]], 1))  # a one-point lane
    cut.lanes = [dataclasses.replace(cut.lanes[0], points=p) for p in cut.poly]
    cut._index_polylines()
    origin = np.array([0.0, 0.0, 0.0])
    got, want = cut._lanes(15, origin), _lanes_loop(cut, 15, origin)
    assert len(want) == 4 and len(got["lanes"]) == 4
    for i, row in enumerate(want):
        np.testing.assert_array_equal(got["lanes"][i, : len(row[0])], row[0].astype(np.float32))
        assert got["lanes_valid"][i].sum() == len(row[0])


def test_determinism_same_seed_identical_scenes():
    a, _ = cut_episode(run_episode("highway", "cut_in", 3), SMALL, "train", 3)
    b, _ = cut_episode(run_episode("highway", "cut_in", 3), SMALL, "train", 3)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert x.scalars() == y.scalars()
        for name in x.ARRAY_FIELDS:
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name), err_msg=name)


def test_fast_roads_and_kernels_match_highway_env_bit_for_bit():
    """The fast path (vectorised road queries, scalar clip, Python-float kernels) against
    highway-env's own code, in every family: the same logs, exactly."""
    for fam, var in [
        ("highway", "braking_leader"),
        ("merge", "ramp"),
        ("intersection", "left"),
        ("roundabout", "right"),
    ]:
        a = run_episode(fam, var, 2, fast=True)
        b = run_episode(fam, var, 2, fast=False)
        np.testing.assert_array_equal(a.present, b.present, err_msg=fam)
        np.testing.assert_array_equal(a.pose, b.pose, err_msg=fam)
        np.testing.assert_array_equal(a.speed, b.speed, err_msg=fam)
        np.testing.assert_array_equal(a.steering, b.steering, err_msg=fam)


def test_fast_kernels_are_restored_after_the_block():
    from highway_env.road.lane import StraightLane
    from highway_env.vehicle.behavior import IDMVehicle

    from coworld_rl.envs.kernels import KERNELS, fast_kernels

    before = [cls.__dict__[name] for cls, name, _ in KERNELS]
    with pytest.raises(RuntimeError):
        with fast_kernels():
            with fast_kernels():  # re-entrant: the inner exit keeps them
                pass
            assert (
                StraightLane.local_coordinates
                is dict((n, f) for c, n, f in KERNELS if c is StraightLane)["local_coordinates"]
            )
            assert IDMVehicle.acceleration is not before[[n for _, n, _ in KERNELS].index("acceleration")]
            raise RuntimeError("leave the block by an exception")
    assert [cls.__dict__[name] for cls, name, _ in KERNELS] == before


def test_recorder_gives_every_object_its_own_slot():
    """Intersections despawn and spawn traffic. The recorder keys objects by ``id``; a freed
    vehicle's address taken by a new one used to hand the new one the old slot (its track jumped,
    and the log depended on the process's allocation history). Each slot must hold one object:
    a weak reference is the same object for the same live object and a new one after a free."""
    import weakref

    from coworld_rl.envs.scenarios import Episode

    for seed in range(3):
        ep = Episode("intersection", "straight", seed)
        owner: dict[int, weakref.ref] = {}
        for _ in range(ep.max_ticks - 1):
            ep.record()
            for obj in ep.road.vehicles + ep.road.objects:
                ref = weakref.ref(obj)
                assert owner.setdefault(ep.rec.key(obj), ref) is ref, f"seed {seed}: slot {ep.rec.key(obj)} reused"
            ep.advance()


def test_intersection_does_not_change_idm_globally():
    from highway_env.vehicle.behavior import IDMVehicle

    before = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    run_episode("intersection", "straight", 0)
    assert (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN) == before


def test_left_lane_change_has_negative_y():
    """A real highway-env left lane change (lane id decreases, world y decreases) ends at y < 0
    in the ego frame. It is the expert's choice around an obstacle, not the route's: the command
    stays STRAIGHT (the route says "follow the road")."""
    cfg = ScenarioConfig(highway=HighwayConfig(lanes=(2,)))
    for seed in range(40):
        log = run_episode("highway", "obstacle", seed, cfg)
        ids = np.array([li[2] for li in log.ego_lane])
        if ids[0] == 1 and (ids == 0).any():
            break
    else:
        pytest.fail("no left lane change found in 40 obstacle episodes")
    k_change = int(np.argmax(ids == 0))
    k = max(15, (k_change - 15) // 5 * 5)  # a scene whose future contains the change
    assert log.pose[k + 40, 0, 1] < log.pose[k, 0, 1] - 2.0  # world y decreases: left in highway-env
    y_ego = world_to_ego_points(log.pose[k + 40, 0, :2], log.pose[k, 0])[1]
    assert y_ego < -2.0
    scene = SceneCutter(log, SMALL, "train", seed).scene(k)
    assert scene.future[-1, 1] < -2.0
    assert scene.command == int(Command.STRAIGHT)
    assert "lane_change" in scene.events
    # every scene of the episode: STRAIGHT, though the expert changes lane in some futures
    scenes = [SceneCutter(log, SMALL, "train", seed).scene(j) for j in range(15, k_change + 1, 5)]
    assert {s.command for s in scenes} == {int(Command.STRAIGHT)}
    assert any(s.future[-1, 1] < -2.0 for s in scenes)


def _doctored(log, k: int, lane_index: tuple, dy: float):
    """A copy of ``log`` that agrees with it up to tick ``k`` and differs after: the ego sits in
    ``lane_index`` and is shifted ``dy`` metres sideways from tick ``k + 1`` on."""
    pose = log.pose.copy()
    pose[k + 1 :, 0, 1] += dy
    lanes = list(log.ego_lane[: k + 1]) + [lane_index] * (log.num_ticks - k - 1)
    return dataclasses.replace(log, pose=pose, ego_lane=lanes)


def test_command_ignores_the_expert_future():
    """The command of a scene is a function of the route and the t0 state: cutting the same tick
    from a log whose future was altered (another lane, shifted poses) gives the same command,
    while the future itself differs."""
    from coworld_rl.envs.scenarios import run_episode

    cases = [("highway", "obstacle", 3, ("0", "1", 0), 1), ("merge", "ramp", 0, ("c", "d", 1), 0)]
    for fam, var, seed, other_lane, want in cases:
        log = run_episode(fam, var, seed)
        cutter = SceneCutter(log, SMALL, "train", seed)
        ks = [k for k in cutter.scene_ticks() if cutter._command(k) == want]
        assert ks, f"{fam}/{var}: no scene with command {want}"
        k = ks[len(ks) // 2]
        a = cutter.scene(k)
        b = SceneCutter(_doctored(log, k, other_lane, 3.5), SMALL, "train", seed).scene(k)
        assert np.abs(a.future[:, 1] - b.future[:, 1]).max() > 3.0
        assert a.command == b.command == want


def test_merge_lane_commands_left_before_it_ends():
    """merge/ramp: the ramp's merge lane ends; within 4 s (>= 50 m) of its end the route needs a
    left lane change (LEFT); on the ramp far from the end and on the main road: STRAIGHT."""
    from coworld_rl.envs.cutting import route_lane_change
    from coworld_rl.envs.scenarios import run_episode

    log = run_episode("merge", "ramp", 0)
    net, route = log.road.network, log.route
    merge_lane = ("b", "c", 2)
    end = net.get_lane(merge_lane).position(net.get_lane(merge_lane).length, 0.0)
    assert route_lane_change(net, route, merge_lane, end - [30.0, 0.0], 50.0) == int(Command.LEFT)
    assert route_lane_change(net, route, merge_lane, end - [70.0, 0.0], 50.0) == int(Command.STRAIGHT)
    assert route_lane_change(net, route, merge_lane, end - [70.0, 0.0], 80.0) == int(Command.LEFT)
    # the ramp's own lanes connect without a gap: no command until the merge lane's end is near
    assert route_lane_change(net, route, ("j", "k", 0), net.get_lane(("j", "k", 0)).position(10.0, 0.0), 80.0) == int(
        Command.STRAIGHT
    )
    main = ("b", "c", 1)
    assert route_lane_change(net, route, main, net.get_lane(main).position(70.0, 0.0), 80.0) == int(Command.STRAIGHT)


# ----------------------------------------------------------------------------------- shards
def _tiny_cfg(out: Path, **kw) -> CollectConfig:
    base = dict(
        out=out,
        workers=0,
        scenes=6,
        val_scenes=2,
        test_scenes=3,
        episodes_per_shard=2,
        filter=False,
        progress=False,
        mix={"highway/braking_leader": 1.0},
        cut=SMALL,
    )
    base.update(kw)
    return CollectConfig(**base)


def _fake_filter():
    def metric_cache(scenes):
        return [
            s.replace(reference_progress=10.0, cv_pdms=0.5 if "leader_braking" in s.events else 0.95, expert_pdms=0.9)
            for s in scenes
        ]

    def is_challenging(scene, cv_max, expert_min):
        return scene.cv_pdms < cv_max and scene.expert_pdms >= expert_min

    return metric_cache, is_challenging


def test_collect_resume_and_corruption(tmp_path):
    from coworld_rl.data import load_scenes, read_manifest

    cfg = _tiny_cfg(tmp_path / "d")
    m1 = collect(cfg)
    assert m1["complete"] and m1["counts"]["train"] >= 6 and m1["counts"]["val"] >= 2 and m1["counts"]["test"] >= 3
    ranges = sorted(m1["seed_ranges"][sp] for sp in ("train", "val", "test"))
    assert all(a[1] <= b[0] for a, b in zip(ranges, ranges[1:]))  # disjoint seed ranges
    assert {sp: m1["episodes"][sp]["simulated"] for sp in ("train", "val", "test")} == {
        sp: sum(s["seeds"][1] - s["seeds"][0] for s in m1["shards"] if s["split"] == sp)
        for sp in ("train", "val", "test")
    }
    val = load_scenes(cfg.out, "val")
    assert len(val) == m1["counts"]["val"] and {s.split for s in val} == {"val"}
    for ep in {s.episode for s in val}:  # held-out scenes: every 2nd tick, >= 1 s apart
        times = sorted(s.time for s in val if s.episode == ep)
        assert all(b - a >= 1.0 - 1e-6 for a, b in zip(times, times[1:]))
    files = sorted(p for p in cfg.out.iterdir())
    stamps = {p.name: p.stat().st_mtime_ns for p in files}

    # a re-run rewrites nothing
    m2 = collect(cfg)
    assert m2["_run"]["shards_made"] == 0 and not m2["_run"]["rewrote_manifest"]
    assert {p.name: p.stat().st_mtime_ns for p in sorted(cfg.out.iterdir())} == stamps

    # a "killed" run: one shard missing -> only that one is made again, identically
    shard = m1["shards"][-1]
    sha = shard["sha256"]
    os.remove(cfg.out / shard["file"])
    m3 = collect(cfg)
    assert m3["_run"]["shards_made"] == 1
    assert read_manifest(cfg.out)["shards"][-1]["sha256"] == sha

    scenes = load_scenes(cfg.out, "train")
    assert len(scenes) == m1["counts"]["train"]

    # truncated shard -> error naming the file
    target = cfg.out / m1["shards"][0]["file"]
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    with pytest.raises(SceneValidationError, match=target.name):
        load_scenes(cfg.out, m1["shards"][0]["split"])
    with pytest.raises(SceneValidationError, match=target.name):
        load_scenes(cfg.out, m1["shards"][0]["split"], verify=False)

    # a shard missing a field -> error naming the file and the field
    target.write_bytes(data)
    with np.load(target, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "lane_widths"}
    with open(target, "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(SceneValidationError, match="lane_widths"):
        load_scenes(cfg.out, m1["shards"][0]["split"], verify=False)


def test_collect_by_splits_makes_the_same_data_as_one_run(tmp_path):
    """``--splits train val`` then ``--splits test`` (what quickstart does) gives the shards and
    challenging lists of one run; the pending split is refused by name until it is collected, and
    a later partial run on the complete directory changes nothing."""
    import warnings

    from coworld_rl.data import load_scenes
    from coworld_rl.envs.collect import main

    whole = collect(_tiny_cfg(tmp_path / "whole", filter=True), filter_fns=_fake_filter())
    cfg = _tiny_cfg(tmp_path / "parts", filter=True, splits=("train", "val"))
    first = collect(cfg, filter_fns=_fake_filter())
    assert not first["complete"] and first["pending"] == ["test"] and first["counts"]["test"] == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the collected splits load without a short-data warning
        assert len(load_scenes(cfg.out, "train")) == whole["counts"]["train"]
    with pytest.raises(SceneValidationError, match="'test' is not collected yet.*--splits test"):
        load_scenes(cfg.out, "test")
    done = collect(dataclasses.replace(cfg, splits=("test",)), filter_fns=_fake_filter())
    assert done["complete"] and done["pending"] == []
    assert [s["sha256"] for s in done["shards"]] == [s["sha256"] for s in whole["shards"]]
    assert done["challenging"]["scene_ids"] == whole["challenging"]["scene_ids"]
    stamps = {p.name: p.stat().st_mtime_ns for p in cfg.out.iterdir()}
    again = collect(cfg, filter_fns=_fake_filter())  # splits train, val on the complete data: nothing deleted
    assert again["_run"]["shards_made"] == 0 and not again["_run"]["rewrote_manifest"]
    assert {p.name: p.stat().st_mtime_ns for p in cfg.out.iterdir()} == stamps
    # the CLI: a partial run that reaches its own splits' targets exits 0
    argv = [
        "--out",
        str(tmp_path / "cli"),
        "--workers",
        "0",
        "--scenes",
        "2",
        "--val-scenes",
        "1",
        "--test-scenes",
        "1",
        "--episodes-per-shard",
        "1",
        "--no-filter",
        "--no-progress",
        "--cut.render.image-size",
        "16",
    ]
    assert main(argv + ["--splits", "train", "val"]) == 0
    with pytest.raises(ValueError, match="splits must be a non-empty subset"):
        _tiny_cfg(tmp_path / "bad", splits=("train", "dev"))


def test_collect_with_filter_writes_challenging_subset(tmp_path):
    from coworld_rl.data import load_scenes

    cfg = _tiny_cfg(tmp_path / "f", filter=True, scenes=4, test_scenes=2)
    m = collect(cfg, filter_fns=_fake_filter())
    ch = m["challenging"]
    assert ch["cv_max"] == 0.8 and ch["expert_min"] == 0.8
    assert ch["counts"]["train"] >= 4 and ch["counts"]["test"] >= 2
    assert 0 < ch["kept_fraction_by_scenario"]["highway"] <= 1
    kept = load_scenes(cfg.out, "train", subset="challenging")
    assert len(kept) == ch["counts"]["train"]
    assert all("leader_braking" in s.events and s.cv_pdms == 0.5 for s in kept)
    # the cache is stored in the shards
    all_train = load_scenes(cfg.out, "train")
    assert all(np.isfinite(s.reference_progress) for s in all_train)


def test_collect_refuses_other_settings(tmp_path):
    cfg = _tiny_cfg(tmp_path / "g", scenes=2, val_scenes=1, test_scenes=1)
    collect(cfg)
    with pytest.raises(SystemExit, match="different settings"):
        collect(dataclasses.replace(cfg, episodes_per_shard=3))


def test_cli_no_filter(tmp_path, capsys):
    from coworld_rl.envs.collect import main

    rc = main(
        [
            "--out",
            str(tmp_path / "c"),
            "--workers",
            "0",
            "--scenes",
            "2",
            "--val-scenes",
            "1",
            "--test-scenes",
            "1",
            "--episodes-per-shard",
            "1",
            "--no-filter",
            "--no-progress",
            "--cut.render.image-size",
            "16",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "train:" in out and "val:" in out and "events" in out
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert manifest["complete"] and "challenging" not in manifest


def test_roundabout_gaps_are_bridged():
    """highway-env's roundabout leaves 5.6-7.7 m between entry/exit lanes and the ring; the map
    adds connector lanes there (and none between an arm's exit and entry)."""
    from highway_env.envs.roundabout_env import RoundaboutEnv

    from coworld_rl.envs.cutting import connectors
    from coworld_rl.envs.scenarios.common import _holder

    h = _holder(RoundaboutEnv, np.random.default_rng(0))
    h._make_road()
    conns = connectors(h.road.network)
    assert len(conns) == 12
    for c in conns:
        gap = np.linalg.norm(c.points[-1] - c.points[0])
        assert 5.0 < gap < 8.0 and c.width == 6.0


def test_expert_slows_for_turns(scenes_by_family):
    log, _ = scenes_by_family["intersection"]
    on_turn = [k for k, li in enumerate(log.ego_lane) if li[0].startswith("ir")]
    assert on_turn
    # left turn radius 13 m at <= 2.5 m/s^2 lateral acceleration -> about 5.7 m/s
    assert log.speed[on_turn, 0].max() < 6.5


def test_route_tint_is_a_config_choice():
    """render.route_tint=False draws the route's roads like any road; True tints them."""
    from coworld_rl.envs.render import ROAD, ROUTE, TopDownRenderer

    pts = np.stack([np.arange(-40.0, 40.0, 0.5), np.zeros(160)], -1)
    pts = np.concatenate([pts, pts + [0.0, 4.0]])
    on_route = np.r_[np.ones(160, bool), np.zeros(160, bool)]
    frames = {}
    for tint in (True, False):
        r = TopDownRenderer(RenderConfig(image_size=32, route_tint=tint), pts, np.full(320, 2.0), on_route)
        frames[tint] = r.frame(np.zeros(3), np.zeros((0, 5)), np.zeros(0, int)).transpose(1, 2, 0).reshape(-1, 3)
    is_route = {t: (f == ROUTE).all(-1) for t, f in frames.items()}
    assert is_route[True].sum() > 50 and is_route[False].sum() == 0
    assert ((frames[False] == ROAD).all(-1) >= is_route[True]).all()  # the tinted pixels are plain road instead
