"""Fly our scenarios in BlueSky, in-process, and let a policy of ours steer BlueSky's aircraft.

Three pieces, for the cross-checks of our dynamics and our MVP against BlueSky's and for
flying a trained policy inside BlueSky (docs/bluesky.md is the user guide):

* :func:`start_bluesky`: BlueSky headless in this process (``bs.init(mode='sim',
  detached=True)``), in a temporary working folder, with the settings a faithful run needs
  (:data:`BLUESKY_SETTINGS`). BlueSky is a process-wide singleton: the first call starts it,
  later calls return it.
* :class:`BlueSkyTraffic`: E scenarios as BlueSky traffic, created by the very commands
  :func:`storm_airspace.bluesky.scenario_to_scn` exports (``CRE``, ``BANK``, ``ADDWPT`` at
  each aircraft's entry step; ``DT``, ``ZONER``, ``RSZONER``, ``DTLOOK``, ``ASAS``, ``RESO``
  at 0), stepped one ``dt_s`` step at a time, its state read in our flat frame at step ends.
* :func:`fly_in_bluesky`: a policy of ours (``actor -> filter``, or any TensorDict policy of
  the env's keys) chooses every aircraft's heading change each step; BlueSky flies them; our
  simulator judges what BlueSky flew.

**How the driver builds the observation and judges outcomes.** Every run has a *shadow*
:class:`storm_airspace.AirspaceSim` replaying its scenario (storms included: BlueSky has
none). Each step:

1. the shadow's positions and headings of its active aircraft are set to BlueSky's (our flat
   frame; the heading is the direction BlueSky's ground velocity moves in that frame);
2. ``shadow.observe()`` builds the observation, action mask and state: the policy sees
   BlueSky's traffic through exactly the code it was trained on;
3. the policy's action ``a`` becomes a heading command ``heading + a * max_turn_deg`` for
   BlueSky's autopilot (the ``HDG`` command's implementation, ``traf.ap.selhdgcmd``); BlueSky
   steps (its own turn dynamics, speed and great-circle motion);
4. the shadow steps with the turn BlueSky actually flew (the direction of each aircraft's
   displacement, relative to its heading at the step start), so our own code decides losses
   of separation (aircraft and storms), exits, leaving the box and time-outs, on positions
   within ``sync_error_nm`` (reported) of BlueSky's step ends; aircraft our simulator ends
   are deleted from BlueSky, so both hold the same traffic.

What is approximate (all measured by the flight): the shadow moves ``step_nm`` along the
flown direction, BlueSky its own distance (``sync_error_nm``, the largest gap at a step end);
the storm distances the observation reads come from the shadow's step end, not BlueSky's
(the same gap); a turn BlueSky flies differs from the one commanded where BlueSky's autopilot
does not reach it (``turn_error_deg``). Position noise (``sigma``) has no BlueSky counterpart:
the driver flies ``sigma = 0`` only.

Nothing here imports BlueSky at module level: without ``bluesky-simulator`` installed the
module imports, and the functions raise :class:`BlueSkyUnavailable`.
"""

from __future__ import annotations

import contextlib
import io
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from storm_airspace import AirspaceConfig, Scenario
from storm_airspace.bluesky import LatLonMapping, read_scn, scenario_to_scn
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from torchrl_maf import keys

from ._shadows import Shadows, _wrap

__all__ = [
    "BLUESKY_SETTINGS",
    "BlueSkyUnavailable",
    "start_bluesky",
    "BlueSkyTraffic",
    "FlatTraffic",
    "BlueSkyFlight",
    "fly_in_bluesky",
    "policy_input",
]

#: config-file settings :func:`start_bluesky` puts on top of BlueSky's defaults, and why:
#: the compiled geo code gives the reverse bearing wrongly (its detector then sees a conflict
#: from one aircraft only); ``PERF OFF`` crashes and OpenAP caps resolving aircraft near
#: 317 kt TAS, so the legacy model; no plugins (the driver needs none)
BLUESKY_SETTINGS: dict[str, Any] = {
    "prefer_compiled": False,
    "performance_model": "perfbase",
    "enabled_plugins": [],
}
#: the autopilot methods that :class:`BlueSkyTraffic` accepts for ``RMETHH``
_RMETHH = ("BOTH", "HDG", "SPD", "NONE")

_SESSION: dict[str, Any] = {}


class BlueSkyUnavailable(ImportError):
    """``bluesky-simulator`` is not installed (or BlueSky was started with other settings)."""


def start_bluesky(*, workdir: str | Path | None = None):
    """BlueSky, headless and in-process: started on the first call, returned afterwards.

    Args:
        workdir: BlueSky's working folder (it writes its settings copy, a navigation cache
            and output folders there); None for a fresh temporary folder. Never the
            repository: BlueSky fills it with files.

    Returns:
        The ``bluesky`` module, initialised (``bs.sim``, ``bs.traf``, ``bs.stack``).

    Raises:
        BlueSkyUnavailable: ``bluesky-simulator`` is not installed, or BlueSky was started in
            this process with other settings than :data:`BLUESKY_SETTINGS`.

    Example:
        >>> bs = start_bluesky()  # doctest: +SKIP
        >>> bs.settings.prefer_compiled  # doctest: +SKIP
        False
    """
    if _SESSION:
        return _SESSION["bs"]
    try:
        import bluesky as bs
    except ImportError:
        raise BlueSkyUnavailable(
            "BlueSky is not installed: pip install 'bluesky-simulator==1.1.1' (or the "
            "package's extra, pip install 'torchrl-maf[bluesky]')"
        ) from None
    if bs.sim is None:
        from importlib.resources import files

        wd = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="bluesky_"))
        wd.mkdir(parents=True, exist_ok=True)
        # BlueSky reads the config file as Python: its defaults first, then ours on top
        text = (files("bluesky.resources") / "default.cfg").read_text()
        text += "\n# torchrl_maf.bluesky.driver\n" + "".join(
            f"{k} = {v!r}\n" for k, v in BLUESKY_SETTINGS.items()
        )
        cfg_file = wd / "torchrl_maf_settings.cfg"
        cfg_file.write_text(text)
        log = io.StringIO()
        with contextlib.redirect_stdout(log):  # a page of loading messages
            bs.init(mode="sim", detached=True, workdir=str(wd), configfile=str(cfg_file))
        _SESSION["workdir"] = wd
        _SESSION["log"] = log.getvalue()
    bad = {
        k: getattr(bs.settings, k, None)
        for k in ("prefer_compiled", "performance_model")
        if getattr(bs.settings, k, None) != BLUESKY_SETTINGS[k]
    }
    if bad:
        raise BlueSkyUnavailable(
            f"BlueSky was started in this process with {bad}; the driver needs "
            f"{ {k: BLUESKY_SETTINGS[k] for k in bad} } (start it through start_bluesky first)"
        )
    _SESSION["bs"] = bs
    _SESSION.setdefault("workdir", None)
    return bs


class BlueSkyTraffic:
    """E scenarios flown as one BlueSky traffic, stepped ``dt_s`` at a time.

    Resets BlueSky, stacks the settings the export writes at 00:00:00 (``DT``, ``ZONER``,
    ``RSZONER``, ``DTLOOK``, ``ASAS``, ``RESO``) and ``RMETHH`` (``sim.reset()`` does not
    restore it), and creates each aircraft with its exported ``CRE``/``BANK``/``ADDWPT`` right
    after the step that ends at its entry step, so it is at its entry at that step end, as in
    our simulator. Aircraft ``i`` of run ``e`` is ``R<e>AC<i>`` (the runs share one airspace:
    with ``ASAS OFF`` BlueSky's aircraft do not interact, so each run flies as if alone;
    detection needs one run at a time).

    Positions are read in our flat frame (:class:`storm_airspace.bluesky.LatLonMapping`),
    headings as the direction of the ground velocity in that frame (BlueSky's ``gseast``,
    ``gsnorth``; at ``ref_lat=0`` within 0.02 deg of BlueSky's track).

    Args:
        scenarios: the runs (one box size); storms are ignored (BlueSky cannot avoid them).
        config: their family's config (speed, step, separation, turn; default config if
            None), as for the export.
        ref_lat, ref_lon: where the box centre goes; 0, 0 (default) is the near-isometric
            mapping, the reference for comparisons.
        asas, reso: ``ASAS`` (detection) and ``RESO`` (resolution) methods.
        rmethh: MVP's horizontal method (``RMETHH``): ``BOTH`` (BlueSky's default), ``HDG``
            (heading only), ``SPD``, ``NONE``.
        lookahead_s: ``DTLOOK`` (s).
        workdir: BlueSky's working folder on first start (see :func:`start_bluesky`); the
            exported ``.scn`` files are written to ``<workdir>/scenario``.

    Raises:
        ValueError: no scenarios, boxes of different sizes, detection with more than one run,
            or an unknown ``rmethh``.
        BlueSkyUnavailable: BlueSky is not installed.

    Example:
        >>> from storm_airspace.bluesky import preset_scenarios
        >>> cfg, scs = preset_scenarios("paper-n4", seed=0, runs=2)
        >>> traffic = BlueSkyTraffic(scs, cfg)  # doctest: +SKIP
        >>> traffic.step(); traffic.t  # doctest: +SKIP
        1
    """

    def __init__(
        self,
        scenarios: Sequence[Scenario],
        config: AirspaceConfig | None = None,
        *,
        ref_lat: float = 0.0,
        ref_lon: float = 0.0,
        asas: str = "OFF",
        reso: str = "OFF",
        rmethh: str = "BOTH",
        lookahead_s: float = 300.0,
        workdir: str | Path | None = None,
    ) -> None:
        scenarios = list(scenarios)
        if not scenarios or not all(isinstance(s, Scenario) for s in scenarios):
            raise ValueError(
                f"scenarios={scenarios!r:.80} is invalid: expected a non-empty list of "
                "storm_airspace.Scenario"
            )
        sizes = {s.size_nm for s in scenarios}
        if len(sizes) > 1:
            raise ValueError(f"scenarios have boxes of several sizes {sorted(sizes)}: expected one")
        if str(asas).upper() != "OFF" and len(scenarios) > 1:
            raise ValueError(
                f"asas={asas!r} with {len(scenarios)} runs: BlueSky's detector would see the "
                "runs' aircraft as one traffic; fly one run at a time with detection on"
            )
        rmethh = str(rmethh).upper()
        if rmethh not in _RMETHH:
            raise ValueError(f"rmethh={rmethh!r} is invalid: expected one of {_RMETHH}")
        self.bs = bs = start_bluesky(workdir=workdir)
        self.E = len(scenarios)
        self.N = max(s.n_aircraft for s in scenarios)
        self.scenarios = scenarios
        self.cfg = scenarios[0].config(config)
        self.dt_s = float(self.cfg.dt_s)
        self.mapping = LatLonMapping(scenarios[0].size_nm, ref_lat, ref_lon)
        self._cos_ref = math.cos(math.radians(self.mapping.ref_lat))
        folder = Path(bs.resource(bs.settings.scenario_path))
        width = max(3, len(str(self.E - 1)))
        settings: list[str] = []
        self._arrivals: dict[int, list[str]] = {}
        self._where: dict[str, tuple[int, int]] = {}
        for e, sc in enumerate(scenarios):
            path = folder / f"torchrl_maf_run{e:0{width}d}.scn"
            path.write_text(
                scenario_to_scn(
                    sc,
                    config,
                    ref_lat=ref_lat,
                    ref_lon=ref_lon,
                    asas=str(asas).upper(),
                    reso=str(reso).upper(),
                    lookahead_s=lookahead_s,
                    storms=False,
                )
            )
            for _, t, cmd, args in read_scn(path):
                if cmd in ("CRE", "BANK", "ADDWPT"):
                    acid = f"R{e:0{width}d}{args[0]}"
                    self._where[acid] = (e, int(args[0][2:]))
                    step = int(round(t / self.dt_s))
                    line = f"{cmd} {','.join([acid, *args[1:]])}"
                    self._arrivals.setdefault(step, []).append(line)
                elif e == 0:
                    settings.append(f"{cmd} {' '.join(args)}")
        with contextlib.redirect_stdout(io.StringIO()):  # BlueSky's reset messages
            bs.sim.reset()
        for line in [*settings, f"RMETHH {rmethh}"]:
            bs.stack.stack(line)
        bs.stack.process()
        # out of INIT now: BlueSky's first step would not advance without traffic
        bs.sim.op()
        self.t = 0
        self._create(0)

    # ------------------------------------------------------------------ stepping
    def _create(self, step: int) -> None:
        for line in self._arrivals.get(step, ()):
            self.bs.stack.stack(line)
        self.bs.stack.process()

    def step(self) -> None:
        """One ``dt_s`` step of BlueSky, then the aircraft entering at its end."""
        bs = self.bs
        with np.errstate(invalid="ignore", divide="ignore"):  # MVP's vertical 0 / 0
            bs.sim.step()
        self.t += 1
        if abs(bs.sim.simt - self.t * self.dt_s) > 1e-6:
            raise RuntimeError(
                f"BlueSky's clock reads {bs.sim.simt} s after step {self.t} of {self.dt_s} s: "
                "another caller changed its time step or state"
            )
        self._create(self.t)

    def index(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(rows, e, i)``: BlueSky's traffic row of every aircraft of ours it holds."""
        ids = self.bs.traf.id
        got = [(k, *self._where[a]) for k, a in enumerate(ids) if a in self._where]
        if not got:
            z = np.zeros(0, np.int64)
            return z, z, z
        return tuple(np.asarray(v, np.int64) for v in zip(*got, strict=True))

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(pos [E, N, 2] NM, hdg [E, N] rad, present [E, N])`` in our flat frame (NaN and
        False for aircraft BlueSky does not hold)."""
        tr = self.bs.traf
        rows, e, i = self.index()
        pos = np.full((self.E, self.N, 2), np.nan)
        hdg = np.full((self.E, self.N), np.nan)
        present = np.zeros((self.E, self.N), bool)
        if rows.size:
            lat = np.asarray(tr.lat)[rows]
            pos[e, i] = self.mapping.to_xy(lat, np.asarray(tr.lon)[rows])
            # BlueSky moves lon by gseast / (R cos lat): in our frame, x by gseast cos(ref)/cos(lat)
            ve = np.asarray(tr.gseast)[rows] * self._cos_ref / np.cos(np.radians(lat))
            hdg[e, i] = np.arctan2(ve, np.asarray(tr.gsnorth)[rows]) % (2 * np.pi)
            present[e, i] = True
        return pos, hdg, present

    def true_heading_deg(self, hdg: np.ndarray, lat: np.ndarray) -> np.ndarray:
        """BlueSky's true heading (deg) of a heading of our frame (rad) at latitude ``lat``."""
        scale = np.cos(np.radians(lat)) / self._cos_ref
        return np.degrees(np.arctan2(np.sin(hdg) * scale, np.cos(hdg))) % 360.0

    def set_headings(self, hdg: np.ndarray, which: np.ndarray) -> None:
        """Command the headings ``hdg`` [E, N] (our frame, rad) of the aircraft ``which``."""
        rows, e, i = self.index()
        sel = np.asarray(which, bool)[e, i]
        if not sel.any():
            return
        rows, e, i = rows[sel], e[sel], i[sel]
        lat = np.asarray(self.bs.traf.lat)[rows]
        # the HDG command's implementation, with arrays (one stack line per aircraft is slow)
        self.bs.traf.ap.selhdgcmd(rows, self.true_heading_deg(np.asarray(hdg)[e, i], lat))

    def remove(self, which: np.ndarray) -> None:
        """Delete the aircraft ``which`` [E, N] from BlueSky (the ``DEL`` command's
        implementation)."""
        rows, e, i = self.index()
        sel = np.asarray(which, bool)[e, i]
        if sel.any():
            self.bs.traf.delete(rows[sel])


class FlatTraffic:
    """Our own kinematics behind :class:`BlueSkyTraffic`'s interface: the control case.

    Aircraft appear at their entry at the end of their entry step, heading for their exit,
    and each step turn to the commanded heading (at most ``max_turn_deg``) and fly
    ``step_nm`` along it, as :class:`storm_airspace.AirspaceSim` moves them at ``sigma = 0``.
    :func:`fly_in_bluesky` with this traffic must give what our simulator gives alone (the
    tests check it), so any difference BlueSky shows is BlueSky's.

    Example:
        >>> from storm_airspace.bluesky import preset_scenarios
        >>> cfg, scs = preset_scenarios("paper-n4", seed=0, runs=2)
        >>> traffic = FlatTraffic(scs, cfg)
        >>> traffic.step(); traffic.t
        1
    """

    def __init__(self, scenarios: Sequence[Scenario], config: AirspaceConfig | None = None):
        scenarios = list(scenarios)
        self.cfg = scenarios[0].config(config)
        self.E, self.N = len(scenarios), scenarios[0].n_aircraft
        self.entry = np.stack([s.entry for s in scenarios])
        self.exit = np.stack([s.exit for s in scenarios])
        self.entry_step = np.stack([s.entry_step for s in scenarios])
        self.pos = np.full((self.E, self.N, 2), np.nan)
        self.hdg = np.full((self.E, self.N), np.nan)
        self.present = np.zeros((self.E, self.N), bool)
        self._cmd = np.full((self.E, self.N), np.nan)
        self.t = 0
        self._create()

    def _create(self) -> None:
        new = self.entry_step == self.t
        d = self.exit - self.entry
        self.pos[new] = self.entry[new]
        self.hdg[new] = np.arctan2(d[..., 0], d[..., 1])[new] % (2 * np.pi)
        self._cmd[new] = self.hdg[new]
        self.present |= new

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.present
        return (
            np.where(p[..., None], self.pos, np.nan),
            np.where(p, self.hdg, np.nan),
            p.copy(),
        )

    def set_headings(self, hdg: np.ndarray, which: np.ndarray) -> None:
        w = np.asarray(which, bool) & self.present
        self._cmd[w] = np.asarray(hdg)[w]

    def step(self) -> None:
        p = self.present
        lim = math.radians(self.cfg.max_turn_deg)
        dh = np.clip(_wrap(self._cmd - self.hdg), -lim, lim)
        self.hdg = np.where(p, (self.hdg + dh) % (2 * np.pi), self.hdg)
        u = np.stack([np.sin(self.hdg), np.cos(self.hdg)], -1)
        self.pos = np.where(p[..., None], self.pos + self.cfg.step_nm * u, self.pos)
        self.t += 1
        self._create()

    def remove(self, which: np.ndarray) -> None:
        self.present &= ~np.asarray(which, bool)


def policy_input(obs: Sequence[dict], device: str | torch.device = "cpu") -> TensorDict:
    """The TensorDict a policy of ours reads, from ``AirspaceSim.observe()`` dicts of runs
    (one or more scenarios each), stacked: ``("agents", "observation" | "action_mask" |
    "active")`` and ``"state"``, with the env's shapes and dtypes.

    Example:
        >>> from storm_airspace import AirspaceSim, AirspaceConfig
        >>> sim = AirspaceSim(AirspaceConfig(n_aircraft=3), seed=0); sim.reset()
        >>> td = policy_input([sim.observe(), sim.observe()])
        >>> td["agents", "observation"].shape[:2], td["state"].shape[0]
        (torch.Size([2, 3]), 2)
    """
    cat = {k: np.concatenate([o[k] for o in obs]) for k in obs[0]}
    E, N = cat["active"].shape
    t = lambda x: torch.as_tensor(np.ascontiguousarray(x), device=device)  # noqa: E731
    agents = TensorDict(
        {
            "observation": t(cat["observation"]),
            "action_mask": t(cat["action_mask"]),
            "active": t(cat["active"][..., None]),
        },
        batch_size=(E, N),
        device=device,
    )
    return TensorDict(
        {keys.GROUP: agents, keys.STATE: t(cat["state"])}, batch_size=(E,), device=device
    )


@dataclass
class BlueSkyFlight:
    """What :func:`fly_in_bluesky` measured.

    Attributes:
        metrics: per-aircraft metrics [runs, N] of the shadow simulators (``outcome``,
            ``first_violation``, ``flown_nm``, ``straight_nm``, ``heading_changes``), as
            ``AirspaceSim.metrics()``, so ``storm_airspace.Outcome`` codes.
        steps: steps flown until every run was done.
        sync_error_nm: largest distance between a shadow aircraft's step end and BlueSky's.
        turn_error_deg: largest difference between a commanded and a flown turn.
        wall_s: wall time of the flight.
        extra: free-form additions (the setting).
    """

    metrics: dict[str, np.ndarray]
    steps: int
    sync_error_nm: float
    turn_error_deg: float
    wall_s: float
    extra: dict = field(default_factory=dict)


def fly_in_bluesky(
    policy: Callable[[TensorDict], TensorDict],
    scenarios: Sequence[Scenario],
    config: AirspaceConfig | None = None,
    *,
    ref_lat: float = 0.0,
    ref_lon: float = 0.0,
    traffic: Any = None,
    device: str | torch.device = "cpu",
) -> BlueSkyFlight:
    """Fly ``scenarios`` in BlueSky with ``policy`` choosing every heading change, judged by our
    simulator (see the module docstring for the loop and what it approximates).

    Args:
        policy: a TensorDict policy of the env's keys (e.g. ``load_pretrained_policy(
            "iddpg_maf")``, actor and filter; or a planner), run deterministically.
        scenarios: the runs (storms included: our simulator holds them).
        config: their family's config (e.g. ``preset_config("paper-n8")``), ``sigma = 0``.
        ref_lat, ref_lon: where the box centre goes in BlueSky.
        traffic: the traffic to fly instead of a new :class:`BlueSkyTraffic` (an object with
            its ``state``, ``set_headings``, ``step`` and ``remove``), e.g. a stand-in with
            our own kinematics in tests.
        device: torch device of the policy's inputs.

    Returns:
        The :class:`BlueSkyFlight`.

    Raises:
        ValueError: ``sigma > 0``, no scenarios, or BlueSky's traffic and ours disagree on
            which aircraft fly.
        BlueSkyUnavailable: BlueSky is not installed (and no ``traffic`` was given).

    Example:
        >>> from storm_airspace.bluesky import preset_scenarios
        >>> from torchrl_maf.policies import load_pretrained_policy
        >>> cfg, scs = preset_scenarios("paper-n8", seed=0, runs=4)
        >>> flight = fly_in_bluesky(load_pretrained_policy("iddpg_maf"), scs, cfg)  # doctest: +SKIP
        >>> flight.metrics["outcome"].shape  # doctest: +SKIP
        (4, 8)
    """
    scenarios, base = _check_flight(scenarios, config)
    tic = time.perf_counter()
    shadows = Shadows(scenarios, base)
    if traffic is None:
        traffic = BlueSkyTraffic(scenarios, base, ref_lat=ref_lat, ref_lon=ref_lon)
    with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
        steps = _fly(policy, shadows, traffic, device)
    return BlueSkyFlight(
        metrics=shadows.metrics(),
        steps=steps,
        sync_error_nm=shadows.sync_nm,
        turn_error_deg=math.degrees(shadows.turn_err),
        wall_s=time.perf_counter() - tic,
        extra={"ref_lat": ref_lat, "ref_lon": ref_lon, "runs": shadows.E},
    )


def _check_flight(
    scenarios: Sequence[Scenario], config: AirspaceConfig | None
) -> tuple[list[Scenario], AirspaceConfig]:
    """The scenarios (a list) and config of :func:`fly_in_bluesky`, checked (ValueError)."""
    scenarios = list(scenarios)
    if not scenarios:
        raise ValueError("scenarios=[] is invalid: expected at least one scenario")
    counts = sorted({s.n_aircraft for s in scenarios})
    if len(counts) > 1:
        raise ValueError(f"scenarios have {counts} aircraft: expected one aircraft count")
    base = config or AirspaceConfig()
    if base.sigma > 0:
        raise ValueError(
            f"config sigma={base.sigma!r}: position noise has no BlueSky counterpart; fly sigma=0"
        )
    return scenarios, base


def _fly(policy, shadows: Shadows, traffic: Any, device: str | torch.device) -> int:
    """The loop of :func:`fly_in_bluesky` (the module docstring's four points), until every
    run is done or the step cap; returns the steps flown."""
    turn = shadows.turn
    steps = 0
    cap = shadows.cfg.episode_steps + 1
    pos, hdg, present = traffic.state()
    while not shadows.done() and steps < cap:
        active = shadows.sync(pos, hdg, present, steps)
        td = policy(policy_input(shadows.observe(), device))
        a = td.get(keys.ACTION)[..., 0].detach().to("cpu", torch.float64).numpy()
        a = np.where(active, np.clip(a, -1.0, 1.0), 0.0)
        start_pos = pos.copy()
        start_hdg = np.where(active, hdg, 0.0)
        traffic.set_headings(start_hdg + a * turn, active)
        traffic.step()
        pos, hdg, present = traffic.state()
        steps += 1
        gone = shadows.step(active, a, start_pos, start_hdg, pos, present)
        if gone.any():
            traffic.remove(gone)
            present = present & ~gone
    return steps
