"""Cross-checks in BlueSky itself: straight flight, MVP at first detection, the driver.

These need ``bluesky-simulator`` (the ``bluesky`` extra; CI installs it). BlueSky is a
process-wide singleton, started once for the module in a temporary folder.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

pytest.importorskip(
    "bluesky",
    reason="bluesky-simulator is not installed (pip install 'torchrl-maf[bluesky]'): the "
    "BlueSky cross-checks need it",
)

from storm_airspace import FINAL_OUTCOMES, Outcome  # noqa: E402
from storm_airspace.bluesky import preset_scenarios  # noqa: E402

from torchrl_maf.bluesky.crosscheck import (  # noqa: E402
    HEAD_ON_M,
    mvp_crosscheck,
    our_mvp_heading,
    straight_crosscheck,
)
from torchrl_maf.bluesky.driver import (  # noqa: E402
    BlueSkyTraffic,
    FlatTraffic,
    fly_in_bluesky,
    start_bluesky,
)
from torchrl_maf.planners import mvp  # noqa: E402
from torchrl_maf.policies import load_pretrained_policy  # noqa: E402

# BlueSky's detector builds numpy matrices
pytestmark = pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")


@pytest.fixture(scope="module", autouse=True)
def bluesky(tmp_path_factory):
    bs = start_bluesky(workdir=tmp_path_factory.mktemp("bluesky"))
    assert bs.settings.prefer_compiled is False and bs.settings.performance_model == "perfbase"
    return bs


@pytest.fixture(scope="module")
def paper_n8():
    return preset_scenarios("paper-n8", 0, 20)


def test_traffic_starts_at_the_entries_and_flies_our_step(paper_n8):
    cfg, scs = paper_n8
    traffic = BlueSkyTraffic(scs[:3], cfg)
    pos0, hdg0, present0 = traffic.state()
    assert present0.any()
    for e, sc in enumerate(scs[:3]):
        now = sc.entry_step == 0
        np.testing.assert_array_equal(present0[e], now)
        np.testing.assert_allclose(pos0[e, now], sc.entry[now], atol=1e-6)
        d = sc.exit - sc.entry
        flat = np.arctan2(d[:, 0], d[:, 1])[now]
        np.testing.assert_allclose(
            (hdg0[e, now] - flat + np.pi) % (2 * np.pi) - np.pi, 0, atol=1e-3
        )
    traffic.step()
    pos1, _, present1 = traffic.state()
    both = present0 & present1
    step = np.hypot(*(pos1 - pos0)[both].T)
    # 399.996 kt TAS (299.90 kt CAS at FL200) for 12 s in BlueSky's 6371 km sphere
    assert np.abs(step - cfg.step_nm).max() < 2e-3 * cfg.step_nm
    entered = np.stack([sc.entry_step == 1 for sc in scs[:3]])
    np.testing.assert_array_equal(present1, present0 | entered)


def test_detection_needs_one_run_at_a_time(paper_n8):
    cfg, scs = paper_n8
    with pytest.raises(ValueError, match="one run at a time"):
        BlueSkyTraffic(scs[:2], cfg, asas="ON")
    with pytest.raises(ValueError, match="rmethh='SIDEWAYS'"):
        BlueSkyTraffic(scs[:1], cfg, rmethh="sideways")


def test_straight_flight_loses_separation_in_the_same_pairs(paper_n8):
    cfg, scs = paper_n8
    check = straight_crosscheck(scs, cfg)
    s = check.summary()
    assert s["los_pairs_both"] >= 30  # the check has losses to compare
    assert s["agreement"] >= 0.99, s
    assert s["first_step_diff_max"] <= 1, s
    # the pair rule is our simulator's: its own flags name the same aircraft
    assert s["sim_flags_agree"] == len(scs)
    assert s["max_position_gap_nm"] < 0.1


#: our MVP as BlueSky's, head-on guard included
_our_mvp_heading = functools.partial(our_mvp_heading, head_on_guard_nm=mvp.BLUESKY_HEAD_ON_NM)


def test_mvp_at_first_detection_commands_the_same_track(paper_n8):
    cfg, scs = paper_n8
    check = mvp_crosscheck(scs, cfg, _our_mvp_heading)
    s = check.summary()
    assert s["detections"] >= 15 and s["aircraft"] >= 30, s
    assert s["bluesky_turn_deg_max"] > 2.0  # real resolutions, not straight flight
    for r in check.rows:  # every aircraft, with BlueSky's 10 m head-on guard
        assert abs(r["diff_deg"]) <= 0.5, r


def test_mvp_head_on_guard_is_the_one_difference(paper_n8):
    # run 23 of paper-n8 seed 0 (the one docs/bluesky.md names): a near head-on pair whose
    # predicted miss distance (9.7 m) lies between our default guard (1e-3 NM, 1.85 m) and
    # BlueSky's
    assert mvp.BLUESKY_HEAD_ON_NM == pytest.approx(HEAD_ON_M / 1852.0)
    cfg, _ = paper_n8
    _, scs = preset_scenarios("paper-n8", 0, 24)
    check = mvp_crosscheck(scs[23:], cfg, _our_mvp_heading)
    guard = [r for r in check.rows if r["dcpa_m"] <= HEAD_ON_M]
    assert guard and max(abs(r["diff_deg"]) for r in check.rows) <= 0.5, check.rows
    # with our default guard our MVP turns that aircraft to the other side
    check = mvp_crosscheck(scs[23:], cfg, our_mvp_heading)  # our default guard
    guard = [r for r in check.rows if r["dcpa_m"] <= HEAD_ON_M]
    assert guard and max(abs(r["diff_deg"]) for r in guard) > 0.5


def test_the_shipped_policy_flies_in_bluesky(paper_n8):
    cfg, scs = paper_n8
    policy = load_pretrained_policy("iddpg_maf", config=cfg)
    flight = fly_in_bluesky(policy, scs[:5], cfg)
    o = flight.metrics["outcome"]
    assert o.shape == (5, 8) and set(np.unique(o)) <= {int(x) for x in FINAL_OUTCOMES}
    assert flight.sync_error_nm < 0.01  # the shadow's step ends within 0.01 NM of BlueSky's
    assert flight.turn_error_deg < 0.5  # BlueSky flies the commanded turns
    assert (o == Outcome.REACHED).mean() > 0.8
    # the same runs in our own kinematics: most aircraft end the same way
    flat = fly_in_bluesky(policy, scs[:5], cfg, traffic=FlatTraffic(scs[:5], cfg))
    assert flat.sync_error_nm < 1e-9 and math.isclose(flat.turn_error_deg, 0.0, abs_tol=1e-6)
    assert (o == flat.metrics["outcome"]).mean() >= 0.9


def test_fly_bluesky_command_writes_both_simulators_rates(tmp_path, capsys):
    from torchrl_maf.cli import main

    out = tmp_path / "fly.json"
    rc = main(["fly-bluesky", "--methods", "straight", "--runs", "2", "--out", str(out)])
    assert rc == 0
    import json

    r = json.loads(out.read_text())["methods"]["straight"]
    assert r["aircraft_runs"] == 16 and r["same_outcome"] >= 15
    assert r["ours"]["aircraft_los"]["count"] > 0  # straight flight loses separation
    assert "straight" in capsys.readouterr().out
