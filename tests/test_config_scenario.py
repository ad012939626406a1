"""AirspaceConfig validation, presets, and the scenario file format (YAML / JSON)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import scene, storm
from storm_airspace import (
    PRESETS,
    AirspaceConfig,
    AirspaceSim,
    Scenario,
    load_scenario,
    preset_config,
)
from storm_airspace.config import REMOVED_FIELDS

# ---------------------------------------------------------------------------- config

BAD_CONFIGS = [
    ("size_nm", (10.0, 10.0)),
    ("size_nm", "abc"),
    ("size_nm", (100.0, 100.0, 100.0)),
    ("size_nm", (math.nan, 100.0)),
    ("size_nm", ("a", "b")),
    ("n_aircraft", 0),
    ("n_aircraft", 2.5),
    ("n_aircraft", True),
    ("n_aircraft", "3"),
    ("speed_kt", -1.0),
    ("speed_kt", math.nan),
    ("speed_kt", "fast"),
    ("dt_s", 0.0),
    ("max_steps", 0),
    ("max_steps", 1.5),
    ("max_steps", True),
    ("max_turn_deg", 0.0),
    ("max_turn_deg", 200.0),
    ("max_turn_deg", "x"),
    ("separation_nm", 0.0),
    ("separation_nm", math.inf),
    ("storm_buffer_nm", -1.0),
    ("storm_buffer_nm", math.nan),
    ("n_storms", -1),
    ("n_storms", 1.5),
    ("storm_semi_major_nm", (30.0, 10.0)),
    ("storm_semi_major_nm", (0.01, 1.0)),
    ("storm_semi_major_nm", (10.0,)),
    ("storm_axis_ratio", (0.5, 1.5)),
    ("storm_speed_kt", (-1.0, 5.0)),
    ("storm_update_steps", 0),
    ("n_probes", 3),
    ("n_probes", 4.0),
    ("probe_range_nm", 0.0),
    ("mask_samples_per_bin", 0),
    ("mask_margin_nm", -1.0),
    ("mask_margin_nm", math.nan),
    ("desired_buffer_deg", 200.0),
    ("desired_buffer_deg", -1.0),
    ("sigma", -0.1),
    ("sigma", math.inf),
    ("entry_spread_steps", -1),
    ("entry_spread_steps", 200),  # not below the 150-step cap
    ("entry_spread_steps", True),
    ("exit_radius_nm", 0.0),
    ("route_length_frac", (0.01, 0.5)),
    ("route_length_frac", (0.5, 0.4)),
    ("route_length_frac", (0.9, 1.4)),  # 280 NM cannot be flown in the steps left
    ("conflict_fraction", 1.5),
    ("conflict_fraction", "x"),
    ("storm_on_route_fraction", -0.1),
    ("n_obs_storms", -1),
    ("n_obs_aircraft", 1.5),
    ("reward_weights", (1.0, 2.0, 3.0)),
    ("reward_weights", (math.nan, 0.0, 0.0, 0.0, 0.0)),
    ("terminate_on_violation", "yes"),
    ("terminate_on_violation", 1),
    ("time_budget", 0.9),
    ("time_budget", math.inf),
    ("time_budget", True),
    ("time_budget", "1.5"),
    # magnitudes that never end an episode or make the simulation non-finite
    ("size_nm", (1e7, 1e7)),
    ("size_nm", (200.0, 1e300)),
    ("max_steps", 10**7),
    ("speed_kt", 1e300),
    ("dt_s", 1e300),
    ("separation_nm", 1e300),
    ("storm_buffer_nm", 1e300),
    ("storm_semi_major_nm", (10.0, 1e300)),
    ("storm_speed_kt", (0.0, 1e300)),
    ("probe_range_nm", 1e300),
    ("probe_range_nm", 1e-300),
    ("mask_margin_nm", 1e300),
    ("mask_boundary_nm", 1e300),
    ("sigma", 1e300),
    ("exit_radius_nm", 1e300),
    ("reward_weights", (-0.5, -1.0, -1e300, -8.0, 10.0)),
]


@pytest.mark.parametrize("field,value", BAD_CONFIGS, ids=[f"{f}={v!r}" for f, v in BAD_CONFIGS])
def test_bad_config_raises_value_error_naming_field(field, value):
    with pytest.raises(ValueError) as err:
        AirspaceConfig(**{field: value})
    msg = str(err.value)
    # the field that carries the blame; route length is also blamed for a too-late entry
    assert field in msg or (field == "entry_spread_steps" and "route_length_frac" in msg), msg


@pytest.mark.parametrize(
    "field,value,allowed",
    [
        ("size_nm", (1e7, 1e7), "[20, 5000] NM"),
        ("max_steps", 7_500_000, "[1, 10000]"),
        ("speed_kt", 1e300, "at most 2000 kt"),
        ("probe_range_nm", 0.5, "[1, 5000] NM"),
    ],
)
def test_bound_errors_name_the_allowed_range(field, value, allowed):
    with pytest.raises(ValueError) as err:
        AirspaceConfig(**{field: value})
    assert field in str(err.value) and allowed in str(err.value), str(err.value)


def test_stored_configs_with_removed_fields_load_only_at_their_no_op_values():
    # obs_action_mask and mask_storm_lookahead_nm were removed in 0.2.0; dicts stored
    # before (policy files' env_config, result JSONs' config) hold them at False / None
    stored = dict(AirspaceConfig(n_aircraft=3).to_dict(), obs_action_mask=False)
    stored["mask_storm_lookahead_nm"] = None
    assert set(REMOVED_FIELDS) == {"obs_action_mask", "mask_storm_lookahead_nm"}
    assert not set(REMOVED_FIELDS) & set(AirspaceConfig().to_dict())
    assert AirspaceConfig.from_dict(stored) == AirspaceConfig(n_aircraft=3)
    assert AirspaceConfig().replace(obs_action_mask=False) == AirspaceConfig()
    for name, value in (("obs_action_mask", True), ("obs_action_mask", 0),
                        ("mask_storm_lookahead_nm", 10.0)):  # fmt: skip
        with pytest.raises(
            ValueError, match=rf"AirspaceConfig\.{name}=.*removed in version 0\.2\.0"
        ):
            AirspaceConfig.from_dict({**stored, name: value})
    # the shipped policies' and committed results' stored configs still load
    from torchrl_maf.evaluation import EvaluationResult
    from torchrl_maf.policies import POLICY_DIR, load_policy

    policy = load_policy(POLICY_DIR / "iddpg.pt")
    assert policy.env_config["obs_action_mask"] is False
    AirspaceConfig.from_dict(policy.env_config)
    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "paper"
    res = EvaluationResult.load(root / "straight__paper-n8__sigma0.json")
    assert res.config["mask_storm_lookahead_nm"] is None


def _finite_flight(cfg, scenario=None, steps=4):
    sim = AirspaceSim(cfg, num_envs=2, scenario=scenario, seed=0)
    sim.reset()
    for _ in range(steps):
        for name, v in sim.observe().items():
            if v.dtype.kind == "f":
                assert np.isfinite(v).all(), name
        reward, _ = sim.step(np.ones((2, sim.N)))
        assert np.isfinite(reward.astype(np.float32)).all()


def test_the_simulation_stays_finite_at_the_bounds():
    # every size and speed at its largest allowed value, together
    cfg = AirspaceConfig(
        size_nm=(5000.0, 5000.0),
        speed_kt=2000.0,
        dt_s=3600.0,
        storm_speed_kt=(2000.0, 2000.0),
        storm_semi_major_nm=(5000.0, 5000.0),
        probe_range_nm=5000.0,
        separation_nm=5000.0,
        sigma=10.0,
        max_steps=10_000,
        entry_spread_steps=0,
        route_length_frac=(0.05, 1.4),
        reward_weights=(1e6, -1e6, -1e6, -1e6, 1e6),
    )
    _finite_flight(cfg)
    sc = Scenario.from_dict(
        {
            "size_nm": [5000, 5000],
            "aircraft": [
                {"entry": [0, 0], "exit": [5000, 5000], "entry_step": 9000},
                {"entry": [5000, 0], "exit": [0, 5000]},
            ],
            "storms": [
                {
                    "center": [50000, -50000],
                    "velocity_kt": [-2000, 2000],
                    "semi_major_nm": 5000,
                    "semi_minor_nm": 1e-3,
                    "angle_deg": -360,
                },
                {"center": [1, 1], "semi_major_nm": 1e-3, "semi_minor_nm": 1e-3},
            ],
        }
    )
    _finite_flight(AirspaceConfig(max_steps=10_000, speed_kt=2000.0, dt_s=3600.0), sc)


def test_time_budget_leaves_every_aircraft_that_much_time_and_is_off_by_default():
    from storm_airspace.scenario import generate_scenario

    def slack_ratio(cfg, seed):
        rng = np.random.default_rng(seed)
        out = []
        for _ in range(40):
            sc = generate_scenario(cfg, rng)
            fly = (np.hypot(*(sc.exit - sc.entry).T) - cfg.exit_radius_nm) / cfg.step_nm
            # the time an aircraft has (cap minus entry) over its straight flight time
            out.append((cfg.episode_steps - sc.entry_step) / fly)
        return np.concatenate(out)

    off = slack_ratio(AirspaceConfig(), 5)
    assert off.min() < 1.3  # the default family has late entries on long routes
    cfg = AirspaceConfig(time_budget=1.3)
    on = slack_ratio(cfg, 5)
    # routes too long for the budget enter at step 0; in-trail spacing may move a few later
    longest = cfg.episode_steps / (
        (cfg.route_length_frac[1] * max(cfg.size_nm) - cfg.exit_radius_nm) / cfg.step_nm
    )
    assert np.mean(on >= min(1.3, longest) - 1e-9) > 0.97
    assert on.mean() > off.mean()
    # entries still spread out
    rng = np.random.default_rng(0)
    steps = np.concatenate([generate_scenario(cfg, rng).entry_step for _ in range(20)])
    assert steps.max() > 20


def test_default_config_and_derived_values():
    cfg = AirspaceConfig()
    assert cfg.step_nm == pytest.approx(400 * 12 / 3600)
    assert cfg.episode_steps == 150
    assert cfg.bin_width_deg == 30.0
    assert AirspaceConfig(size_nm=(400.0, 400.0), entry_spread_steps=80).episode_steps == 300
    # yaml/hydra lists become tuples, so configs stay hashable and comparable
    assert AirspaceConfig(size_nm=[200, 200]) == AirspaceConfig()
    hash(AirspaceConfig(reward_weights=[-0.5, -1, -10, -8, 10]))


def test_replace_rejects_unknown_fields_and_lists_allowed():
    with pytest.raises(ValueError, match="n_aircrafts.*allowed"):
        AirspaceConfig().replace(n_aircrafts=3)
    assert AirspaceConfig.from_dict({"n_aircraft": 3}).n_aircraft == 3


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_builds_and_draws_scenarios(name):
    cfg = preset_config(name)
    sim = AirspaceSim(cfg, num_envs=2, seed=0)
    sim.reset()
    w, h = cfg.size_nm
    assert sim.pos.shape == (2, cfg.n_aircraft, 2)
    for p in (sim.entry, sim.exit):
        assert np.all((p >= -1e-9) & (p <= np.array([w, h]) + 1e-9))
    # routes within the configured straight length
    length = np.hypot(*(sim.exit - sim.entry).transpose(2, 0, 1))
    lo, hi = cfg.route_length_frac
    assert np.all(length >= lo * max(w, h) - 1e-6) and np.all(length <= hi * max(w, h) + 1e-6)
    # entry steps inside the episode (in-trail spacing may push some past the spread)
    assert np.all(sim.entry_step >= 0) and np.all(sim.entry_step < cfg.episode_steps)


def test_preset_table_sizes_and_unknown_preset():
    assert [preset_config(f"paper-n{n}").n_aircraft for n in (4, 6, 8)] == [4, 6, 8]
    assert preset_config("scale-600").size_nm == (600.0, 600.0)
    assert preset_config("scale-600").n_aircraft == 45
    assert preset_config("paper-n8", sigma=0.5).sigma == 0.5
    with pytest.raises(ValueError, match="paper-n9.*allowed"):
        preset_config("paper-n9")


# ---------------------------------------------------------------------------- scenarios


def _good() -> dict:
    return {
        "size_nm": [200, 150],
        "aircraft": [
            {"entry": [0, 50], "exit": [200, 100], "entry_step": 0},
            {"entry": [100, 0], "exit": [100, 150], "entry_step": 3},
        ],
        "storms": [
            {
                "center": [100, 75],
                "velocity_kt": [-60, 0],
                "semi_major_nm": 20,
                "semi_minor_nm": 12,
                "angle_deg": 30,
            }
        ],
    }


def test_scenario_round_trips_through_dict_yaml_and_json(tmp_path):
    sc = Scenario.from_dict(_good())
    assert (sc.n_aircraft, sc.n_storms) == (2, 1)
    again = Scenario.from_dict(sc.to_dict())
    for path in (tmp_path / "s.yaml", tmp_path / "s.json"):
        sc.save(path)
        loaded = load_scenario(path)
        for other in (again, loaded):
            assert other.size_nm == sc.size_nm
            np.testing.assert_array_equal(other.entry, sc.entry)
            np.testing.assert_array_equal(other.exit, sc.exit)
            np.testing.assert_array_equal(other.entry_step, sc.entry_step)
            np.testing.assert_array_equal(other.storm_velocity_kt, sc.storm_velocity_kt)
            np.testing.assert_array_equal(other.storm_angle_deg, sc.storm_angle_deg)


def test_scenario_sets_counts_and_size_of_the_config():
    sc = Scenario.from_dict(_good())
    sim = AirspaceSim(AirspaceConfig(), scenario=sc)
    assert (sim.N, sim.S, sim.cfg.size_nm) == (2, 1, (200.0, 150.0))
    sim.reset()
    # an aircraft enters at its entry point heading straight for its exit (compass radians)
    np.testing.assert_allclose(sim.pos[0, 0], [0, 50])
    assert sim.hdg[0, 1] == pytest.approx(0.0)  # due north
    assert sim.hdg[0, 0] == pytest.approx(math.atan2(200, 50))


def _edit(path, value):
    d = _good()
    node = d
    for k in path[:-1]:
        node = node[k]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


BAD_SCENARIOS = [
    (("aircraft", 1, "exit"), KeyError, "aircraft[1]"),
    (("storms", 0, "center"), KeyError, "storms[0]"),
    (("aircraft",), KeyError, "aircraft"),
    (("aircraft", 0, "entry"), [250, 50], "aircraft[0].entry"),
    (("aircraft", 1, "exit"), [100, -3], "aircraft[1].exit"),
    (("aircraft", 0, "entry"), [1, 2, 3], "aircraft[0].entry"),
    (("aircraft", 0, "entry"), "west", "aircraft[0].entry"),
    (("aircraft", 0, "exit"), [0, 50], "aircraft[0]"),  # entry and exit coincide
    (("aircraft", 1, "entry_step"), "3", "aircraft[1].entry_step"),
    (("aircraft", 1, "entry_step"), -1, "aircraft[1].entry_step"),
    (("storms", 0, "semi_major_nm"), "big", "storms[0].semi_major_nm"),
    (("storms", 0, "semi_minor_nm"), 30, "storms[0]"),  # exceeds the major axis
    (("storms", 0, "velocity_kt"), [1, None], "storms[0].velocity_kt"),
    (("storms", 0, "angle_deg"), math.nan, "storms[0].angle_deg"),
    (("size_nm",), [200, -1], "size_nm"),
    (("aircraft",), [], "aircraft"),
    (("storms",), {"center": [1, 1]}, "storms"),
    (("extra",), 1, "extra"),
    # a typo must not silently become a default
    (("aircraft", 0, "entry_stp"), 5, "aircraft[0]: unknown key(s) ['entry_stp']"),
    (("storms", 0, "velocity"), [1, 0], "storms[0]: unknown key(s) ['velocity']"),
    # magnitudes that never end an episode or make the simulation non-finite
    (("size_nm",), [1e7, 1e7], "size_nm=[10000000.0, 10000000.0]: expected sides in (0, 5000]"),
    (("size_nm",), [1e300, 200], "size_nm"),
    (("storms", 0, "center"), [1e300, 0], "storms[0].center"),
    (("storms", 0, "velocity_kt"), [0, 1e300], "storms[0].velocity_kt"),
    (("storms", 0, "semi_major_nm"), 1e300, "storms[0].semi_major_nm"),
    (("storms", 0, "semi_minor_nm"), 1e-300, "storms[0].semi_minor_nm"),
    (("storms", 0, "angle_deg"), 1e300, "storms[0].angle_deg"),
    (("aircraft", 1, "entry_step"), 10**20, "aircraft[1].entry_step"),  # was OverflowError
    (("aircraft", 1, "entry_step"), 1e20, "aircraft[1].entry_step"),
    (("aircraft", 1, "entry_step"), 10_000, "aircraft[1].entry_step"),
]


@pytest.mark.parametrize(
    "path,value,named", BAD_SCENARIOS, ids=[f"{'.'.join(map(str, p))}" for p, _, _ in BAD_SCENARIOS]
)
def test_bad_scenario_dict_raises_naming_the_entry(path, value, named):
    with pytest.raises(ValueError) as err:
        Scenario.from_dict(_edit(path, value))
    assert named in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_unknown_keys_list_the_allowed_ones():
    with pytest.raises(ValueError, match=r"allowed: \['entry', 'entry_step', 'exit'\]"):
        Scenario.from_dict(_edit(("aircraft", 1, "entry_stp"), 3))
    with pytest.raises(ValueError, match=r"allowed: \['angle_deg', 'center', 'semi_major_nm'"):
        Scenario.from_dict(_edit(("storms", 0, "semimajor_nm"), 3))


@pytest.mark.parametrize("max_steps,latest", [(None, 142), (100, 92)])
def test_late_entry_step_names_the_aircraft_and_the_allowed_range(max_steps, latest):
    # (a 100-step cap needs shorter generator routes than the default family's)
    cfg = AirspaceConfig(max_steps=max_steps, route_length_frac=(0.1, 0.3))
    # the latest allowed entry flies; one step later is refused with the right message
    AirspaceSim(cfg, scenario=Scenario.from_dict(_edit(("aircraft", 1, "entry_step"), latest)))
    late = Scenario.from_dict(_edit(("aircraft", 1, "entry_step"), latest + 1))
    with pytest.raises(ValueError) as err:
        AirspaceSim(cfg, scenario=late)
    msg = str(err.value)
    assert f"aircraft[1].entry_step={latest + 1}" in msg and f"[0, {latest}]" in msg, msg
    assert "route_length_frac" not in msg
    assert ("max_steps=100" in msg) == (max_steps == 100)


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_bad_scenario_file_names_file_and_entry(tmp_path, suffix):
    d = _edit(("aircraft", 1, "exit"), [500, 0])
    path = tmp_path / f"bad{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps(d))
    else:
        import yaml

        path.write_text(yaml.safe_dump(d))
    with pytest.raises(ValueError) as err:
        load_scenario(path)
    assert "aircraft[1].exit" in str(err.value) and "bad" in str(err.value)


@pytest.mark.parametrize(
    "name,text",
    [
        ("broken.yaml", "size_nm: [200, 200\naircraft: ["),
        ("broken.json", '{"size_nm": [200, 200], "aircraft": '),
        ("list.yaml", "- 1\n- 2\n"),
        ("scenario.txt", "size_nm: [200, 200]"),
    ],
)
def test_unparsable_or_wrong_kind_of_file_raises_value_error(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ValueError) as err:
        load_scenario(path)
    assert name in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_broken_yaml_gives_one_line_with_the_position(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text(
        "size_nm: [200, 200]\naircraft:\n  - {entry: [0, 50], exit: [200, 150]\n  - x\n"
    )
    with pytest.raises(ValueError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert "broken.yaml" in msg and "could not be parsed" in msg and "line 4" in msg, msg
    assert "\n" not in msg


def test_binary_file_or_folder_is_a_value_error_naming_it(tmp_path):
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"\xff\xfe\x00 not text")
    with pytest.raises(ValueError, match="binary.yaml.*could not be read"):
        load_scenario(path)
    (tmp_path / "folder.json").mkdir()
    with pytest.raises(ValueError, match="folder.json.*not a file"):
        load_scenario(tmp_path / "folder.json")


def test_missing_scenario_file():
    with pytest.raises(FileNotFoundError, match="nowhere.yaml"):
        load_scenario("/nonexistent/nowhere.yaml")


def test_scene_helper_builds_a_scenario():
    sc = scene([((0, 100), (200, 100)), ((100, 0), (100, 200), 5)], [storm((50, 50), 10)])
    assert sc.entry_step.tolist() == [0, 5] and sc.n_storms == 1
