"""The outcome of an aircraft: one enum, one spelling per outcome (imports neither numpy nor torch).

The integer codes are what the simulator stores in ``AirspaceSim.outcome`` and the TorchRL env
publishes as ``("agents", "outcome")``; :attr:`Outcome.key` is the spelling used as a key
everywhere else (evaluation result files, tables, metrics dicts).
"""

from __future__ import annotations

import enum

__all__ = ["Outcome", "FINAL_OUTCOMES", "OUTCOMES"]


class Outcome(enum.IntEnum):
    """How an aircraft ended (``FLYING`` while it flies or waits for its entry step).

    Members are ints, so they compare with the simulator's integer arrays directly.

    Example:
        >>> Outcome.REACHED == 1, Outcome(4).key, Outcome.from_key("storm_los").label
        (True, 'left_airspace', 'storm LOS')
    """

    FLYING = 0  # or waiting for its entry step
    REACHED = 1
    AIRCRAFT_LOS = 2
    STORM_LOS = 3
    LEFT_AIRSPACE = 4
    TIMEOUT = 5

    @property
    def key(self) -> str:
        """The one spelling of this outcome as a key (``"left_airspace"``, ...)."""
        return self.name.lower()

    @property
    def label(self) -> str:
        """A short human label for figures and tables (``"aircraft LOS"``, ...)."""
        return self.key.replace("_los", " LOS").replace("_", " ")

    @property
    def is_los(self) -> bool:
        """Whether this outcome is a loss of separation (aircraft or storm)."""
        return self in (Outcome.AIRCRAFT_LOS, Outcome.STORM_LOS)

    @classmethod
    def from_key(cls, key: str) -> Outcome:
        """The member whose :attr:`key` is ``key``; an unknown key raises ValueError."""
        for o in cls:
            if o.key == key:
                return o
        raise ValueError(f"unknown outcome key {key!r}; allowed: {[o.key for o in cls]}")


#: the outcomes an aircraft can end with (all but FLYING), in table order; they partition the
#: aircraft-runs of an evaluation
FINAL_OUTCOMES: tuple[Outcome, ...] = tuple(o for o in Outcome if o is not Outcome.FLYING)

#: outcome code -> key, as published in ``("agents", "outcome")`` (plain ints and strings)
OUTCOMES: dict[int, str] = {int(o): o.key for o in Outcome}
