"""Every TensorDict key of the package, declared once (a leaf module: imports nothing).

The env writes these keys, the filters, planners, builders and losses read them, and
evaluation steps on them. Per-aircraft entries live in the group :data:`GROUP`
(batch ``[num_envs, n_aircraft]``); the scenario-level ones at the root (batch
``[num_envs]``). See docs/environment.md for shapes and meaning.

Example:
    >>> from torchrl_maf import keys
    >>> keys.ACTION
    ('agents', 'action')
    >>> keys.agents("my_extra")
    ('agents', 'my_extra')
"""

from __future__ import annotations

__all__ = [
    "GROUP",
    "agents",
    "OBSERVATION",
    "ACTION",
    "ACTION_RAW",
    "INTENT",
    "ACTION_MASK",
    "ACTIVE",
    "OUTCOME",
    "REWARD",
    "COST",
    "AGENT_DONE",
    "AGENT_TERMINATED",
    "AGENT_TRUNCATED",
    "STATE",
    "DONE",
    "TERMINATED",
    "TRUNCATED",
    "STATE_ACTION_VALUE",
    "STATE_ACTION_COST_VALUE",
    "LEARNING_REWARD",
]

#: the multi-agent group: one entry per aircraft
GROUP = "agents"


def agents(name: str) -> tuple[str, str]:
    """The key of a per-aircraft entry ``name`` (``(GROUP, name)``)."""
    return (GROUP, name)


# ---- written by the env (per aircraft)
#: [E, N, obs] local observation
OBSERVATION = agents("observation")
#: [E, N, 12] 0 unsafe, 0.5 undesired, 1 desired heading bin
ACTION_MASK = agents("action_mask")
#: [E, N, 1] bool: the aircraft has entered and not finished
ACTIVE = agents("active")
#: [E, N, 1] int64 code of ``storm_airspace.Outcome``
OUTCOME = agents("outcome")
#: [E, N, 1] Eq. 12 reward (in ``"next"``)
REWARD = agents("reward")
#: [E, N, 1] 1 in a step with a loss of separation
COST = agents("cost")
#: [E, N, 1] per-aircraft flags, True once the aircraft has finished (observations, not
#: done keys: a finished aircraft must not reset the scenario it belongs to)
AGENT_DONE = agents("done")
AGENT_TERMINATED = agents("terminated")
AGENT_TRUNCATED = agents("truncated")

# ---- written by training (per aircraft)
#: [E, N, 1] the reward the critics learn from (in ``"next"``): Eq. 12 minus the leave
#: penalty (torchrl_maf.training.LeavePenalty, a collector postproc)
LEARNING_REWARD = agents("learning_reward")

# ---- written by the policy (per aircraft)
#: [E, N, 1] heading change in [-1, 1] (after the filter, if any)
ACTION = agents("action")
#: [E, N, 1] the action as the actor proposed it, before the filter
ACTION_RAW = agents("action_raw")
#: [E, N, 1] what a goal-naming actor asks for, in [-1, 1] (the rule-residual actor: an
#: offset from the safe-bin rule's target heading), before it is turned into ``ACTION``
INTENT = agents("intent")

# ---- written by the critics (per aircraft)
#: the reward critic's Q value
STATE_ACTION_VALUE = agents("state_action_value")
#: the cost critic's Q value (the Lagrangian loss reads it)
STATE_ACTION_COST_VALUE = agents("state_action_cost_value")

# ---- scenario level (root of the TensorDict)
#: [E, state] global state for centralised critics and the classical planners
STATE = "state"
#: [E, 1] the whole scenario finished (truncated when the step cap ended it)
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
