"""Reward variants, the sweep / ablation statistics and the workflow commands (small fakes, no training)."""

import json

import numpy as np
import pytest
import torch

from coworld_rl.rewards.shaping import VARIANTS, RewardConfig, parse_formula, reward_config, reward_parts


def _parts(n=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    keys = ("nc", "dac", "ddc", "ttc", "ep", "comfort", "lk", "hc", "ec", "ttc_v2", "ep_v2", "epdms")
    p = {k: torch.rand(n, 3, generator=g, dtype=torch.float64) for k in keys}
    p["nc"], p["dac"] = (p["nc"] > 0.3).double(), (p["dac"] > 0.2).double()
    p["pdms"] = p["nc"] * p["dac"] * (5 * p["ep"] + 5 * p["ttc"] + 2 * p["comfort"]) / 12
    return p


def test_pdms_and_epdms_variants_are_the_scorers_aggregates_exactly():
    p = _parts()
    assert torch.equal(reward_parts(p, RewardConfig())["reward"], p["pdms"].float())
    assert torch.equal(reward_parts(p, reward_config("epdms"))["reward"], p["epdms"].float())


def test_pdms_variant_on_the_real_scorer():
    from coworld_rl.rewards import metric_cache, score
    from coworld_rl.testing import synthetic_scenes

    scenes = metric_cache(synthetic_scenes(3))
    traj = torch.stack([torch.from_numpy(s.future) for s in scenes])[:, None].repeat(1, 2, 1, 1).double()
    traj[:, 1, :, 1] += 6.0
    res = score(scenes, traj)
    assert torch.equal(reward_parts(res, reward_config("pdms"))["reward"], res["pdms"].float())
    f = reward_parts(res, reward_config("nc*dac*(5*ep + 5*ttc + 2*comfort)"))["reward"]
    torch.testing.assert_close(f, res["pdms"].float(), atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    "name,expect",
    [
        ("ep-heavy", lambda p: p["nc"] * p["dac"] * (10 * p["ep"] + 5 * p["ttc"] + 2 * p["comfort"]) / 17),
        ("no-ttc", lambda p: p["nc"] * p["dac"] * (5 * p["ep"] + 2 * p["comfort"]) / 7),
        ("no-comfort", lambda p: p["nc"] * p["dac"] * (p["ep"] + p["ttc"]) / 2),
        ("collision-only", lambda p: p["nc"] * p["dac"]),
        ("progress-only", lambda p: p["nc"] * p["dac"] * p["ep"]),
    ],
)
def test_named_variants_on_hand_made_sub_scores(name, expect):
    p = {k: torch.tensor([[1.0, 1.0, 0.0]]) for k in ("nc", "dac", "pdms", "epdms")}
    p.update(
        ep=torch.tensor([[0.5, 1.0, 1.0]]), ttc=torch.tensor([[0.0, 1.0, 1.0]]), comfort=torch.tensor([[1.0, 0.0, 1.0]])
    )
    got = reward_parts(p, reward_config(name))["reward"]
    torch.testing.assert_close(got, expect(p), atol=1e-6, rtol=0)
    assert got[0, 2] == 0  # every variant is gated by NC·DAC


def test_user_formula_parsing():
    f = parse_formula(" NC * dac * ( 2*ep + ttc + 0.5lk ) ")
    assert f.gates == ("nc", "dac") and f.weights == (("ep", 2.0), ("ttc", 1.0), ("lk", 0.5))
    assert parse_formula("(ep)").gates == () and parse_formula("nc").weights == ()
    p = _parts()
    torch.testing.assert_close(parse_formula("nc*(3*ep+ttc)")(p), (p["nc"] * (3 * p["ep"] + p["ttc"]) / 4).float())
    for bad, msg in [
        ("nc*speed", "unknown gate"),
        ("nc*(ep+os.system)", "bad term"),
        ("nc*(ep+__import__('os'))", "parenthes"),
        ("(ep)*(ttc)", "at most one"),
        ("nc**dac", "single"),
        ("nc*(0*ep)", "must be > 0"),
        ("", "empty"),
        ("nc*((ep))", "parenthes"),
    ]:
        with pytest.raises(ValueError, match=msg):
            parse_formula(bad)
    with pytest.raises(ValueError, match="formula"):
        RewardConfig(metric="pdms", formula="nc")
    assert set(VARIANTS) >= {"pdms", "epdms", "ep-heavy", "no-ttc", "no-comfort", "collision-only", "progress-only"}


# ------------------------------------------------------------------------------------ statistics
def test_bootstrap_interval_covers_the_mean_and_widens_with_seed_spread():
    from coworld_rl.workflows.stats import diff_stats, row_stats

    rng = np.random.default_rng(0)
    scenes = rng.uniform(0.5, 1.0, 200)
    tight = np.stack([scenes + 0.001 * k for k in range(3)])
    loose = np.stack([scenes + 0.1 * k for k in range(3)])
    a, b = row_stats(tight, reps=500), row_stats(loose, reps=500)
    assert a["lo"] <= a["mean"] <= a["hi"] and b["lo"] <= b["mean"] <= b["hi"]
    assert (b["hi"] - b["lo"]) > 1.5 * (a["hi"] - a["lo"]) and b["std"] == pytest.approx(0.1)
    assert a["n_seeds"] == 3 and a["n_scenes"] == 200 and len(a["seeds"]) == 3
    # paired scenes: a constant +0.05 shift is resolved, the same rows against themselves are not
    assert diff_stats(tight, tight + 0.05, reps=500)["outside"]
    assert not diff_stats(tight, tight, reps=500)["outside"]
    assert not diff_stats(tight, loose - 0.1, reps=500)["outside"]  # seed spread swamps a 0 mean shift


def test_episode_clusters_widen_the_interval_of_correlated_scenes():
    from coworld_rl.workflows.stats import diff_stats, row_stats

    rng = np.random.default_rng(2)
    episode = rng.uniform(0.3, 1.0, 40)
    x = np.repeat(episode, 10)[None] + rng.normal(0, 0.01, (2, 400))  # 40 episodes of 10 near-identical scenes
    keys = np.repeat(np.arange(40), 10)
    plain, clustered = row_stats(x, reps=1000), row_stats(x, reps=1000, clusters=keys)
    assert clustered["n_episodes"] == 40 and plain["n_episodes"] == 400
    assert clustered["lo"] <= clustered["mean"] <= clustered["hi"]
    # 40 independent draws, not 400: the interval is about sqrt(10) times wider
    assert (clustered["hi"] - clustered["lo"]) > 2.5 * (plain["hi"] - plain["lo"])
    # a per-episode gain that is real for a few episodes only is resolved scene by scene, not by episode
    gain = np.repeat(np.where(np.arange(40) < 5, 0.08, -0.005), 10)[None]  # mean +0.0056: 4 scene SEs, 1.3 episode SEs
    assert diff_stats(x, x + gain, reps=1000)["outside"]
    assert not diff_stats(x, x + gain, reps=1000, clusters=keys)["outside"]
    with pytest.raises(ValueError, match="cluster keys"):
        row_stats(x, clusters=keys[:5])


def test_table_stats_aligns_scenes_by_id_and_renders_pairs():
    from coworld_rl.workflows.stats import markdown_table, table_stats

    def rows(v, order=1):
        ids = [f"s{i}" for i in range(20)][::order]
        return [
            {
                "scene_id": i,
                **{
                    k: v + (0.01 if int(i[1:]) % 2 else 0.0)
                    for k in ("nc", "dac", "ttc", "comfort", "ep", "pdms", "epdms")
                },
            }
            for i in ids
        ]

    st = table_stats({"A": [rows(0.5), rows(0.52, -1)], "B": [rows(0.9)]}, metrics=("pdms", "epdms"), reps=300)
    assert st["rows"]["A"]["pdms"]["mean"] == pytest.approx(0.515) and st["rows"]["B"]["pdms"]["std"] == 0
    assert st["pairs"][0]["a"] == "A" and st["pairs"][0]["outside"]
    text = markdown_table(st, metrics=("pdms", "epdms"), paper={"A": {"pdms": 83.7}})
    assert "| A | 2 | **51.5 ± 1.4" in text and "83.7" in text and "B vs A: PDMS +39.0" in text
    assert "outside the interval" in text
    from coworld_rl.workflows.trials import pick_line

    assert "**B**" in pick_line({"A": [rows(0.5)], "B": [rows(0.6), rows(0.4), rows(0.8)]}, "val")
    with pytest.raises(ValueError, match="lacks scenes"):
        table_stats({"A": [rows(0.5), rows(0.5)[:5]]}, metrics=("pdms",))


# ------------------------------------------------------------------------------------ commands on fakes
@pytest.fixture()
def fake_stage3(tmp_path, monkeypatch):
    """Data + a Stage 3 run on fake frozen models (as the RL tests build it)."""
    from test_stage3 import train_fake_stage3

    from coworld_rl.rewards import metric_cache
    from coworld_rl.testing import synthetic_scenes

    train = metric_cache(synthetic_scenes(16, seed=1))
    test = metric_cache([s.replace(split="test") for s in synthetic_scenes(6, seed=2)])
    return tmp_path, train_fake_stage3(tmp_path, monkeypatch, train, test, steps=4)


def test_sweep_runs_every_variant_and_seed_then_skips_finished_trials(fake_stage3, monkeypatch):
    from coworld_rl.rl.policy import SDEConfig
    from coworld_rl.rl.train import RLConfig
    from coworld_rl.workflows import sweep

    tmp_path, data = fake_stage3
    rl = RLConfig(
        subset="all",
        iterations=1,
        scenes_per_iter=8,
        group_size=4,
        minibatch_scenes=4,
        ckpt_every=1,
        sde=SDEConfig(steps=4),
        feature_batch=8,
    )
    cfg = sweep.SweepConfig(
        rewards="pdms,nc*(ep)",
        seeds=2,
        start=tmp_path / "runs" / "stage3",
        data=data,
        out=tmp_path / "sweep",
        rl=rl,
        bootstrap=200,
    )
    st = sweep.run(cfg)
    assert list(st["rows"]) == ["w/o RL (start)", "pdms", "nc*(ep)"]
    assert st["rows"]["pdms"]["pdms"]["n_seeds"] == 2 and st["rows"]["pdms"]["pdms"]["n_scenes"] == 6
    out = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert set(out["rows"]["nc*(ep)"]) >= {"nc", "dac", "ttc", "comfort", "ep", "pdms", "epdms"}
    md = (tmp_path / "sweep" / "sweep.md").read_text()
    from coworld_rl.workflows.trials import has_split

    assert "| nc*(ep) | 2 |" in md and ("Chosen on `val`" if has_split(data, "val") else "No `val` split") in md
    assert (tmp_path / "sweep" / "plots" / "sweep.png").stat().st_size > 5000
    assert (tmp_path / "sweep" / "trials" / f"{sweep.slug('nc*(ep)')}-s1" / "rl" / "checkpoint").is_dir()

    def no_training(cfg):
        raise AssertionError("a finished trial was re-run")

    monkeypatch.setattr("coworld_rl.rl.grpo.run", no_training)
    again = sweep.run(cfg)
    assert again["rows"]["pdms"]["pdms"]["mean"] == st["rows"]["pdms"]["pdms"]["mean"]
    with pytest.raises(ValueError, match="unknown gate"):
        sweep.SweepConfig(rewards="pdms,speed*(ep)")
    # other settings: the stale trial folder is removed and the trial runs again
    monkeypatch.undo()
    from test_stage3 import use_fake_frozen_models

    use_fake_frozen_models(monkeypatch)
    cfg.rewards, cfg.seeds, cfg.rl.lr = "pdms", 1, 2e-4
    sweep.run(cfg)
    key = json.loads((tmp_path / "sweep" / "trials" / "pdms-s0" / "trial.json").read_text())["key"]
    assert key["rl"]["lr"] == 2e-4


def test_apply_overrides_parses_by_field_type_and_names_bad_input():
    from coworld_rl.config import apply_overrides
    from coworld_rl.rl.train import RLConfig

    base = RLConfig()
    rl = apply_overrides(base, "sde.noise-level=0.5, grpo.train_steps=3, lr=3e-4, reward.use_dac=False")
    assert (rl.sde.noise_level, rl.grpo.train_steps, rl.lr, rl.reward.use_dac) == (0.5, 3, 3e-4, False)
    assert isinstance(rl.grpo.train_steps, int) and base.sde.noise_level == 0.3  # a copy: the base is untouched
    for text, match in [
        ("sde.noise=0.5", "no field 'noise'"),
        ("grpo.train_steps=1.5", "train_steps expects int"),
        ("lr", "expected field=value"),
        ("reward.use_dac=maybe", "True or False"),
        ("seed=3", "set by the job"),
    ]:
        with pytest.raises(ValueError, match=match):
            apply_overrides(base, text, frozen=("seed",))
    with pytest.raises(ValueError, match="RLConfig"):  # the config's own validation still runs
        apply_overrides(base, "group_size=0")


def test_sweep_vary_crosses_rewards_with_knob_rows():
    from coworld_rl.workflows import sweep

    cfg = sweep.SweepConfig(rewards="pdms", vary="default; sde.noise_level=0.5; grpo.train_steps=3,lr=3e-4")
    assert [n for n, _, _ in cfg.rows()] == ["default", "sde.noise_level=0.5", "grpo.train_steps=3, lr=3e-4"]
    assert sweep.slug("pdms", "grpo.train_steps=3, lr=3e-4") == "pdms-grpo.train_steps-3+lr-3e-4"
    two = sweep.SweepConfig(rewards="pdms,ep-heavy", vary="default;lr=3e-4")
    assert [n for n, _, _ in two.rows()] == ["pdms default", "pdms lr=3e-4", "ep-heavy default", "ep-heavy lr=3e-4"]
    assert [n for n, _, _ in sweep.SweepConfig(rewards="pdms,ep-heavy").rows()] == ["pdms", "ep-heavy"]
    for vary, match in [("sde.noise=1", "no field"), ("seed=4", "set by the job"), ("lr=1e-4;lr=1e-4", "repeats")]:
        with pytest.raises(ValueError, match=match):
            sweep.SweepConfig(vary=vary)


def test_sweep_vary_runs_each_knob_row_with_its_overrides(fake_stage3):
    from coworld_rl.rl.policy import SDEConfig
    from coworld_rl.rl.train import RLConfig
    from coworld_rl.workflows import sweep

    tmp_path, data = fake_stage3
    rl = RLConfig(
        subset="all",
        iterations=1,
        scenes_per_iter=8,
        group_size=4,
        minibatch_scenes=4,
        ckpt_every=1,
        sde=SDEConfig(steps=4),
        feature_batch=8,
    )
    cfg = sweep.SweepConfig(
        rewards="pdms",
        vary="default; grpo.train_steps=2, lr=2e-4",
        seeds=1,
        start=tmp_path / "runs" / "stage3",
        data=data,
        out=tmp_path / "knobs",
        rl=rl,
        bootstrap=200,
    )
    st = sweep.run(cfg)
    assert list(st["rows"]) == ["w/o RL (start)", "default", "grpo.train_steps=2, lr=2e-4"]
    assert [(p["a"], p["b"]) for p in st["pairs"]] == [
        ("w/o RL (start)", "default"),
        ("default", "grpo.train_steps=2, lr=2e-4"),
    ]
    key = json.loads((tmp_path / "knobs" / "trials" / "pdms-grpo.train_steps-2+lr-2e-4-s0" / "trial.json").read_text())[
        "key"
    ]
    assert key["rl"]["lr"] == 2e-4 and key["rl"]["grpo"]["train_steps"] == 2
    base = json.loads((tmp_path / "knobs" / "trials" / "pdms-s0" / "trial.json").read_text())["key"]
    assert base["rl"]["lr"] == rl.lr and base["rl"]["grpo"]["train_steps"] == 0
    assert json.loads((tmp_path / "knobs" / "sweep.json").read_text())["vary"] == ["", "grpo.train_steps=2, lr=2e-4"]


def test_table_stats_against_one_row():
    from coworld_rl.workflows import stats

    def runs(level):
        return [
            [{"scene_id": f"s{i}", "scenario": "x", "variant": "y", "pdms": level + 0.01 * (i % 3)} for i in range(30)]
            for _ in range(2)
        ]

    st = stats.table_stats(
        {"default": runs(0.5), "a": runs(0.6), "b": runs(0.5)}, metrics=("pdms",), reps=200, against="default"
    )
    assert [(p["a"], p["b"]) for p in st["pairs"]] == [("default", "a"), ("default", "b")]
    assert st["pairs"][0]["outside"] and abs(st["pairs"][0]["diff"] - 0.1) < 1e-9 and not st["pairs"][1]["outside"]
    above = stats.table_stats(
        {"start": runs(0.4), "default": runs(0.5), "a": runs(0.6)}, metrics=("pdms",), reps=200, against="default"
    )
    assert [(p["a"], p["b"]) for p in above["pairs"]] == [("start", "default"), ("default", "a")]
    assert above["pairs"][0]["diff"] > 0
    with pytest.raises(ValueError, match="not a row"):
        stats.table_stats({"a": runs(0.5)}, metrics=("pdms",), against="z")


def test_sweep_cli_takes_from():
    from coworld_rl.config import cli
    from coworld_rl.workflows import sweep

    args = ["--rewards", "pdms,ep-heavy", "--seeds", "3", "--start", "runs/x/stage3", "--rl.iterations", "5"]
    cfg = cli(sweep.PRESETS, args)
    assert cfg.variants() == ["pdms", "ep-heavy"] and cfg.start.name == "stage3" and cfg.rl.iterations == 5


def test_ablate_steps_trains_seeds_and_scores_each_step_count(fake_stage3, capsys):
    from coworld_rl.workflows import ablate

    tmp_path, data = fake_stage3
    cfg = ablate.AblateConfig(
        table="steps",
        seeds=2,
        data=data,
        out=tmp_path / "abl",
        teachers=tmp_path / "teachers",
        stage2=tmp_path / "stage2",
        stage3_steps=2,
        denoise_steps="2,4",
        bootstrap=200,
    )
    st = ablate.run(cfg)
    assert list(st["rows"]) == ["Step = 2", "Step = 4"] and st["rows"]["Step = 4"]["pdms"]["n_seeds"] == 2
    text = (tmp_path / "abl" / "steps.md").read_text()
    from coworld_rl.workflows.trials import has_split

    assert "Step = 4 vs Step = 2: PDMS" in text and "| Step = 10 |" in text
    assert ("Chosen on `val`" if has_split(data, "val") else "No `val` split") in text
    assert (tmp_path / "abl" / "plots" / "steps.png").is_file()
    # the second seed reused the first one's frozen-feature cache (hard links)
    f0, f1 = (tmp_path / "abl" / "stage3" / f"base-s{s}" / "stage3" / "features" / "train.safetensors" for s in (0, 1))
    assert f0.stat().st_ino == f1.stat().st_ino


def test_seed_spread_reports_both_spreads_and_the_papers_in_pdms_points():
    from coworld_rl.workflows import ablate

    def run(p):
        return [{"pdms": p}, {"pdms": p}]

    # rows = inference seeds, each with one run per training seed (two trained models)
    rows = {"inference seed 42": [run(0.60), run(0.70)], "inference seed 1": [run(0.62), run(0.72)]}
    text = ablate.seed_spread(rows)
    assert "seed 0: 1.414, seed 1: 1.414" in text  # std of (60, 62) and (70, 72), x100
    assert "over training seeds (mean over inference seeds): 7.071" in text
    assert "Paper: 0.013 over its six inference seeds" in text


def test_frozen_features_are_computed_once_per_weights_and_scene(monkeypatch):
    from test_stage3 import FakeTeachers, FakeVLM

    from coworld_rl.data import collate
    from coworld_rl.models import hmef as H
    from coworld_rl.testing import synthetic_scenes
    from coworld_rl.types import observe

    H.clear_feature_memo()
    vlm, teachers = FakeVLM.from_checkpoint(None), FakeTeachers()
    calls = []
    orig = vlm.expert_tokens
    monkeypatch.setattr(vlm, "expert_tokens", lambda b: calls.append(len(b)) or orig(b))
    scenes = synthetic_scenes(6, seed=3)
    first = H.compute_features_for(scenes, vlm, teachers, 4, "cpu")
    assert calls == [4, 2]
    again = H.compute_features_for(scenes[::-1], vlm, teachers, 4, "cpu")  # all from the memo, in the asked order
    assert calls == [4, 2]
    torch.testing.assert_close(again.dyn, first.dyn.flip(0))
    planner = H.HMEFPlanner(
        H.HMEF(H.HMEFConfig(d_model=32, n_heads=4, n_layers=1, expert_layers=1, n_latents=2), H.input_dims(first)),
        FakeVLM.from_checkpoint(None),
        FakeTeachers(),
    )
    got = planner.features(collate(observe(scenes[:3])))  # a second copy of the same weights: same key
    torch.testing.assert_close(got.traj, first.traj[:3])
    assert calls == [4, 2]
    other = [s.replace(velocity=s.velocity + 1.0) for s in synthetic_scenes(2, seed=3)]  # same ids, other content
    H.compute_features_for(other, vlm, teachers, 4, "cpu")
    assert calls == [4, 2, 2]
    H.clear_feature_memo()


def test_paired_seeds_remove_the_shared_seed_spread():
    from coworld_rl.workflows.stats import diff_stats

    rng = np.random.default_rng(1)
    base = rng.uniform(0.4, 1.0, (1, 300)) + np.array([[0.0], [0.15]])  # two trained models, 15 points apart
    better = base + 0.02  # the same two models, a small gain on every scene
    assert not diff_stats(base, better, reps=500)["outside"]  # independent seeds: the model spread hides it
    assert diff_stats(base, better, reps=500, paired_seeds=True)["outside"]


@pytest.mark.parametrize("head,trial", [("ae", "all-ae"), ("ae-seq", "all-aeseq")])
def test_ablate_planner_has_the_papers_five_rows_with_the_action_expert(fake_stage3, monkeypatch, head, trial):
    """Table 5 on fakes: the Stage 2 trials are the fake Stage 2 (their training is Stage 2's own test),
    the VLM-only rows a stand-in planner; the three Stage 3 rows really train, the AE with
    --model.planner ae (or ae-seq, the uncompressed one, with --action-expert ae-seq)."""
    import torch

    from coworld_rl.models.hmef import load_hmef
    from coworld_rl.workflows import ablate

    tmp_path, data = fake_stage3

    class Straight:
        def plan(self, batch):
            traj = torch.zeros(batch.history.shape[0], 8, 3)
            traj[..., 0] = torch.arange(1, 9) * 5.0
            return traj

    monkeypatch.setattr(ablate, "stage2_trial", lambda cfg, experts, seed: tmp_path / "stage2")
    monkeypatch.setattr(ablate, "_vlm", lambda cfg, run: Straight)
    cfg = ablate.AblateConfig(
        table="planner",
        seeds=1,
        data=data,
        out=tmp_path / "abl",
        teachers=tmp_path / "teachers",
        stage3_steps=2,
        bootstrap=100,
        select_on="",
        action_expert=head,
    )
    st = ablate.run(cfg)
    assert (
        list(st["rows"])
        == list(ablate.PAPER["planner"])
        == [
            "EgoT only / VLM only",
            "Full experts / VLM only",
            "Full experts / VLM+AE",
            "EgoT only / VLM+HMEF",
            "Full experts / VLM+HMEF",
        ]
    )
    root = tmp_path / "abl" / "stage3"
    ae, _ = load_hmef(root / f"{trial}-s0" / "stage3")
    hmef, _ = load_hmef(root / "all-s0" / "stage3")
    assert ae.cfg.planner == head and ae.experts == ("ae",) and hmef.cfg.planner == "hmef" and len(hmef.experts) > 1
    # the action expert reused the HMEF trial's frozen features on the same Stage 2 (hard link)
    f_ae, f_hmef = (root / n / "stage3" / "features" / "train.safetensors" for n in (f"{trial}-s0", "all-s0"))
    assert f_ae.stat().st_ino == f_hmef.stat().st_ino
    assert "| Full experts / VLM+AE | 1 |" in (tmp_path / "abl" / "planner.md").read_text()
