"""SB3 baseline resume: optimiser states, SAC's entropy coefficient and replay buffer, and the
episode log come back from the checkpoint (tensors only, no pickle)."""

from __future__ import annotations

import pytest
import torch

from coworld_rl.checkpoint import load_checkpoint


def _adam_steps(state: dict, name: str) -> int:
    return int(max(float(s["step"]) for s in state["optimizers"][name]["state"].values()))


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_sb3_resume_restores_optimiser_and_replay_buffer(tmp_path, algo):
    from coworld_rl.baselines import sb3

    kw = dict(
        algo=algo,
        out=tmp_path,
        n_steps=8,
        batch_size=8,
        hidden=8,
        families=("highway",),
        horizon_s=1.0,
        ckpt_every=1000,
        progress=False,
    )
    first = 12 if algo == "sac" else 8
    ckpt = sb3.train(sb3.SB3Config(steps=first, **kw))
    ck1 = load_checkpoint(ckpt, stage="sb3")
    s1 = ck1.trainer_state()
    opt = "actor.optimizer" if algo == "sac" else "policy.optimizer"
    assert s1 is not None and s1["optimizers"][opt]["state"], "the optimiser state is saved"
    steps1 = _adam_steps(s1, opt)
    assert steps1 > 0
    if algo == "sac":
        assert s1["replay"]["pos"] == first and s1["replay"]["arrays"]["actions"].shape[0] == first
        assert set(s1["tensors"]) == {"log_ent_coef"}

    # restore into a freshly built model: the same optimiser moments, ent coef and buffer
    model = sb3.build_model(sb3.SB3Config(steps=first, **kw))
    model.policy.load_state_dict(ck1.state_dict)
    episodes = sb3.restore_training_state(model, s1, ckpt)
    assert episodes == s1["episodes"]
    got = model.get_parameters()[opt]["state"]
    for i, st in s1["optimizers"][opt]["state"].items():
        torch.testing.assert_close(got[i]["exp_avg"], st["exp_avg"])
    if algo == "sac":
        torch.testing.assert_close(model.log_ent_coef.detach(), s1["tensors"]["log_ent_coef"])
        assert model.replay_buffer.pos == first
        torch.testing.assert_close(
            torch.from_numpy(model.replay_buffer.actions[:first]), s1["replay"]["arrays"]["actions"]
        )

    # a resumed run continues the optimiser (its step count goes on) and, for SAC, fills the same buffer
    more = 4 if algo == "sac" else 8
    sb3.train(sb3.SB3Config(steps=first + more, resume=True, **kw))
    s2 = load_checkpoint(ckpt, stage="sb3").trainer_state()
    if algo == "sac":
        assert _adam_steps(s2, opt) == steps1 + more  # one gradient step per env step past learning_starts
        assert s2["replay"]["pos"] == first + more
        torch.testing.assert_close(s2["replay"]["arrays"]["actions"][:first], s1["replay"]["arrays"]["actions"])
    else:
        assert _adam_steps(s2, opt) > steps1
    assert s2["episodes"][: len(s1["episodes"])] == s1["episodes"]
