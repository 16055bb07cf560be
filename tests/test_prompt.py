"""The Stage-1 structured prompt (appendix A.1): every part, every fallback, and the cached encoder."""

import re

import numpy as np
import pytest
import torch

from coworld_rl.models.wm import SCENE_PROMPTS, TextEncoder, build_prompt, estimate_speed, scene_prompt, speed_phrase
from coworld_rl.testing import synthetic_scene
from coworld_rl.types import T_PLAN, Command

FUT = np.stack([np.arange(1, T_PLAN + 1) * 5.0, -np.linspace(0.1, 3.2, T_PLAN), np.full(T_PLAN, -0.1)], -1)
POINT = r"\((-?\d+\.\d), (-?\d+\.\d)\)"


def test_full_prompt_has_four_parts_in_order():
    p = build_prompt("highway", speed=25.0, command=Command.LEFT, future=FUT)
    i_scene, i_speed, i_nav, i_traj = (p.index(k) for k in ("Scene:", "Speed:", "Navigation:", "Trajectory"))
    assert i_scene < i_speed < i_nav < i_traj
    assert SCENE_PROMPTS["highway"] in p
    assert "driving at high speed" in p and "Navigation: turn left." in p
    pts = re.findall(POINT, p)
    assert len(pts) == T_PLAN + 1 and pts[0] == ("0.0", "0.0")  # current position anchored at the origin
    assert pts[1] == ("5.0", "-0.1") and pts[-1] == ("40.0", "-3.2")  # (x, y) at 0.1 m, left = -y
    assert len(re.findall(r"-?\d+\.\d+", p.split("Trajectory")[1])) == 2 * (T_PLAN + 1)  # no headings


def test_navigation_omitted_when_absent_and_unknown_kept():
    assert "Navigation" not in build_prompt("merge", speed=10.0, command=None, future=FUT)
    assert "Navigation: unknown." in build_prompt("merge", speed=10.0, command=Command.UNKNOWN, future=FUT)
    for c, phrase in [(Command.STRAIGHT, "go straight"), (Command.RIGHT, "turn right")]:
        assert f"Navigation: {phrase}." in build_prompt("merge", speed=10.0, command=c, future=FUT)


@pytest.mark.parametrize("speed", [None, float("nan")])
def test_speed_estimated_from_trajectory_when_missing(speed):
    assert estimate_speed(FUT[:, :2]) == pytest.approx(np.hypot(5.0, 0.1) / 0.5)
    assert "driving at moderate speed" in build_prompt("intersection", speed=speed, command=1, future=FUT)
    slow = FUT.copy()
    slow[:, 0] /= 5  # 1 m per 0.5 s
    assert "driving slowly" in build_prompt("intersection", speed=speed, command=1, future=slow)


@pytest.mark.parametrize(
    "future", [None, np.zeros((0, 3)), np.full((T_PLAN, 3), np.nan), np.zeros((T_PLAN,)), np.zeros((T_PLAN, 4))]
)
def test_no_valid_future_falls_back_to_scene_prompt_only(future):
    p = build_prompt("roundabout", speed=12.0, command=Command.LEFT, future=future)
    assert p == f"Scene: {SCENE_PROMPTS['roundabout']}"


def test_speed_thresholds_and_errors():
    assert [speed_phrase(v) for v in (0.0, 0.99, 1.0, 7.99, 8.0, 19.99, 20.0, 40.0)] == [
        "nearly stopped",
        "nearly stopped",
        "driving slowly",
        "driving slowly",
        "driving at moderate speed",
        "driving at moderate speed",
        "driving at high speed",
        "driving at high speed",
    ]
    with pytest.raises(ValueError):
        speed_phrase(-1.0)
    with pytest.raises(ValueError, match="scenario 'city'"):
        build_prompt("city", speed=1.0, command=1, future=FUT)


def test_no_negative_zero_and_fixed_precision():
    fut = FUT.copy()
    fut[:, 1] = -0.04
    p = build_prompt("highway", speed=10.0, command=1, future=fut)
    assert "-0.0" not in p and "(5.0, 0.0)" in p
    assert "(5.00" in build_prompt("highway", speed=10.0, command=1, future=fut, precision=2)


def test_scene_prompt_and_swapped_motion():
    a = synthetic_scene(1, speed=25.0, lane_change=-1)
    b = synthetic_scene(2, speed=5.0, lane_change=1)
    pa = scene_prompt(a)
    assert "turn left" in pa and "high speed" in pa
    sw = scene_prompt(a, motion_from=b)
    assert "turn right" in sw and "high speed" in sw  # a's speed, b's command and trajectory
    assert re.findall(POINT, sw) == re.findall(POINT, scene_prompt(b))


def test_text_encoder_per_token_states_cached_on_disk(tmp_path):
    prompts = [build_prompt("highway", 25.0, 0, FUT), build_prompt("highway")]
    enc = TextEncoder(cache_dir=tmp_path)
    x, mask = enc.encode(prompts)
    assert enc.dim == 384 and x.shape[0] == 2 and x.shape[2] == 384 and mask.dtype == torch.bool
    assert mask[0].all() and not mask[1].all()  # the short prompt is padded
    assert (x[1][~mask[1]] == 0).all() and x[0].abs().sum() > 0
    assert len(list(tmp_path.glob("*.safetensors"))) == 2
    again = TextEncoder(cache_dir=tmp_path)
    y, mask2 = again.encode(prompts)
    assert again._enc is None  # served from the disk cache, the model was never loaded
    assert (y == x).all() and (mask2 == mask).all()
