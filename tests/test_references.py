"""The reference methods a learned policy must beat: the safe-bin rule, ``NAME+FILTER``, and
putting another filter behind a loaded policy."""

from __future__ import annotations

import pytest
import torch
from storm_airspace import AirspaceConfig, obs_layout
from tensordict import TensorDict

from torchrl_maf import keys
from torchrl_maf.envs import StormAirspaceEnv
from torchrl_maf.evaluation import evaluate
from torchrl_maf.evaluation.cli import main as evaluate_main
from torchrl_maf.evaluation.labels import method_label
from torchrl_maf.evaluation.methods import resolve_method, split_filter
from torchrl_maf.filters import ProjectionFilter
from torchrl_maf.planners import SafeBinPolicy, safe_bin_target
from torchrl_maf.policies import load_pretrained_policy, with_filter

U, X, D = 0.0, 0.5, 1.0  # unsafe, undesired, desired


def _mask(*safe_bins, value=X):
    m = torch.zeros(1, 12)
    for b in safe_bins:
        m[0, b] = value
    return m


@pytest.mark.parametrize(
    ("safe", "heading", "exit_bearing", "want"),
    [
        ((0,), 0.0, 10.0, 10.0),  # the exit bearing's bin is safe: fly the bearing itself
        ((11,), 0.0, 10.0, 345.0),  # only bin 11: its centre
        ((3, 9), 0.0, 180.0, 105.0),  # 3 (105 deg) is 75 off the bearing, 9 (285 deg) 105
        ((2, 10), 0.0, 0.0, 315.0),  # 315 is 45 deg off the bearing, 75 is 75
        ((2, 9), 60.0, 0.0, 75.0),  # a tie at 75 deg each way: the smaller turn (15) wins
        ((2, 9), 300.0, 0.0, 285.0),  # the same tie seen from heading 300: bin 9
        ((4, 7), 180.0, 0.0, 135.0),  # a tie and equal turns (45 each): the lower bin
        ((), 90.0, 200.0, 200.0),  # no safe bin: the exit bearing (the filter decides)
    ],
)
def test_safe_bin_target_on_hand_made_masks(safe, heading, exit_bearing, want):
    got = safe_bin_target(_mask(*safe), torch.tensor([heading]), torch.tensor([exit_bearing]))
    assert got.item() == pytest.approx(want)


def test_desired_and_undesired_bins_are_both_safe():
    m = _mask(5, value=D)
    m[0, 7] = X
    got = safe_bin_target(m, torch.tensor([0.0]), torch.tensor([200.0]))
    assert got.item() == pytest.approx(225.0)  # bin 7 (225) is 25 deg off, bin 5 (165) 35


def _td(cfg, heading_deg, exit_bearing_deg, mask):
    lay = obs_layout(cfg)
    n = lay["active"].stop
    obs = torch.zeros(1, 1, n)
    h, rel = (
        torch.deg2rad(torch.tensor(heading_deg)),
        torch.deg2rad(torch.tensor(exit_bearing_deg - heading_deg)),
    )
    obs[..., lay["heading"]] = torch.stack([h.sin(), h.cos()])
    obs[..., lay["exit_bearing_rel"]] = torch.stack([rel.sin(), rel.cos()])
    agents = TensorDict({"observation": obs, "action_mask": mask[None]}, batch_size=(1, 1))
    return TensorDict({keys.GROUP: agents}, batch_size=(1,))


def test_safe_bin_policy_turns_at_most_max_turn_toward_its_target():
    cfg = AirspaceConfig()
    pol = SafeBinPolicy(config=cfg)
    # target 105 deg from heading 0: a full right turn
    a = pol(_td(cfg, 0.0, 180.0, _mask(3, 9)))[keys.ACTION]
    assert a.shape == (1, 1, 1) and a.item() == pytest.approx(1.0)
    # target 345 from heading 0: 15 deg left = -0.5 of a 30 deg turn
    a = pol(_td(cfg, 0.0, 10.0, _mask(11)))[keys.ACTION]
    assert a.item() == pytest.approx(-0.5, abs=1e-5)


def test_split_filter_and_its_one_line_errors():
    assert split_filter("straight+maf") == ("straight", "maf")
    assert split_filter("policy:iddpg_maf+projection") == ("policy:iddpg_maf", "projection")
    assert split_filter("mvp") == ("mvp", None)
    with pytest.raises(ValueError, match=r"unknown filter 'bogus'.*'maf'") as err:
        resolve_method("straight+bogus")
    assert len(str(err.value).splitlines()) == 1
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        resolve_method("nope+maf")
    with pytest.raises(ValueError, match="no method before"):
        resolve_method("+maf")


def test_a_method_behind_a_filter_flies_filtered_actions():
    env = StormAirspaceEnv(preset="paper-n4", num_envs=3, seed=1)
    pol = resolve_method("safe-bin+projection")(env)
    td = pol(env.reset())
    raw, act = td[keys.ACTION_RAW], td[keys.ACTION]
    assert raw.shape == act.shape == (3, 4, 1)
    assert isinstance(pol[1], ProjectionFilter)
    res = evaluate(resolve_method("safe-bin+maf"), preset="paper-n4", n_runs=3, seed=5)
    assert res.method == "safe-bin+maf"
    assert method_label("safe-bin+maf") == "Safe-bin rule + MAF-Net"
    assert method_label("mvp+projection") == "MVP + projection"


def test_with_filter_swaps_a_loaded_policys_filter():
    policy = load_pretrained_policy("iddpg_maf")
    swapped = with_filter(policy, "projection")
    assert swapped[0] is policy.actor and isinstance(swapped[1], ProjectionFilter)
    assert swapped.filter_name == "projection"
    env = StormAirspaceEnv(preset="paper-n4", num_envs=2, seed=0)
    td = env.reset()
    a, b = policy(td.clone()), swapped(td.clone())
    # the same actor: the raw actions agree, only the filter differs
    assert torch.equal(a[keys.ACTION_RAW], b[keys.ACTION_RAW])
    # the input check of the loaded policy goes with it
    bad = td.clone()
    bad[keys.OBSERVATION] = bad[keys.OBSERVATION][..., :-1].contiguous()
    with pytest.raises(ValueError):
        swapped(bad)


def test_evaluate_cli_flies_a_shipped_policy_behind_another_filter(tmp_path):
    rc = evaluate_main(
        ["--methods", "policy:iddpg_maf+projection,safe-bin+maf", "--presets", "paper-n4"]
        + ["--runs", "2", "--out", str(tmp_path)]
    )
    assert rc == 0
    names = sorted(p.name for p in tmp_path.glob("*.json"))
    assert len(names) == 2 and any("projection" in n for n in names), names


def test_paired_difference_over_runs():
    from dataclasses import replace

    from torchrl_maf.evaluation import paired_difference, per_run_rates

    base = evaluate(resolve_method("straight"), preset="paper-n4", n_runs=4, seed=2)
    assert len(base.extra["outcomes"]) == 4 and all(len(r) == 4 for r in base.extra["outcomes"])
    a = replace(base, extra={"outcomes": ["1111", "1111", "1111", "1111"]})
    b = replace(base, extra={"outcomes": ["1112", "1155", "1111", "2222"]})
    assert per_run_rates(b).tolist() == [0.75, 0.5, 1.0, 0.0]
    assert per_run_rates(b, "total_los").tolist() == [0.25, 0.0, 0.0, 1.0]
    d = paired_difference(a, b, n_boot=2000)
    assert d["diff"] == pytest.approx(1.0 - 2.25 / 4) and d["n_runs"] == 4
    assert d["ci_low"] <= d["diff"] <= d["ci_high"]
    assert paired_difference(a, a)["ci_low"] == paired_difference(a, a)["ci_high"] == 0.0
    other = replace(b, seed=3)
    with pytest.raises(ValueError, match="did not fly the same runs"):
        paired_difference(a, other)
    with pytest.raises(ValueError, match="no per-run outcomes"):
        paired_difference(replace(a, extra={}), b)
