"""What a delayed env reports in ``state.info``: the contract, defined once.

The delay transform (:class:`envs.delay.DelayWrapper`) writes these keys; the
trainer stores the ones a learner asks for (``Learner.replay_fields``) as
replay ``extras``; the learner and the baselines read them back. Each key is
a :class:`Field` that says what it describes:

* ``"state"``: the state the agent acts on (read from the state the action
  was chosen in: ``obs_age``, ``true_obs``, ``action_history``, ...);
* ``"step"``: the step just taken (read from the step's result, before any
  automatic reset: the rewards and flags, the ``next_*`` values).

A ``"step"`` field can be the *next* value of a ``"state"`` one
(``next_true_obs`` of ``true_obs``): the learner hands it to the actor's
input under the state field's name when it builds the input at the next
observation (:func:`at_next`).

This module imports nothing of the project: the env package and the learner
both read it (imports run one way: ``dadac_jax``'s assembly modules import
``envs``, which imports only this module, :mod:`dadac_jax.core.delays` and
:mod:`dadac_jax.core.validation`).
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Optional

__all__ = ["Field", "FIELDS", "BY_NAME", "STEP_FIELDS", "describes_step", "next_of", "at_state",
           "at_next"]


class Field(NamedTuple):
    """One ``state.info`` key.

    Attributes:
      name: the key.
      describes: ``"state"`` or ``"step"`` (module docstring).
      next_of: for a ``"step"`` field that is the pre-reset next value of a
        ``"state"`` field, that field's name.
      optional: present only when the env is asked for it
        (``action_history=H > 0``, ``record_delays=True``, ``packet_ages=True``).
      doc: what it holds.
    """

    name: str
    describes: str
    next_of: Optional[str] = None
    optional: bool = False
    doc: str = ""


FIELDS = (
    Field("obs_age", "state", doc="steps since the held observation was created"),
    Field("action_age", "state", doc="steps since the applied action was sent"),
    Field("true_obs", "state", doc="the simulator's current, undelayed observation"),
    Field("action_history", "state", optional=True,
          doc="the last H actions sent, oldest first [H, A]"),
    Field("obs_action_age", "state", optional=True,
          doc="steps from the send of the action that produced the held observation to the "
              "observation's creation (packet_ages=True)"),
    Field("env_reward", "step", doc="the simulator's reward this step (0 while frozen)"),
    Field("env_terminated", "step", doc="the simulator's own termination flag after the step"),
    Field("env_truncated", "step", doc="the simulator's own time-limit flag after the step"),
    Field("env_stepped", "step", doc="1 if physics advanced this step, 0 while frozen"),
    Field("terminated", "step", doc="the termination flag of the delivered packet"),
    Field("truncated", "step", doc="the time-limit flag of the delivered packet"),
    Field("next_obs", "step", doc="the delivered observation before any auto-reset"),
    Field("next_true_obs", "step", next_of="true_obs",
          doc="the simulator's observation before any auto-reset"),
    Field("next_action_history", "step", next_of="action_history", optional=True,
          doc="the action history after this step's action, before any reset"),
    Field("next_obs_age", "step", next_of="obs_age", optional=True,
          doc="obs_age before any reset (packet_ages=True)"),
    Field("next_obs_action_age", "step", next_of="obs_action_age", optional=True,
          doc="obs_action_age before any reset (packet_ages=True)"),
    Field("obs_arrivals", "step",
          doc="per delay d, the observation packets that reached the agent this step with "
              "delay d [K_o + 1] (before any reset)"),
    Field("action_arrivals", "step",
          doc="per delay d, the action packets that reached the simulator this step with "
              "delay d [K_a + 1] (before any reset)"),
    Field("obs_lost", "step", optional=True,
          doc="1 when an observation packet was found lost this step (not arrived when its "
              "slot came round, K_o + 1 steps after it was sent); with observation loss"),
    Field("action_lost", "step", optional=True,
          doc="the same for the action packets; with action loss"),
    Field("obs_delay_sample", "step", optional=True, doc="the observation delay drawn this step"),
    Field("action_delay_sample", "step", optional=True, doc="the action delay drawn this step"),
    Field("obs_loss_sample", "step", optional=True,
          doc="1 when this step's observation packet is lost (record_delays=True, with loss)"),
    Field("action_loss_sample", "step", optional=True,
          doc="1 when this step's action packet is lost (record_delays=True, with loss)"),
    Field("sensor_ages", "state", optional=True,
          doc="with sensor groups: per group, steps since its held packet was created [G]"),
    Field("sensor_delay_samples", "step", optional=True,
          doc="with sensor groups: the groups' delays drawn this step [G] (record_delays=True)"),
    Field("obs_link", "state", optional=True,
          doc="a Markov observation channel's link state, the one its next packet is sent in "
              "(record_delays=True)"),
    Field("action_link", "state", optional=True,
          doc="a Markov action channel's link state, the one its next packet is sent in "
              "(record_delays=True)"),
)

#: ``name -> Field``.
BY_NAME = {f.name: f for f in FIELDS}
#: The fields that describe the step just taken.
STEP_FIELDS = tuple(f.name for f in FIELDS if f.describes == "step")


def _field(name: str) -> Field:
    if name not in BY_NAME:
        raise ValueError(f"{name!r} is not a delayed-env info field; valid: {', '.join(BY_NAME)}")
    return BY_NAME[name]


def describes_step(name: str) -> bool:
    """Whether ``info[name]`` is read from the step's result (else from the
    state acted on)."""
    return _field(name).describes == "step"


def next_of(name: str) -> Optional[str]:
    """The state field whose next value ``name`` holds, or None."""
    return _field(name).next_of


def at_state(extras: Mapping) -> dict:
    """The fields of ``extras`` that the actor's input at the state acted on
    reads (every field that is not another's next value)."""
    return {k: v for k, v in extras.items() if next_of(k) is None}


def at_next(extras: Mapping) -> dict:
    """What the actor's input at the next observation reads: the state
    fields, each replaced by its next value where ``extras`` holds one."""
    out = at_state(extras)
    out.update({next_of(k): v for k, v in extras.items() if next_of(k) is not None})
    return out
