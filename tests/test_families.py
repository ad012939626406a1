"""Scenario families (paper / stress), the Eq. 4 storm test, per-episode rates, --set parsing."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from storm_airspace import (
    PAPER_FAMILY,
    PRESETS,
    SCENARIO_FAMILIES,
    STRESS_FAMILY,
    AirspaceConfig,
    AirspaceSim,
    Preset,
    Scenario,
    config_family,
    parse_overrides,
    preset_config,
)

from torchrl_maf.evaluation import EvaluationResult, episode_outcomes, evaluate
from torchrl_maf.evaluation.report import render_report

SETTINGS = ["n4", "n6", "n8", "scale-200", "scale-300", "scale-400", "scale-500", "scale-600"]


@pytest.mark.parametrize("setting", SETTINGS)
def test_presets_of_both_families_differ_only_in_the_unstated_choices(setting):
    paper, stress = preset_config(_name("paper", setting)), preset_config(_name("stress", setting))
    for k, v in PAPER_FAMILY.items():
        assert getattr(paper, k) == v, k
    for k, v in STRESS_FAMILY.items():
        assert getattr(stress, k) == v, k
    same = {f.name for f in dataclasses.fields(AirspaceConfig)} - set(PAPER_FAMILY)
    assert {k: getattr(paper, k) for k in same} == {k: getattr(stress, k) for k in same}
    assert (config_family(paper), config_family(stress)) == ("paper", "stress")


def _name(family: str, setting: str) -> str:
    if family == "paper":
        return f"paper-{setting}" if setting.startswith("n") else setting
    return f"stress-{setting}"


def test_documented_family_values_and_paper_numbers():
    # docs/environment.md, "Presets and scenario families"
    assert PAPER_FAMILY == dict(
        storm_on_route_fraction=0.0,
        route_length_frac=(0.3, 0.5),
        time_budget=2.0,
        storm_test="circle",
    )
    assert STRESS_FAMILY["time_budget"] is None and STRESS_FAMILY["storm_test"] == "ellipse"
    c = preset_config("paper-n8")
    # what the paper states (line 241): 200 NM, 400 kt, 12 s, 150 steps, 5 NM, 10-25 NM, 50-90 kt
    assert (c.size_nm, c.speed_kt, c.dt_s, c.episode_steps, c.separation_nm) == (
        (200.0, 200.0),
        400.0,
        12.0,
        150,
        5.0,
    )
    assert c.storm_semi_major_nm == (10.0, 25.0) and c.storm_speed_kt == (50.0, 90.0)
    assert preset_config("scale-600").n_aircraft == 45


def test_every_preset_carries_a_known_family_that_its_config_flies():
    # the paper's Tables 2 and 3 in both readings are shipped; more presets may be added
    assert {_name(f, s) for f in ("paper", "stress") for s in SETTINGS} <= set(PRESETS)
    for name, preset in PRESETS.items():
        assert preset.family in SCENARIO_FAMILIES, name
        assert config_family(preset_config(name)) == preset.family, name
    assert {p.family for p in PRESETS.values()} == {"paper", "stress"}


def test_a_preset_registered_at_run_time_has_its_family():
    PRESETS["paper-n10"] = Preset("paper", {"n_aircraft": 10})
    try:
        assert PRESETS["paper-n10"].family == "paper"
        cfg = preset_config("paper-n10", n_storms=2)
        assert (cfg.n_aircraft, cfg.n_storms, config_family(cfg)) == (10, 2, "paper")
    finally:
        PRESETS.pop("paper-n10")


@pytest.mark.parametrize(
    "family, settings, word",
    [
        ("paperish", {}, "paperish"),  # an unknown family
        ("paper", {"n_aircrafts": 10}, "n_aircrafts"),  # an unknown field
        ("paper", {"storm_test": "ellipse"}, "storm_test"),  # the family's own choice
    ],
)
def test_a_preset_that_cannot_be_what_it_says_is_refused(family, settings, word):
    with pytest.raises(ValueError, match=word) as err:
        Preset(family, settings)
    assert "\n" not in str(err.value)


def test_paper_family_leaves_every_aircraft_its_time_budget():
    cfg = preset_config("paper-n8")
    sim = AirspaceSim(cfg, num_envs=200, seed=4)
    sim.reset()
    fly = (sim.straight_nm - cfg.exit_radius_nm) / cfg.step_nm
    slack = (cfg.episode_steps - sim.entry_step) / fly
    # in-trail spacing at shared entries may move a few aircraft a little later
    assert np.mean(slack >= cfg.time_budget - 1e-9) > 0.97
    assert slack.min() > 1.5
    assert sim.straight_nm.max() <= 0.5 * 200 + 1e-6


@pytest.mark.parametrize(
    "bad, field",
    [
        ({"time_budget": 3.0}, "time_budget"),  # the longest route cannot fly 3x in the cap
        ({"time_budget": None, "route_length_frac": (0.3, 0.9)}, "route_length_frac"),
        ({"storm_test": "square"}, "storm_test"),
    ],
)
def test_family_settings_the_cap_cannot_honour_are_rejected(bad, field):
    with pytest.raises(ValueError, match=field):
        preset_config("paper-n8", **bad)


def test_unknown_preset_names_the_families():
    with pytest.raises(ValueError, match="families: \\['paper', 'stress'\\]"):
        preset_config("paperish-n8")


def _one_storm(test: str, point: tuple[float, float]) -> int:
    """Outcome of an aircraft entering at ``point`` beside a still storm at (100, 100) whose
    major axis (20 NM) points north and minor axis (8 NM) east; 5 NM buffer."""
    sc = Scenario.from_dict(
        {
            "size_nm": [200, 200],
            "aircraft": [{"entry": list(point), "exit": [point[0], 195.0], "entry_step": 0}],
            "storms": [
                {
                    "center": [100.0, 100.0],
                    "velocity_kt": [0.0, 0.0],
                    "semi_major_nm": 20.0,
                    "semi_minor_nm": 8.0,
                    "angle_deg": 0.0,
                }
            ],
        }
    )
    cfg = AirspaceConfig(storm_test=test, mask_boundary=False)
    sim = AirspaceSim(cfg, num_envs=1, scenario=sc)
    sim.reset()
    sim.step(np.zeros((1, 1)))
    return int(sim.outcome[0, 0])


@pytest.mark.parametrize(
    "point, ellipse, circle",
    [
        # east of the centre at 16 NM: 8 NM from the ellipse (> 5), 4 NM inside the circle
        # of radius 20 + 5 (Eq. 4): a storm LOS only under the circle test
        ((116.0, 100.0), False, True),
        # south of the centre at 23 NM: 3 NM from the ellipse's tip, inside both
        ((100.0, 77.0), True, True),
        # east at 27 NM: outside both (the ellipse lies inside its major-radius circle, so no
        # point is in the ellipse test's zone but outside the circle's)
        ((127.0, 100.0), False, False),
    ],
)
def test_eq4_circle_test_against_the_ellipse_test(point, ellipse, circle):
    from storm_airspace import STORM_LOS

    assert (_one_storm("ellipse", point) == STORM_LOS) is ellipse
    assert (_one_storm("circle", point) == STORM_LOS) is circle


def test_circle_test_masks_at_least_what_the_ellipse_test_masks():
    # the same scenarios: every heading unsafe for an ellipse cell is unsafe for its circle
    cfg = preset_config("paper-n8", storm_test="ellipse")
    sim = AirspaceSim(cfg, num_envs=32, seed=11)
    sim.reset()
    for _ in range(30):
        sim.step(np.zeros((32, 8)))
    masks = {"ellipse": sim.action_mask()}
    # the same state with circle cells, as a circle-test simulator loads them
    sim.cfg, sim.s_b = cfg.replace(storm_test="circle"), sim.s_a.copy()
    masks["circle"] = sim.action_mask()
    assert np.all((masks["ellipse"] == 0) <= (masks["circle"] == 0))
    assert (masks["circle"] == 0).sum() > (masks["ellipse"] == 0).sum()


def test_per_episode_rates_on_hand_made_outcomes():
    # runs: all reached; one aircraft LOS pair; a storm LOS and a timeout; all reached
    o = np.array([[1, 1, 1], [1, 2, 2], [3, 1, 5], [1, 1, 1]])
    assert episode_outcomes(o) == {
        "all_reached": 2,
        "any_aircraft_los": 1,
        "any_storm_los": 1,
        "any_los": 2,
    }
    with pytest.raises(ValueError, match="runs, aircraft"):
        episode_outcomes(o.reshape(-1))


def test_results_carry_per_episode_rates_and_reject_tampered_ones(tmp_path):
    from torchrl_maf.planners import StraightLinePolicy

    res = evaluate(
        lambda env: StraightLinePolicy(config=env.config), preset="paper-n4", n_runs=6, seed=3
    )
    ec, er = res.episode_counts, res.episode_rates
    assert set(ec) == {"all_reached", "any_aircraft_los", "any_storm_los", "any_los"}
    assert er["any_los"]["rate"] == ec["any_los"] / 6
    assert er["any_los"]["ci_low"] <= er["any_los"]["rate"] <= er["any_los"]["ci_high"]
    # an episode fails when any aircraft does: per-episode LOS is at least per-aircraft LOS
    assert er["any_los"]["rate"] >= res.rate("total_los")
    path = res.save(tmp_path / "r.json")
    back = EvaluationResult.load(path)
    assert back.episode_counts == ec
    assert "episodes:" in back.summary()
    assert "Episodes (all reached" in render_report([back])
    d = json.loads(path.read_text())
    d["episode_rates"]["all_reached"]["rate"] = 0.99
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="episode_rates\\['all_reached'\\]"):
        EvaluationResult.load(path)


def test_report_labels_old_results_by_the_family_they_flew():
    # a result written when paper-n8 meant the stress family stores the stress config
    from torchrl_maf.planners import StraightLinePolicy

    new = evaluate(
        lambda env: StraightLinePolicy(config=env.config), preset="paper-n4", n_runs=2, seed=0
    )
    old = evaluate(
        lambda env: StraightLinePolicy(config=env.config), preset="stress-n4", n_runs=2, seed=0
    )
    old.preset = "paper-n4"  # its name at the time
    text = render_report([new, old])
    assert "aircraft (paper family)" in text and "aircraft (stress family)" in text


def test_set_overrides_parse_by_field_type():
    assert parse_overrides(["route_length_frac=0.3,0.5"]) == {"route_length_frac": (0.3, 0.5)}
    assert parse_overrides(["time_budget=none", "mask_boundary=false", "n_storms=4"]) == {
        "time_budget": None,
        "mask_boundary": False,
        "n_storms": 4,
    }
    for bad, word in [
        ("route_length_frac=0.3,x", "route_length_frac"),
        ("n_storms=1.5", "n_storms"),
        ("mask_boundary=yes", "mask_boundary"),
        ("route_lenght_frac=0.3,0.5", "route_lenght_frac"),
        ("sigma", "FIELD=VALUE"),
    ]:
        with pytest.raises(ValueError, match=word) as err:
            parse_overrides([bad])
        assert "\n" not in str(err.value)


def test_paper_family_never_enters_two_aircraft_on_top_of_each_other():
    from storm_airspace import generate_scenario

    cfg = preset_config("paper-n8")
    gap = int(np.ceil(2 * cfg.separation_nm / cfg.step_nm))
    rng = np.random.default_rng(0)
    pairs = 0
    for _ in range(100):
        sc = generate_scenario(cfg, rng)
        for i in range(cfg.n_aircraft):
            for j in range(i):
                if np.hypot(*(sc.entry[i] - sc.entry[j])) < 2 * cfg.separation_nm:
                    pairs += 1
                    assert abs(int(sc.entry_step[i]) - int(sc.entry_step[j])) >= gap
    assert pairs > 50  # shared entries do happen, so the spacing is exercised
