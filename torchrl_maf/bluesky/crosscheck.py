"""Cross-checks of our simulator and our MVP against BlueSky.

* :func:`straight_crosscheck`: the same storm-free scenarios flown straight in both
  simulators (ours: no heading change from the heading to the exit; BlueSky: its autopilot
  flying the exported route, ``ASAS OFF``), and which aircraft pairs lose separation, and
  when. Both sides are judged by one function (:func:`los_pairs`) on the positions at step
  ends (BlueSky's own LOS flag uses the positions before the step's move).
* :func:`mvp_crosscheck`: BlueSky's state at its first conflict detection (``ASAS ON``,
  ``RESO MVP``, ``RMETHH HDG``) fed to our MVP, and the track each aircraft in conflict is
  commanded by both.

docs/bluesky.md gives the measured agreement and the command that measured it
(experiments/bluesky_crosscheck.py); tests/test_bluesky_crosscheck.py holds the targets.
BlueSky is imported only when a check runs (:func:`torchrl_maf.bluesky.driver.start_bluesky`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from storm_airspace import AirspaceConfig, AirspaceSim, Outcome, Scenario

from torchrl_maf.bluesky.driver import BlueSkyTraffic
from torchrl_maf.planners import MVPPolicy
from torchrl_maf.planners._common import decode_state

__all__ = [
    "without_storms",
    "los_pairs",
    "flying_mask",
    "StraightCheck",
    "straight_crosscheck",
    "MVPCheck",
    "HEAD_ON_M",
    "mvp_crosscheck",
    "our_mvp_heading",
]


def without_storms(scenario: Scenario) -> Scenario:
    """The scenario with its storms removed (aircraft unchanged).

    Example:
        >>> from storm_airspace.bluesky import preset_scenarios
        >>> _, (sc,) = preset_scenarios("paper-n4", seed=0, runs=1)
        >>> without_storms(sc).n_storms, without_storms(sc).n_aircraft
        (0, 4)
    """
    d = scenario.to_dict()
    d["storms"] = []
    return Scenario.from_dict(d)


def flying_mask(
    pos: np.ndarray, entry_step: np.ndarray, exit_: np.ndarray, config: AirspaceConfig
) -> np.ndarray:
    """[T + 1, N] which aircraft fly at each step end, by our simulator's rules from positions
    alone: from its entry step up to and including the first step end within
    ``exit_radius_nm`` of its exit or outside the box (our simulator tests losses of
    separation at that step end before it removes the aircraft).

    Args:
        pos: [T + 1, N, 2] positions at step ends (NM; NaN where unknown).
        entry_step: [N] entry steps.
        exit_: [N, 2] exits (NM).
        config: the family's config (exit radius, box).
    """
    T1, N = pos.shape[:2]
    t = np.arange(T1)[:, None]
    w, h = config.size_nm
    d = np.hypot(*(pos - exit_[None]).transpose(2, 0, 1))
    x, y = pos[..., 0], pos[..., 1]
    with np.errstate(invalid="ignore"):
        ends = (d < config.exit_radius_nm) | (x < 0) | (x > w) | (y < 0) | (y > h)
    entered = t >= entry_step[None]
    ends &= entered
    # ended before this step end: an end at some earlier step end
    before = np.zeros((T1, N), bool)
    before[1:] = np.logical_or.accumulate(ends, axis=0)[:-1]
    return entered & ~before & np.isfinite(pos[..., 0])


def los_pairs(pos: np.ndarray, flying: np.ndarray, separation_nm: float) -> dict:
    """``{(i, j): first step}`` of every pair ``i < j`` closer than ``separation_nm`` at a step
    end where both fly.

    Example:
        >>> pos = np.array([[[0, 0], [0, 9]], [[0, 0], [0, 4]]], float)
        >>> los_pairs(pos, np.ones((2, 2), bool), 5.0)
        {(0, 1): 1}
    """
    d = np.hypot(*(pos[:, :, None, :] - pos[:, None, :, :]).transpose(3, 0, 1, 2))
    both = flying[:, :, None] & flying[:, None, :]
    with np.errstate(invalid="ignore"):
        los = both & (d < separation_nm)
    out = {}
    for i, j in zip(*np.triu_indices(pos.shape[1], 1), strict=True):
        steps = np.flatnonzero(los[:, i, j])
        if steps.size:
            out[(int(i), int(j))] = int(steps[0])
    return out


@dataclass
class StraightCheck:
    """Pairs losing separation in straight flight, in our simulator and in BlueSky.

    Attributes:
        ours, bluesky: per run, ``{(i, j): first LOS step}``.
        sim_flags_agree: per run, whether our simulator's own per-aircraft flags (its
            ``first_violation``) name exactly the aircraft of :func:`los_pairs` on its
            positions (the pair function is our simulator's rule).
        max_position_gap_nm: largest distance between the two simulators' positions of an
            aircraft flying in both at a step end.
        n_pairs: pairs of aircraft over all runs.
    """

    ours: list[dict]
    bluesky: list[dict]
    sim_flags_agree: list[bool]
    max_position_gap_nm: float
    n_pairs: int
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """Agreement: pairs of the same verdict (LOS or not) over all pairs, the LOS pairs of
        either side, those of both, and the first-LOS step differences of the latter."""
        both = either = 0
        step_diff: list[int] = []
        only_ours, only_bs = [], []
        for run, (a, b) in enumerate(zip(self.ours, self.bluesky, strict=True)):
            either += len(set(a) | set(b))
            for p in set(a) & set(b):
                both += 1
                step_diff.append(b[p] - a[p])
            only_ours += [(run, *p) for p in set(a) - set(b)]
            only_bs += [(run, *p) for p in set(b) - set(a)]
        disagree = len(only_ours) + len(only_bs)
        return {
            "runs": len(self.ours),
            "pairs": self.n_pairs,
            "pairs_agreeing": self.n_pairs - disagree,
            "agreement": (self.n_pairs - disagree) / max(self.n_pairs, 1),
            "los_pairs_ours": sum(len(a) for a in self.ours),
            "los_pairs_bluesky": sum(len(b) for b in self.bluesky),
            "los_pairs_either": either,
            "los_pairs_both": both,
            "only_ours": sorted(only_ours),
            "only_bluesky": sorted(only_bs),
            "first_step_diff_max": max((abs(d) for d in step_diff), default=0),
            "first_step_diff_counts": {str(k): step_diff.count(k) for k in sorted(set(step_diff))},
            "sim_flags_agree": int(sum(self.sim_flags_agree)),
            "max_position_gap_nm": self.max_position_gap_nm,
        }


def straight_crosscheck(
    scenarios: Sequence[Scenario],
    config: AirspaceConfig | None = None,
    *,
    ref_lat: float = 0.0,
    ref_lon: float = 0.0,
) -> StraightCheck:
    """Fly the scenarios (storms removed) straight in both simulators; compare LOS pairs.

    Ours: :class:`storm_airspace.AirspaceSim` with ``terminate_on_violation=False`` (BlueSky
    flies on through a loss of separation) and no heading change. BlueSky: the exported
    scenario, ``ASAS OFF`` and ``RESO OFF``, its autopilot flying to the exit waypoint; all
    runs in one traffic (they do not interact), aircraft deleted when our rules end them.

    Example:
        >>> from storm_airspace.bluesky import preset_scenarios
        >>> cfg, scs = preset_scenarios("paper-n8", seed=0, runs=5)
        >>> check = straight_crosscheck(scs, cfg)  # doctest: +SKIP
        >>> check.summary()["agreement"] >= 0.99  # doctest: +SKIP
        True
    """
    scs = [without_storms(s) for s in scenarios]
    base = (config or AirspaceConfig()).replace(terminate_on_violation=False, sigma=0.0)
    E, N = len(scs), scs[0].n_aircraft
    if any(s.n_aircraft != N for s in scs):
        raise ValueError("scenarios have several aircraft counts: expected one")
    traffic = BlueSkyTraffic(scs, base, ref_lat=ref_lat, ref_lon=ref_lon)
    cfg = traffic.cfg
    T = cfg.episode_steps
    exits = np.stack([s.exit for s in scs])
    pos_bs = np.full((T + 1, E, N, 2), np.nan)
    pos_bs[0] = traffic.state()[0]
    for t in range(1, T + 1):
        traffic.step()
        pos, _, present = traffic.state()
        pos_bs[t] = pos
        # our rules end an aircraft at its exit or outside the box: it leaves BlueSky too
        w, h = cfg.size_nm
        with np.errstate(invalid="ignore"):
            d = np.hypot(*(pos - exits).transpose(2, 0, 1))
            ends = present & (
                (d < cfg.exit_radius_nm)
                | (pos[..., 0] < 0)
                | (pos[..., 0] > w)
                | (pos[..., 1] < 0)
                | (pos[..., 1] > h)
            )
        traffic.remove(ends)
    ours, theirs, flags = [], [], []
    gap = 0.0
    for e, sc in enumerate(scs):
        sim = AirspaceSim(base, scenario=sc)
        sim.reset()
        pos_o = np.empty((T + 1, N, 2))
        pos_o[0] = sim.pos[0]
        for t in range(1, T + 1):
            sim.step(np.zeros((1, N)))
            pos_o[t] = sim.pos[0]
        fly_o = flying_mask(pos_o, sc.entry_step, sc.exit, cfg)
        fly_b = flying_mask(pos_bs[:, e], sc.entry_step, sc.exit, cfg)
        a = los_pairs(pos_o, fly_o, cfg.separation_nm)
        ours.append(a)
        theirs.append(los_pairs(pos_bs[:, e], fly_b, cfg.separation_nm))
        flagged = set(np.flatnonzero(sim.metrics()["first_violation"][0] == Outcome.AIRCRAFT_LOS))
        flags.append(flagged == {k for p in a for k in p})
        both = fly_o & fly_b
        if both.any():
            gap = max(gap, float(np.hypot(*(pos_o - pos_bs[:, e])[both].T).max()))
    return StraightCheck(
        ours=ours,
        bluesky=theirs,
        sim_flags_agree=flags,
        max_position_gap_nm=gap,
        n_pairs=E * N * (N - 1) // 2,
        extra={"ref_lat": ref_lat, "ref_lon": ref_lon},
    )


#: BlueSky's MVP replaces a miss vector of at most this many metres (``mvp.py``: ``dabsH <=
#: 10.``) by one perpendicular to the line of sight; ours does below 1e-3 NM (1.85 m)
HEAD_ON_M = 10.0


@dataclass
class MVPCheck:
    """BlueSky's MVP and ours at BlueSky's first conflict detection of each run.

    Attributes:
        rows: one dict per aircraft in conflict at a first detection: ``run``, ``aircraft``,
            ``step``, ``bluesky_deg`` and ``ours_deg`` (commanded track, our frame),
            ``diff_deg`` (ours minus BlueSky's, wrapped), ``turn_deg`` (BlueSky's commanded
            change from the current track), ``dcpa_m`` (the smallest predicted miss distance
            of its conflict pairs, BlueSky's, m).
        runs_without_conflict: runs whose aircraft never came into conflict.
    """

    rows: list[dict]
    runs_without_conflict: list[int]
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        diff = np.abs([r["diff_deg"] for r in self.rows]) if self.rows else np.zeros(0)
        turn = np.abs([r["turn_deg"] for r in self.rows]) if self.rows else np.zeros(0)
        guard = [r for r in self.rows if r["dcpa_m"] <= HEAD_ON_M]
        return {
            "head_on_guard_aircraft": len(guard),
            "head_on_guard_diff_deg": [round(abs(r["diff_deg"]), 3) for r in guard],
            "detections": len({r["run"] for r in self.rows}),
            "aircraft": len(self.rows),
            "runs_without_conflict": len(self.runs_without_conflict),
            "diff_deg_max": float(diff.max()) if diff.size else 0.0,
            "diff_deg_mean": float(diff.mean()) if diff.size else 0.0,
            "within_0_5_deg": int((diff <= 0.5).sum()),
            "bluesky_turn_deg_median": float(np.median(turn)) if turn.size else 0.0,
            "bluesky_turn_deg_max": float(turn.max()) if turn.size else 0.0,
        }


class _TargetMVP(MVPPolicy):
    """Our MVP, recording the heading it turns to (before the turn limit)."""

    def heading_action(self, pic, heading):
        self.target = heading
        return super().heading_action(pic, heading)


def our_mvp_heading(state, cfg: AirspaceConfig, head_on_guard_nm: float = 1e-3) -> np.ndarray:
    """The headings our MVP turns to on ``state`` (before the turn limit), set up as BlueSky's:
    its zone (no margin), look-ahead (300 s) and factor (1.05), no boundary guard (BlueSky has
    none), and ``head_on_guard_nm`` (ours by default; BlueSky's is
    :data:`~torchrl_maf.planners.mvp.BLUESKY_HEAD_ON_NM`). The ``our_heading`` of
    :func:`mvp_crosscheck`."""
    policy = _TargetMVP(
        config=cfg,
        separation_margin_nm=0.0,
        boundary_guard_nm=0.0,
        lookahead_s=300.0,
        resolution_factor=1.05,
        head_on_guard_nm=head_on_guard_nm,
    )
    policy.act(decode_state(state, cfg))
    return policy.target[0]


def mvp_crosscheck(
    scenarios: Sequence[Scenario],
    config: AirspaceConfig | None,
    our_heading: Callable[[np.ndarray, AirspaceConfig], np.ndarray],
    *,
    ref_lat: float = 0.0,
    ref_lon: float = 0.0,
) -> MVPCheck:
    """At BlueSky's first conflict detection in each run, compare its MVP's commanded tracks
    (heading-only: ``RMETHH HDG``) with ours on the same state.

    Each run (storms removed) flies alone in BlueSky with ``ASAS ON`` (state-based
    detection), ``RESO MVP``, the export's ``ZONER``, ``RSZONER`` (1.05 times) and ``DTLOOK``;
    aircraft our rules end (exit, box) are deleted. BlueSky detects on the positions at the
    start of a step; at the first step with a conflict pair, those positions and headings
    (our frame) and the aircraft flying become the state of an
    :class:`storm_airspace.AirspaceSim` of the scenario, and ``our_heading(state, config)``
    (``state``: its ``observe()["state"]`` [1, state dim]) gives our commanded track of every
    aircraft, [N] rad.

    Args:
        scenarios: the runs.
        config: their family's config.
        our_heading: our MVP's commanded track from the global state (e.g. a
            :class:`torchrl_maf.planners.MVPPolicy` with BlueSky's zone and look-ahead that
            records the heading it turns to).
        ref_lat, ref_lon: where the box centre goes.
    """
    rows: list[dict] = []
    none: list[int] = []
    base = (config or AirspaceConfig()).replace(sigma=0.0)
    for run, sc in enumerate(scenarios):
        sc = without_storms(sc)
        traffic = BlueSkyTraffic(
            [sc], base, ref_lat=ref_lat, ref_lon=ref_lon, asas="ON", reso="MVP", rmethh="HDG"
        )
        detected = _first_detection(traffic, sc)
        if detected is None:
            none.append(run)
            continue
        t, pos, hdg, present = detected
        ours = _our_tracks(our_heading, traffic.cfg, sc, t, pos, hdg, present)
        rows += _track_rows(traffic, run, t, pos, hdg, ours)
    return MVPCheck(rows=rows, runs_without_conflict=none, extra={"ref_lat": ref_lat})


def _first_detection(
    traffic: BlueSkyTraffic, sc: Scenario
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray] | None:
    """Fly ``traffic`` (one run) to BlueSky's first conflict detection, deleting the aircraft
    our rules end (exit, box); ``(t, pos, hdg, present)`` of the step start it detected on
    (:meth:`BlueSkyTraffic.state`), or None when no conflict came within the episode."""
    bs, cfg = traffic.bs, traffic.cfg
    w, h = cfg.size_nm
    for _ in range(cfg.episode_steps):
        t = traffic.t  # the step whose start BlueSky detects on
        pos, hdg, present = traffic.state()
        traffic.step()
        if bs.traf.cd.confpairs:
            return t, pos, hdg, present
        p1, _, pr1 = traffic.state()
        with np.errstate(invalid="ignore"):
            d = np.hypot(*(p1 - sc.exit[None]).transpose(2, 0, 1))
            x, y = p1[..., 0], p1[..., 1]
            ends = pr1 & ((d < cfg.exit_radius_nm) | (x < 0) | (x > w) | (y < 0) | (y > h))
        traffic.remove(ends)
    return None


def _our_tracks(
    our_heading: Callable[[np.ndarray, AirspaceConfig], np.ndarray],
    cfg: AirspaceConfig,
    sc: Scenario,
    t: int,
    pos: np.ndarray,
    hdg: np.ndarray,
    present: np.ndarray,
) -> np.ndarray:
    """``our_heading`` [N] on the state BlueSky detected on (the step start), as our
    simulator's state."""
    sim = AirspaceSim(cfg, scenario=sc)
    sim.reset()
    fly = present[0]
    sim.t[0] = t
    sim.active[0] = fly
    sim.pos[0, fly] = pos[0, fly]
    sim.hdg[0, fly] = hdg[0, fly]
    return np.asarray(our_heading(sim.observe()["state"], cfg)).reshape(-1)


def _track_rows(
    traffic: BlueSkyTraffic, run: int, t: int, pos: np.ndarray, hdg: np.ndarray, ours: np.ndarray
) -> list[dict]:
    """The :attr:`MVPCheck.rows` of one detection: BlueSky's commanded track of each aircraft
    in conflict beside ``ours``."""
    bs = traffic.bs
    b_rows, _, b_i = traffic.index()
    inconf = np.asarray(bs.traf.cd.inconf, bool)[b_rows]
    trk = np.asarray(bs.traf.cr.trk)[b_rows]
    lat, _ = traffic.mapping.to_latlon(pos[0, b_i])
    scale = math.cos(math.radians(traffic.mapping.ref_lat)) / np.cos(np.radians(lat))
    r = np.radians(trk)
    # BlueSky's true track -> the direction it moves in our frame
    theirs = np.arctan2(np.sin(r) * scale, np.cos(r))
    dcpa = _smallest_dcpa(bs.traf.cd)
    ids = bs.traf.id
    rows = []
    for k in np.flatnonzero(inconf):
        i = int(b_i[k])
        diff = math.degrees((ours[i] - theirs[k] + math.pi) % (2 * math.pi) - math.pi)
        turn = math.degrees((theirs[k] - hdg[0, i] + math.pi) % (2 * math.pi) - math.pi)
        rows.append(
            {
                "run": run,
                "aircraft": i,
                "step": t,
                "bluesky_deg": math.degrees(theirs[k]) % 360.0,
                "ours_deg": math.degrees(ours[i]) % 360.0,
                "diff_deg": diff,
                "turn_deg": turn,
                "dcpa_m": dcpa.get(ids[int(b_rows[k])], math.inf),
            }
        )
    return rows


def _smallest_dcpa(cd) -> dict[str, float]:
    """The smallest miss distance (m) of each ownship's conflict pairs (BlueSky's detector
    ``cd``): BlueSky's MVP swaps a miss vector of at most 10 m for one perpendicular to the
    line of sight."""
    dcpa: dict[str, float] = {}
    for (own, _), m in zip(cd.confpairs, np.asarray(cd.dcpa), strict=True):
        dcpa[own] = min(dcpa.get(own, math.inf), float(m))
    return dcpa
