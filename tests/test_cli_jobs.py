"""Every job is a config plus ``run(cfg)``; the CLI's two-word names and the older spellings parse
to the same config."""

import pytest

from coworld_rl.checkpoint import to_jsonable
from coworld_rl.cli import parse, resolve

SPELLINGS = [
    (
        "rl grpo",
        [
            ["rl", "grpo", "--iterations", "3"],
            ["rl", "--iterations", "3"],
            ["rl", "--mode", "open-loop", "--iterations", "3"],
            ["rl", "--iterations", "3", "--mode=open-loop"],
            ["rl", "open-loop", "--iterations", "3"],
        ],
    ),
    (
        "rl ppo",
        [
            ["rl", "ppo", "--iterations", "2", "--ppo.epochs", "1"],
            ["rl", "--mode", "closed-loop", "--iterations", "2", "--ppo.epochs", "1"],
            ["rl", "--iterations", "2", "--mode=closed-loop", "--ppo.epochs", "1"],
            ["rl", "closed-loop", "--iterations", "2", "--ppo.epochs", "1"],
        ],
    ),
    (
        "eval open-loop",
        [
            ["eval", "open-loop", "--planner", "constant-velocity", "--split", "val"],
            ["eval", "--planner", "constant-velocity", "--split", "val"],
        ],
    ),
    (
        "eval closed-loop",
        [
            ["eval", "closed-loop", "--episodes", "2", "--families", "highway"],
            ["eval", "--closed-loop", "--episodes", "2", "--families", "highway"],
            ["eval", "--episodes", "2", "--closed-loop", "--families", "highway"],
        ],
    ),
]


@pytest.mark.parametrize("name,spellings", SPELLINGS, ids=[n for n, _ in SPELLINGS])
def test_old_and_new_spellings_parse_to_the_same_config(name, spellings):
    parsed = [parse(argv) for argv in spellings]
    assert {n for n, _ in parsed} == {name}
    first = parsed[0][1]
    for _, cfg in parsed[1:]:
        assert type(cfg) is type(first) and to_jsonable(cfg) == to_jsonable(first)
    assert to_jsonable(first) != to_jsonable(
        parse([*name.split(), "--preset", "full", "--device", "cpu"])[1]
    )  # the flags matter


def test_the_four_jobs_have_distinct_configs():
    from coworld_rl.eval.closed_loop import ClosedLoopEvalConfig
    from coworld_rl.eval.evaluate import EvalConfig
    from coworld_rl.rl.grpo import RLConfig
    from coworld_rl.rl.ppo import PPOJobConfig

    kinds = {name: type(parse(spellings[0])[1]) for name, spellings in SPELLINGS}
    assert kinds == {
        "rl grpo": RLConfig,
        "rl ppo": PPOJobConfig,
        "eval open-loop": EvalConfig,
        "eval closed-loop": ClosedLoopEvalConfig,
    }


def test_the_old_names_stay_importable_as_aliases():
    from coworld_rl.eval import closed_loop as eval_cl
    from coworld_rl.rl import closed_loop as rl_cl
    from coworld_rl.rl import grpo, ppo, train

    assert rl_cl.ClosedLoopConfig is ppo.PPOJobConfig and rl_cl.run is ppo.run
    assert eval_cl.ClosedLoopConfig is eval_cl.ClosedLoopEvalConfig
    assert train.RLConfig is grpo.RLConfig and train.run is grpo.run
    assert rl_cl.ClosedLoopConfig is not eval_cl.ClosedLoopConfig


def test_bad_or_contradicting_spellings_are_one_line_errors():
    with pytest.raises(SystemExit, match="--mode must be 'open-loop' or 'closed-loop', got 'sideways'"):
        resolve(["rl", "--mode", "sideways"])
    with pytest.raises(SystemExit, match="names the other job"):
        resolve(["rl", "grpo", "--mode", "closed-loop"])
    with pytest.raises(SystemExit, match="names the other job"):
        resolve(["eval", "open-loop", "--closed-loop"])
    assert resolve(["pretrain", "stage3", "--x"]) == ("pretrain stage3", ["--x"])
    assert resolve(["collect", "--preset", "tiny"]) == ("collect", ["--preset", "tiny"])


def test_cli_help_lists_the_two_word_jobs(capsys):
    from coworld_rl.cli import main

    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("rl grpo", "rl ppo", "eval open-loop", "eval closed-loop", "pretrain stage3"):
        assert name in out
    assert main(["pretrain"]) == 2
