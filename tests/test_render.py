"""Rendering: the recorder, the trajectory figure, the GIF, env.render(), and the demo job."""

from __future__ import annotations

import json
import warnings

import matplotlib
import numpy as np
import pytest
import storm_airspace
from PIL import Image
from storm_airspace import AIRCRAFT_LOS, STORM_LOS, AirspaceSim, Scenario, preset_config
from storm_airspace.render import (
    TrajectoryRecorder,
    draw_frame,
    plot_trajectories,
    render_rgb,
    save_gif,
)

from torchrl_maf import demo

matplotlib.use("Agg")  # headless: rendering never needs a display


def _scenario_sim(aircraft, storms=()):
    sc = Scenario.from_dict({"size_nm": [200, 200], "aircraft": aircraft, "storms": list(storms)})
    return AirspaceSim(scenario=sc)


def _fly(sim, rec, steps=None):
    """Reset, then fly straight until every scenario is done (or ``steps`` steps)."""
    sim.reset()
    rec()
    n = 0
    while not sim.done.all() and (steps is None or n < steps):
        sim.step(np.zeros((sim.E, sim.N)))
        rec()
        n += 1
    return n


@pytest.fixture(scope="module")
def crossing_recording():
    """Two aircraft that meet head-on plus one that flies into a storm."""
    sim = _scenario_sim(
        [
            {"entry": [0, 150], "exit": [200, 150], "entry_step": 0},
            {"entry": [200, 150], "exit": [0, 150], "entry_step": 0},
            {"entry": [0, 50], "exit": [200, 50], "entry_step": 2},
        ],
        storms=[{"center": [100, 50], "velocity_kt": [0, 0], "semi_major_nm": 15,
                 "semi_minor_nm": 8, "angle_deg": 0}],
    )  # fmt: skip
    rec = TrajectoryRecorder(sim)
    _fly(sim, rec)
    return rec.recording


def test_recorder_collects_one_frame_per_step():
    sim = AirspaceSim(preset_config("paper-n4"), num_envs=3, seed=0)
    rec = TrajectoryRecorder(sim, env_index=2)
    n = _fly(sim, rec, steps=25)
    r = rec.recording
    assert r.n_frames == n + 1 == 26
    assert r.t == list(range(26))
    assert r.positions().shape == (26, 4, 2)
    np.testing.assert_array_equal(r.pos[-1], sim.pos[2])
    np.testing.assert_array_equal(r.storm_center[-1], sim.storm_center[2])
    rec()  # a second call at the same step adds nothing
    assert r.n_frames == 26
    sim.reset()
    rec()  # a reset starts a new recording
    assert rec.recording is not r and rec.recording.n_frames == 1


def test_recorder_stops_when_its_scenario_is_done():
    sim = AirspaceSim(preset_config("paper-n4"), num_envs=4, seed=2)
    rec = TrajectoryRecorder(sim, env_index=0)
    sim.reset()
    rec()
    done_at = None
    for _ in range(sim.cfg.episode_steps):
        sim.step(np.zeros((4, 4)))
        rec()
        if done_at is None and sim.done[0]:
            done_at = int(sim.t[0])
    assert done_at is not None
    assert rec.recording.t[-1] == done_at
    assert rec.recording.n_frames == done_at + 1
    assert (rec.recording.final_outcome != 0).all()


def test_recorder_marks_aircraft_and_storm_los(crossing_recording):
    r = crossing_recording
    kinds = {ev.aircraft: ev.kind for ev in r.events}
    assert kinds == {0: AIRCRAFT_LOS, 1: AIRCRAFT_LOS, 2: STORM_LOS}
    ev = {e.aircraft: e for e in r.events}
    # the head-on pair meets mid-box, under 5 NM apart, at the same step
    assert ev[0].step == ev[1].step
    assert np.hypot(ev[0].pos[0] - ev[1].pos[0], ev[0].pos[1] - ev[1].pos[1]) < 5.0
    assert abs(ev[0].pos[0] - 100) < 5
    # the third aircraft is stopped within one step (1.33 NM) past the 5 NM storm buffer of
    # the ellipse's west edge (angle 0: major axis north-south, so that edge is at x = 92)
    assert 92 - 5 - 1.34 < ev[2].pos[0] < 92 - 5 + 1.34
    assert r.outcome_counts()["aircraft_los"] == 2 and r.outcome_counts()["storm_los"] == 1


def test_recorder_rejects_bad_env_index():
    sim = AirspaceSim(preset_config("paper-n4"), num_envs=2, seed=0)
    with pytest.raises(ValueError, match="env_index=2"):
        TrajectoryRecorder(sim, env_index=2)
    with pytest.raises(RuntimeError, match="nothing recorded"):
        _ = TrajectoryRecorder(sim).recording


def test_plot_trajectories_draws_the_figure(crossing_recording, tmp_path):
    r = crossing_recording
    ax = plot_trajectories(r, title="head-on and storm")
    assert ax.get_title() == "head-on and storm"
    assert ax.get_aspect() == 1.0
    assert "NM" in ax.get_xlabel() and "NM" in ax.get_ylabel()
    labels = [t.get_text() for t in ax.figure.legends[0].get_texts()]
    assert "air route" in labels and "entry" in labels and "exit" in labels
    assert any("aircraft LOS" in t for t in labels) and any("storm LOS" in t for t in labels)
    # three dashed routes and three flown tracks, each track in its own colour
    lines = ax.get_lines()
    dashed = [ln for ln in lines if ln.get_linestyle() != "-" and len(ln.get_xdata()) == 2]
    assert len(dashed) >= 3
    tracks = [ln for ln in lines if ln.get_linewidth() > 1.6 and len(ln.get_xdata()) > 2]
    assert len(tracks) == 3
    assert len({tuple(ln.get_color()) for ln in tracks}) == 3
    path = tmp_path / "traj.png"
    ax.figure.savefig(path)
    assert path.stat().st_size > 10_000
    with Image.open(path) as im:
        assert im.size[0] > 400 and im.size[1] > 300


def test_plot_into_a_given_axes(crossing_recording):
    from matplotlib.figure import Figure

    fig = Figure()
    ax = fig.add_subplot(1, 2, 2)
    assert plot_trajectories(crossing_recording, ax, legend=False) is ax
    assert ax.get_legend() is None


def test_draw_frame_and_rgb(crossing_recording):
    r = crossing_recording
    ax = draw_frame(r, 10)
    assert "step 10" in ax.get_title()
    img = render_rgb(r, 10, size_px=300)
    assert img.dtype == np.uint8 and img.shape == (300, 300, 3)
    assert img.std() > 10  # not a blank canvas
    with pytest.raises(ValueError, match="frame=999"):
        draw_frame(r, 999)


def test_save_gif_writes_a_small_subsampled_animation(tmp_path):
    sim = AirspaceSim(preset_config("paper-n4"), seed=0)
    rec = TrajectoryRecorder(sim)
    n = _fly(sim, rec, steps=60)
    path = save_gif(rec.recording, tmp_path / "roll.gif", fps=5, max_frames=8, size_px=200)
    assert path.exists() and path.stat().st_size > 1000
    with Image.open(path) as im:
        assert im.format == "GIF" and im.size == (200, 200)
        assert 2 <= im.n_frames <= 8 < n
    with pytest.raises(ValueError, match=r"\.gif"):
        save_gif(rec.recording, tmp_path / "roll.mp4")
    with pytest.raises(ValueError, match="max_frames=1"):
        save_gif(rec.recording, tmp_path / "x.gif", max_frames=1)


def test_env_render_rgb_array_and_human():
    env = storm_airspace.parallel_env(preset="paper-n4", render_mode="rgb_array", seed=0)
    env.reset()
    for _ in range(5):
        env.step({})
    img = env.render()
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 100
    assert env._recorder.recording.n_frames == 6
    human = storm_airspace.parallel_env(preset="paper-n4", render_mode="human", seed=0)
    human.reset()
    human.step({})  # draws on the Agg backend without a window
    assert human.render() is None
    human.close()


def test_render_without_mode_warns_and_bad_mode_raises():
    env = storm_airspace.parallel_env(preset="paper-n4", seed=0)
    env.reset()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert env.render() is None
    assert any("render_mode" in str(w.message) for w in caught)
    with pytest.raises(ValueError, match="render_mode='svg'"):
        storm_airspace.parallel_env(render_mode="svg")


# ---------------------------------------------------------------------------- demo
def test_straight_to_exit_turns_toward_the_exit():
    sim = _scenario_sim([{"entry": [0, 100], "exit": [200, 100], "entry_step": 0}])
    sim.reset()
    assert abs(demo.straight_to_exit(sim)[0, 0]) < 1e-9  # already on course
    sim.hdg[0, 0] = np.deg2rad(80.0)  # 10 deg left of the exit bearing (090)
    np.testing.assert_allclose(demo.straight_to_exit(sim)[0, 0], 10 / 30)
    sim.hdg[0, 0] = np.deg2rad(300.0)  # far off: full right turn
    assert demo.straight_to_exit(sim)[0, 0] == 1.0


def test_summarize_partitions_outcomes():
    from torchrl_maf.evaluation import evaluate
    from torchrl_maf.planners import StraightLinePolicy

    res = evaluate(lambda env: StraightLinePolicy(config=env.config), preset="paper-n4",
                   n_runs=3, seed=2)  # fmt: skip
    s = demo.summarize(res)
    assert set(s["rates"]) == {"reached", "aircraft_los", "storm_los", "left_airspace", "timeout"}
    assert {k: v["count"] for k, v in s["rates"].items()} == res.counts
    assert sum(v["rate"] for v in s["rates"].values()) == pytest.approx(1.0)
    # the protocol's distance ratio and Wilson interval, not copies of their own
    assert s["distance_ratio"] == res.distance_ratio and s["still_flying"] == 0
    assert s["rates"]["reached"]["ci95"] == [res.rates["reached"]["ci_low"],
                                             res.rates["reached"]["ci_high"]]  # fmt: skip
    lo, hi = demo.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-3)


def test_demo_main_writes_its_files(tmp_path, capsys):
    out = tmp_path / "demo"
    assert demo.main(["--runs", "3", "--seed", "1", "--out", str(out), "--gif", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "reached" in printed and "storm_los" in printed and "distance ratio" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["runs"] == 3 and metrics["aircraft_runs"] == 3 * 8
    assert metrics["still_flying"] == 0
    assert sum(v["count"] for v in metrics["rates"].values()) == 24
    assert (out / "trajectories.png").stat().st_size > 10_000
    assert (out / "trajectories.gif").stat().st_size > 10_000


def test_demo_rejects_bad_arguments(capsys):
    with pytest.raises(SystemExit) as e:
        demo.main(["--runs", "0"])
    assert e.value.code == 2 and "--runs" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        demo.main(["--preset", "paper-n9"])
    assert "paper-n8" in capsys.readouterr().err  # the allowed presets are listed
