"""BlueSky scenario export and import: pure text, no BlueSky needed."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from storm_airspace import AirspaceConfig, AirspaceSim, load_scenario
from storm_airspace.bluesky import (
    BlueSkyImportError,
    LatLonMapping,
    bank_for_turn_deg,
    cas_to_tas_kt,
    preset_scenarios,
    read_scn,
    scenario_to_scn,
    scn_to_scenario,
    tas_to_cas_kt,
)

from torchrl_maf import cli
from torchrl_maf.evaluation import OUTCOME_KEYS


def _commands(text: str) -> list[tuple[float, str, list[str]]]:
    """(time s, COMMAND, args) of every timed line, parsed independently of the module."""
    out = []
    for line in text.splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        stamp, cmd = line.split(">", 1)
        h, m, s = stamp.split(":")
        words = cmd.replace(",", " ").split()
        out.append((int(h) * 3600 + int(m) * 60 + float(s), words[0], words[1:]))
    return out


@pytest.mark.parametrize("preset, seed", [("paper-n4", 0), ("paper-n8", 1), ("scale-400", 2)])
def test_export_import_round_trip(preset, seed, tmp_path):
    cfg, scenarios = preset_scenarios(preset, seed, 3)
    for run, sc in enumerate(scenarios):
        path = tmp_path / f"run{run}.scn"
        path.write_text(scenario_to_scn(sc, cfg))
        back = scn_to_scenario(path)
        assert back.size_nm == sc.size_nm
        assert back.n_aircraft == sc.n_aircraft and back.n_storms == 0
        assert np.abs(back.entry - sc.entry).max() < 0.01
        assert np.abs(back.exit - sc.exit).max() < 0.01
        np.testing.assert_array_equal(back.entry_step, sc.entry_step)


def test_preset_scenarios_are_the_ones_the_sim_draws():
    cfg, scenarios = preset_scenarios("paper-n8", 5, 3)
    sim = AirspaceSim(cfg, num_envs=3, seed=5)
    sim.reset()
    for e, sc in enumerate(scenarios):
        np.testing.assert_array_equal(sim.entry[e], sc.entry)
        np.testing.assert_array_equal(sim.exit[e], sc.exit)
        np.testing.assert_array_equal(sim.entry_step[e], sc.entry_step)
        np.testing.assert_array_equal(sim.s_c0[e], sc.storm_center)


def test_exported_commands_in_time_order():
    cfg, (sc,) = preset_scenarios("paper-n8", 0, 1)
    cmds = _commands(scenario_to_scn(sc, cfg))
    times = [t for t, _, _ in cmds]
    assert times == sorted(times)
    first = [c for t, c, _ in cmds if t == 0.0][:6]
    assert first == ["DT", "ZONER", "RSZONER", "DTLOOK", "ASAS", "RESO"]
    settings = {c: a for t, c, a in cmds if t == 0.0 and c in first}
    assert settings["DT"] == ["12"] and settings["ZONER"] == ["5"]
    assert settings["ASAS"] == ["OFF"] and settings["RESO"] == ["OFF"]
    assert settings["DTLOOK"] == ["300"]
    # per aircraft: CRE, then BANK, then ADDWPT, all at entry_step * dt
    mapping = LatLonMapping(sc.size_nm)
    for i in range(sc.n_aircraft):
        acid = f"AC{i:03d}"
        mine = [(t, c, a) for t, c, a in cmds if a and a[0] == acid]
        assert [c for _, c, _ in mine] == ["CRE", "BANK", "ADDWPT"]
        assert all(t == sc.entry_step[i] * cfg.dt_s for t, _, _ in mine)
        cre, bank, wpt = (a for _, _, a in mine)
        assert (
            cre[1] == "B744"
            and cre[5] == "FL200"
            and float(cre[6]) == pytest.approx(299.9, abs=0.01)
        )
        # the heading points at the exit (flat heading, up to the mapping's distortion)
        d = sc.exit[i] - sc.entry[i]
        flat = math.degrees(math.atan2(d[0], d[1])) % 360
        assert abs((float(cre[4]) - flat + 180) % 360 - 180) < 2.0
        assert float(bank[1]) == pytest.approx(42.47, abs=0.01)
        xy = mapping.to_xy(float(wpt[1]), float(wpt[2]))
        assert np.abs(xy - sc.exit[i]).max() < 1e-4
    # storms: one area per storm at each update, deleted before it is redefined
    u = cfg.storm_update_steps
    for k in range(sc.n_storms):
        name = f"STORM{k}"
        made = [t for t, c, a in cmds if c in ("POLY", "CIRCLE") and a[0] == name]
        dels = [t for t, c, a in cmds if c == "DEL" and a[0] == name]
        assert made == [s * cfg.dt_s for s in range(0, cfg.episode_steps, u)]
        assert dels == made[1:]


def test_storm_polygon_contains_the_ellipse_at_each_update():
    cfg, (sc,) = preset_scenarios("paper-n4", 0, 1)
    mapping = LatLonMapping(sc.size_nm)
    cmds = _commands(scenario_to_scn(sc, cfg))
    v = sc.storm_velocity_kt * cfg.dt_s / 3600
    polys = [(t, a) for t, c, a in cmds if c == "POLY" and a[0] == "STORM0"]
    assert polys
    a_, b_ = sc.storm_semi_major_nm[0], sc.storm_semi_minor_nm[0]
    for t, args in polys[:3]:
        ll = np.array(args[1:], float).reshape(-1, 2)
        xy = mapping.to_xy(ll[:, 0], ll[:, 1])
        c = sc.storm_center[0] + v[0] * round(t / cfg.dt_s)
        r = np.hypot(*(xy - c).T)
        # every vertex lies outside the ellipse, and not far: between the semi-axes / cos(pi/n)
        assert r.min() >= b_ - 1e-6 and r.max() <= a_ / math.cos(math.pi / len(ll)) + 1e-6


def test_speed_and_bank_conversions():
    assert tas_to_cas_kt(400.0, 20000.0) == pytest.approx(299.9, abs=0.01)
    assert cas_to_tas_kt(299.9, 20000.0) == pytest.approx(400.0, abs=0.02)
    assert tas_to_cas_kt(250.0, 0.0) == pytest.approx(250.0, abs=1e-6)  # sea level: CAS = TAS
    assert bank_for_turn_deg(30.0, 12.0, 400.0) == pytest.approx(42.47, abs=0.01)


def test_mapping_reference_and_custom_reference(tmp_path):
    m = LatLonMapping((200.0, 100.0), ref_lat=10.0, ref_lon=-20.0)
    lat, lon = m.to_latlon([100.0, 50.0])
    assert (float(lat), float(lon)) == (10.0, -20.0)
    assert m.nm_per_deg_lon == pytest.approx(m.nm_per_deg_lat * math.cos(math.radians(10)))
    cfg, (sc,) = preset_scenarios("paper-n4", 0, 1)
    path = tmp_path / "a.scn"
    path.write_text(scenario_to_scn(sc, cfg, ref_lat=10.0, ref_lon=-20.0, storms=False))
    assert "POLY" not in path.read_text()
    back = scn_to_scenario(path)  # the header carries the reference point
    assert np.abs(back.entry - sc.entry).max() < 0.01
    with pytest.raises(ValueError, match="ref_lat"):
        LatLonMapping((200.0, 200.0), ref_lat=95.0)


def _scn(tmp_path, body: str, name="case.scn"):
    path = tmp_path / name
    path.write_text(body)
    return path


GOOD = "00:00:00.00>CRE KL1,B744,52.0,3.0,90,FL200,300\n00:00:00.00>ADDWPT KL1,52.0,5.0\n"


def test_import_foreign_file_defaults_and_dest(tmp_path):
    body = (
        "# a hand-written BlueSky file\n"
        "00:00:00.00>DT 0.05\n"
        "00:00:24.00>CRE KL2 B738 52.5 3.5 135 FL200 280\n"
        "00:00:24.00>DEST KL2 51.5 4.5\n" + GOOD
    )
    sc = scn_to_scenario(_scn(tmp_path, body), dt_s=12.0)
    assert sc.size_nm == (200.0, 200.0)
    # numbered in CRE time order: KL1 (t=0) first, then KL2 (t=24 s -> step 2)
    assert sc.entry_step.tolist() == [0, 2]
    m = LatLonMapping((200.0, 200.0))
    assert np.allclose(sc.entry[0], m.to_xy(52.0, 3.0)) and np.allclose(
        sc.exit[1], m.to_xy(51.5, 4.5)
    )


@pytest.mark.parametrize(
    "body, line, words",
    [
        ("00:00:00.00>CRE KL1,B744,52.0,3.0,90,FL200,300\n", 1, ["no ADDWPT or DEST"]),
        ("00:00:00.00>CRE KL1,B744,55.0,3.0,90,FL200,300\n00:00:00.00>ADDWPT KL1,52,5\n", 1,
         ["outside the", "box"]),
        (GOOD + "00:00:00.00>ADDWPT XX9,52.0,5.0\n", 3, ["XX9", "unknown aircraft"]),
        ("00:00:05.00>CRE KL1,B744,52.0,3.0,90,FL200,300\n00:00:05.00>ADDWPT KL1,52,5\n", 1,
         ["not a multiple of the step"]),
        (GOOD + "CRE KL3,B744,52.0,3.0\n", 3, ["bad line"]),
        (GOOD + "00:00:xx>CRE KL3,B744,52.0,3.0\n", 3, ["bad line"]),
        ("00:00:00.00>CRE KL1,B744,52.0,3.0\n00:00:00.00>ADDWPT KL1,SPY\n", 2,
         ["SPY", "not lat,lon"]),
        (GOOD + "00:00:00.00>ADDWPT KL1,52.5,5.0\n", 3, ["2 waypoints"]),
        ("00:00:00.00>CRE KL1,B744,north,3.0\n", 1, ["decimal degrees"]),
        (GOOD + "00:00:00.00>CRE KL1,B744,52.0,3.0\n", 3, ["already created"]),
        ("00:00:00.00>ADDWPT KL1,52.0,5.0\n00:00:12.00>CRE KL1,B744,52.0,3.0\n", 1,
         ["unknown aircraft"]),
    ],
)  # fmt: skip
def test_import_errors_are_one_line_naming_file_and_line(tmp_path, body, line, words):
    path = _scn(tmp_path, body)
    with pytest.raises(BlueSkyImportError) as info:
        scn_to_scenario(path)
    msg = str(info.value)
    assert len(msg.splitlines()) == 1, msg
    assert msg.startswith(f"{path}:{line}: "), msg
    for w in words:
        assert w in msg, msg


def test_import_no_aircraft_and_missing_file(tmp_path):
    with pytest.raises(BlueSkyImportError, match="no CRE"):
        scn_to_scenario(_scn(tmp_path, "00:00:00.00>DT 12\n"))
    with pytest.raises(FileNotFoundError, match="nope.scn"):
        scn_to_scenario(tmp_path / "nope.scn")
    assert read_scn(_scn(tmp_path, "00:00:00.00>CRE A,\\\n B,52,4\n", "c.scn"))[0][2:] == (
        "CRE",
        ["A", "B", "52", "4"],
    )


def test_cli_export_import_evaluate(tmp_path, capsys):
    out = tmp_path / "scn"
    argv = ["export-bluesky", "--preset", "paper-n8", "--seed", "0", "--runs", "2"]
    assert cli.main([*argv, "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["preset"] == "paper-n8" and manifest["seed"] == 0
    assert manifest["mapping"]["ref_lat"] == 52.0 and manifest["settings"]["bank_deg"] == 42.476
    assert manifest["files"] == ["paper-n8__seed0__run000.scn", "paper-n8__seed0__run001.scn"]
    _, scenarios = preset_scenarios("paper-n8", 0, 2)
    case = tmp_path / "case.yaml"
    assert cli.main(["import-bluesky", str(out / manifest["files"][1]), "--out", str(case)]) == 0
    back = load_scenario(case)
    assert np.abs(back.exit - scenarios[1].exit).max() < 0.01
    np.testing.assert_array_equal(back.entry_step, scenarios[1].entry_step)
    capsys.readouterr()
    res = tmp_path / "res"
    argv = ["evaluate", "--scenario", str(case), "--methods", "straight", "--runs", "1"]
    assert cli.main([*argv, "--out", str(res)]) == 0
    assert len(list(res.glob("straight__case__*.json"))) == 1


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = _scn(tmp_path, GOOD + "00:00:00.00>ADDWPT XX9,52,5\n")
    assert cli.main(["import-bluesky", str(bad), "--out", str(tmp_path / "x.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and "XX9" in err
    assert cli.main(["import-bluesky", str(bad), "--out", str(tmp_path / "x.txt")]) == 2
    assert ".yaml" in capsys.readouterr().err
    assert not (tmp_path / "x.yaml").exists()
    assert cli.main(["export-bluesky", "--preset", "paper-n9", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "paper-n9" in err
    assert cli.main(["export-bluesky", "--runs", "0", "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- driver, no BlueSky
def test_format_1_files_import_with_the_wgs84_radius(tmp_path):
    from storm_airspace.bluesky import EARTH_RADIUS_M

    cfg, (sc,) = preset_scenarios("paper-n4", 0, 1)
    text = scenario_to_scn(sc, cfg, ref_lat=30.0, storms=False)
    head = json.loads(text.split("# storm_airspace:")[1].splitlines()[0])
    assert head["format"] == 2 and head["earth_radius_m"] == EARTH_RADIUS_M
    # a format-1 file: the same entries mapped with rwgs84(ref_lat), no radius in the header
    old = LatLonMapping(sc.size_nm, 30.0, 4.0, earth_radius_m=None)
    new = LatLonMapping(sc.size_nm, 30.0, 4.0)
    assert old.radius_m != new.radius_m == EARTH_RADIUS_M
    lat, lon = old.to_latlon(sc.entry)
    lat_x, lon_x = old.to_latlon(sc.exit)
    body = [
        f"00:00:{12 * int(s):02d}.00>CRE AC{i:03d},B744,{a:.8f},{o:.8f},0,FL200,300\n"
        f"00:00:{12 * int(s):02d}.00>ADDWPT AC{i:03d},{b:.8f},{p:.8f}\n"
        for i, (a, o, b, p, s) in enumerate(
            zip(lat, lon, lat_x, lon_x, sc.entry_step % 5, strict=True)
        )
    ]
    header = {k: v for k, v in head.items() if k != "earth_radius_m"} | {"format": 1}
    path = tmp_path / "old.scn"
    path.write_text(f"# storm_airspace: {json.dumps(header)}\n" + "".join(body))
    back = scn_to_scenario(path)
    assert np.abs(back.entry - sc.entry).max() < 1e-6
    # read with the new radius, the far entries would move by more than 0.005 NM
    assert np.abs(new.to_xy(lat, lon) - sc.entry).max() > 0.005
    with pytest.raises(ValueError, match="earth_radius_m"):
        LatLonMapping((200.0, 200.0), earth_radius_m=1.0)


def test_flat_traffic_driver_reproduces_our_evaluation():
    from torchrl_maf.bluesky.driver import FlatTraffic, fly_in_bluesky
    from torchrl_maf.evaluation import evaluate
    from torchrl_maf.planners import MVPPolicy
    from torchrl_maf.policies import load_pretrained_policy

    cfg, scs = preset_scenarios("paper-n8", 3, 8)
    for name, policy in [
        ("iddpg_maf", load_pretrained_policy("iddpg_maf", config=cfg)),
        ("mvp", MVPPolicy(config=cfg)),
    ]:
        flight = fly_in_bluesky(policy, scs, cfg, traffic=FlatTraffic(scs, cfg))
        res = evaluate(policy, preset="paper-n8", n_runs=8, seed=3)
        o = flight.metrics["outcome"]
        counts = {k: int((o == code).sum()) for k, code in OUTCOME_KEYS.items()}
        assert counts == res.counts, name
        assert flight.sync_error_nm < 1e-9 and flight.turn_error_deg < 1e-6


def test_driver_inputs_and_errors(monkeypatch):
    import sys

    import torchrl_maf.bluesky.driver as drv
    from torchrl_maf.bluesky.driver import BlueSkyUnavailable, FlatTraffic, policy_input

    cfg, scs = preset_scenarios("paper-n4", 0, 2)
    sim = AirspaceSim(cfg, scenario=scs[0])
    sim.reset()
    td = policy_input([sim.observe(), sim.observe()])
    assert td["agents", "observation"].shape == (2, 4, sim.obs_dim)
    assert td["agents", "active"].dtype == torch.bool and td["state"].shape == (2, sim.state_dim)
    with pytest.raises(ValueError, match="sigma"):
        drv.fly_in_bluesky(None, scs, cfg.replace(sigma=0.1), traffic=FlatTraffic(scs, cfg))
    _, six = preset_scenarios("paper-n6", 0, 1)
    with pytest.raises(ValueError, match="aircraft count"):
        drv.fly_in_bluesky(None, [scs[0], six[0]], cfg)
    monkeypatch.setattr(drv, "_SESSION", {})
    monkeypatch.setitem(sys.modules, "bluesky", None)
    with pytest.raises(BlueSkyUnavailable, match="pip install"):
        drv.start_bluesky()


def test_los_pairs_follow_our_rules():
    from torchrl_maf.bluesky.crosscheck import flying_mask, los_pairs, without_storms

    cfg = AirspaceConfig(size_nm=(100.0, 100.0), n_aircraft=3, entry_spread_steps=0)
    # aircraft 0 and 1 close at steps 1-2; aircraft 1 reaches its exit at step 1, so only
    # step 1 counts; aircraft 2 enters at step 2 beside aircraft 0
    pos = np.array(
        [
            [[10, 10], [10, 20], [50, 50]],
            [[10, 11], [10, 14], [50, 50]],
            [[10, 12], [10, 13], [12, 12]],
        ],
        float,
    )
    exits = np.array([[10, 100], [10, 10], [100, 50]], float)
    fly = flying_mask(pos, np.array([0, 0, 2]), exits, cfg)
    assert fly.tolist() == [[1, 1, 0], [1, 1, 0], [1, 0, 1]]
    assert los_pairs(pos, fly, 5.0) == {(0, 1): 1, (0, 2): 2}
    _, (sc,) = preset_scenarios("paper-n4", 0, 1)
    assert sc.n_storms and without_storms(sc).n_storms == 0


def test_fly_bluesky_refuses_an_unknown_method_in_one_line(capsys):
    from torchrl_maf.cli import main

    assert main(["fly-bluesky", "--methods", "bogus", "--runs", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown method 'bogus'" in err and len(err.splitlines()) == 1
