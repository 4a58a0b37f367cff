"""The ``state.info`` of the delay transform (:mod:`dadac_envs.delay`).

Keys (all present at reset and after every step, fixed dtypes):

  ``obs_age``      int32    steps since the held observation was created
  ``action_age``   int32    steps since the applied action was sent
  ``true_obs``     float32  [obs_size] observation of the current simulator state
  ``env_reward``   float32  the simulator's reward this step (0 while frozen)
  ``env_terminated``, ``env_truncated`` float32  the simulator's own flags after
                   this step (undelayed; they stay 1 while it is frozen)
  ``env_stepped``  float32  1 when physics advanced this step, 0 while frozen
                   (and at reset): the undelayed transition is a real one
  ``terminated``   float32  flag in the delivered packet (agent side)
  ``truncated``    float32  time-limit flag in the delivered packet (agent side)
  ``next_obs``     float32  delivered observation before any auto-reset
  ``next_true_obs`` float32 simulator observation before any auto-reset
  ``action_history`` float32 [H, action_size] last H actions sent, oldest
                   first (after step t it ends with a_t), only when H > 0
  ``next_action_history`` the same before any auto-reset, only when H > 0
  ``obs_delay_sample``, ``action_delay_sample`` int32, the delays drawn for
                   this step's two packets, only with ``record_delays=True``
  ``obs_link``, ``action_link`` int32, a Markov channel's link state (the
                   one its next packet is sent in: the initial one at an
                   explicit reset, it runs on across episodes), only with
                   ``record_delays=True`` and for a Markov channel
  ``obs_action_age`` int32  the held packet's creation step minus the send
                   step of the action that produced it (the action applied in
                   the physics step that made it), only with ``packet_ages=True``;
                   ``obs_age + obs_action_age`` is that action's age now
  ``next_obs_age``, ``next_obs_action_age`` the two ages before any auto-reset,
                   only with ``packet_ages=True``
  ``obs_lost``, ``action_lost`` int32, with packet loss on the stream: 1
                   when a packet of it was found lost this step, i.e. its
                   slot came round again (``K + 1`` steps after it was sent)
                   and it had not arrived; 0 otherwise and at reset
  ``obs_loss_sample``, ``action_loss_sample`` int32, 1 when this step's
                   packet of the stream is lost, only with ``record_delays=True``
                   and loss on the stream
  ``sensor_ages``  int32    [G] with sensor groups: per group (in the order
                   of ``DelayWrapper.sensor_groups``), steps since its held
                   packet was created (its ``obs_age``)
  ``sensor_delay_samples`` int32 [G] the groups' delays drawn this step, only
                   with ``record_delays=True`` and sensor groups
  ``obs_arrivals`` int32    [K_o + 1] entry ``d``: how many observation packets
                   reached the agent this step (arrival step ``t``) with delay
                   ``d`` (arrival minus creation step); zeros at reset
  ``action_arrivals`` int32 [K_a + 1] the same for the action packets that
                   reached the simulator this step

``K_o`` and ``K_a`` are the largest delays of the two ring buffers (their
sizes minus one; ``K_o`` covers both observation distributions when the
delay switches). The arrival counts are what a real agent can measure of the
delays: each arriving packet carries its send stamp. Every packet that
arrives counts, also one that is dropped because it is older than the packet
already held (or than the action already applied); the initial observation
(created at step -1, delivered at once) is not a delayed packet and never
counts. On a real system the agent reads the observation arrivals when they
happen, but learns the action arrivals only one observation later, from the
simulator's packets, which carry the send stamps of the actions it applied;
here both are reported in the step they happen. The counts are taken from
the step's ring buffers before any auto-reset, and packets still in flight
when an episode ends are discarded with the queues and never counted: the
arrivals are censored at each episode end, which slightly favours short
delays (a long-delayed packet is more likely to be still in flight). Over a
run with no episode end, the counts of each delay add up exactly to the
number of packets drawn with that delay that have arrived.

With auto-reset, ``obs``, ``obs_age``, ``action_age``, ``true_obs`` and
``action_history`` describe the state after the reset (the new episode's
first observation, ages 0, zero history); ``reward``, ``done``,
``env_reward``, the ``env_*`` flags, ``terminated``, ``truncated`` and the
``next_*`` keys describe the transition that just ended. When ``done`` is 0
the ``next_*`` keys equal their current counterparts.
"""

from __future__ import annotations

import jax.numpy as jnp

from dadac_jax.core import env_info

from .delay_queues import DelayQueues
from .sensor_queues import sensor_ages

__all__ = ["STEP_INFO_KEYS", "held_packet_ages", "step_info"]

#: The ``info`` keys that describe the step just taken, not the state after
#: it (:mod:`dadac_jax.core.env_info`): a transition reads these, and every
#: ``next_*`` key, from the state *after* the step, and the other keys from
#: the state it acted in.
STEP_INFO_KEYS = env_info.STEP_FIELDS

_F32 = jnp.float32
_I32 = jnp.int32


def held_packet_ages(q: DelayQueues, t_now):
    """``(obs_age, obs_action_age)`` of the packet held in ``q`` after step
    ``t_now``; None without packet ages."""
    if q.held_act_sent is None:
        return None
    return ((t_now - q.held_sent).astype(_I32), (q.held_sent - q.held_act_sent).astype(_I32))


def step_info(q: DelayQueues, *, history: int, record_delays: bool, packet_ages: bool,
              env_reward, env_flags, terminated, truncated, next_obs, next_true_obs,
              next_history, d_o, d_a, next_ages, obs_arrivals, action_arrivals,
              losses=None, d_sensors=None) -> dict:
    """The ``info`` of the state whose queues are ``q`` (after any auto-reset).

    ``history``: H (the ``*action_history`` keys only when H > 0);
    ``record_delays``: also the two delays drawn (``d_o``, ``d_a``) and the
    link states of Markov channels;
    ``packet_ages``: also the held packet's ``obs_action_age`` and, from
    ``next_ages`` (:func:`held_packet_ages` before any reset), the ``next_*`` ages;
    ``env_flags``: the simulator's (terminated, truncated, stepped);
    ``losses``: the lost-packet counts (``obs_lost``, ``action_lost``) of
    the streams that lose packets; ``d_sensors``: the sensor groups' delays
    drawn (with ``record_delays``)."""
    t_now = q.t - 1  # index of the step just taken (-1 at reset)
    info = dict(
        obs_age=(t_now - q.held_sent).astype(_I32),
        action_age=(t_now - q.applied_sent).astype(_I32),
        true_obs=jnp.asarray(q.sim["obs"], _F32),
        env_reward=jnp.asarray(env_reward, _F32),
        env_terminated=jnp.asarray(env_flags[0], _F32),
        env_truncated=jnp.asarray(env_flags[1], _F32),
        env_stepped=jnp.asarray(env_flags[2], _F32),
        terminated=jnp.asarray(terminated, _F32),
        truncated=jnp.asarray(truncated, _F32),
        next_obs=jnp.asarray(next_obs, _F32),
        next_true_obs=jnp.asarray(next_true_obs, _F32),
        obs_arrivals=jnp.asarray(obs_arrivals, _I32),
        action_arrivals=jnp.asarray(action_arrivals, _I32),
    )
    info.update(losses or {})
    if q.sensors is not None:
        info["sensor_ages"] = sensor_ages(q.sensors, t_now)
        if record_delays:
            info["sensor_delay_samples"] = jnp.asarray(d_sensors, _I32)
    if history:
        info["action_history"] = q.history
        info["next_action_history"] = next_history
    if packet_ages:
        info["obs_action_age"] = (q.held_sent - q.held_act_sent).astype(_I32)
        info["next_obs_age"], info["next_obs_action_age"] = next_ages
    if record_delays:
        info["obs_delay_sample"] = jnp.asarray(d_o, _I32)
        info["action_delay_sample"] = jnp.asarray(d_a, _I32)
        if q.obs_link is not None:
            info["obs_link"] = q.obs_link
        if q.act_link is not None:
            info["action_link"] = q.act_link
    return info
