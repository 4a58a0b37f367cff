"""The sensor groups' packet queues of the delay transform
(:mod:`dadac_envs.delay`): one ring buffer per group
(:class:`dadac_jax.core.delays.SensorGroup`), beside the observation ring.

Per agent step ``t``, after the observation packet is sent, each group sends
its components of the simulator's observation as a packet of its own, with a
delay drawn from its distribution (a Markov group's from its link state's
PMF). The agent holds, per group, the newest arrived packet (the rules of the
observation stream: older late arrivals are dropped, nothing new keeps the
held one), and the delivered observation is the observation channel's with
each group's components replaced by its held packet's. The reward and the
episode flags travel with the observation channel alone; a group's packets
in flight when the agent's episode ends are discarded with the other queues.

Each group's uniforms come from ``fold_in`` of the step's draw key with
:data:`SENSOR_STREAM` (delays, then link moves), so a run without groups
draws what it drew before they existed.
"""

from __future__ import annotations

from typing import Optional, Sequence

import jax
import jax.numpy as jnp
from flax import struct

from dadac_jax.core import delays as delays_lib

from .delay_queues import draw_delay, first_link, newest_arrived, next_link

__all__ = ["SensorQueue", "SENSOR_STREAM", "empty_sensors", "step_sensors", "stitch",
           "sensor_ages", "keep_links"]

_F32 = jnp.float32
_I32 = jnp.int32
#: ``fold_in`` data of the groups' uniforms.
SENSOR_STREAM = 0x5E45


@struct.dataclass
class SensorQueue:
    """One group's ring (``max_delay + 1`` slots indexed by creation step
    modulo the size) and held packet (one env, unbatched)."""

    buf: jax.Array        # f32 [K_g+1, n_g]
    sent: jax.Array       # i32 [K_g+1], creation step, -1 = empty
    arrive: jax.Array     # i32 [K_g+1]
    held: jax.Array       # f32 [n_g], the components the agent holds
    held_sent: jax.Array  # i32, their creation step (-1 = the initial observation)
    link: Optional[jax.Array] = None  # i32, a Markov group's link state (runs on across episodes)


def _markov(groups) -> bool:
    return any(isinstance(g.delay, delays_lib.MarkovDelay) for g in groups)


def empty_sensors(obs, groups: Sequence, key=None, links=None) -> tuple:
    """Each group's queue at a new episode whose first observation is
    ``obs``: the ring empty, the observation's components held. A Markov
    group's link state is ``links[i]`` (its state running on) or, at an
    explicit reset, drawn from its stationary distribution with a uniform of
    ``key``'s own stream."""
    if links is None and key is not None and _markov(groups):
        u = jax.random.uniform(jax.random.fold_in(key, SENSOR_STREAM), (len(groups),), _F32)
        links = [first_link(g.delay, u[i]) if isinstance(g.delay, delays_lib.MarkovDelay) else None
                 for i, g in enumerate(groups)]
    out = []
    for i, g in enumerate(groups):
        slots = g.delay.max_delay + 1
        out.append(SensorQueue(
            buf=jnp.zeros((slots, g.size), _F32), sent=jnp.full((slots,), -1, _I32),
            arrive=jnp.zeros((slots,), _I32), held=jnp.asarray(obs[g.start:g.stop], _F32),
            held_sent=jnp.full((), -1, _I32), link=None if links is None else links[i]))
    return tuple(out)


def keep_links(reset: tuple, running: tuple) -> tuple:
    """``reset``'s queues with the link states of ``running`` (a link runs on across episodes)."""
    return tuple(r.replace(link=s.link) for r, s in zip(reset, running))


def step_sensors(queues: tuple, groups: Sequence, t, obs, key) -> tuple:
    """Step ``t``: each group sends its components of ``obs`` with a delay
    drawn from one uniform of ``key``'s group stream, takes its newest
    arrived packet, and a Markov group's link moves (one more uniform).
    Returns ``(queues, delays drawn [G])``."""
    n = len(groups)
    u = jax.random.uniform(jax.random.fold_in(key, SENSOR_STREAM), (2 * n,), _F32)
    out, drawn = [], []
    for i, (q, g) in enumerate(zip(queues, groups)):
        slots = g.delay.max_delay + 1
        d = draw_delay(g.delay, u[i], q.link)
        slot = jnp.arange(slots, dtype=_I32) == t % slots
        buf = q.buf.at[t % slots].set(jnp.asarray(obs[g.start:g.stop], _F32))
        sent = jnp.where(slot, t, q.sent)
        arrive = jnp.where(slot, t + d, q.arrive)
        j, found, held_sent = newest_arrived(sent, arrive, t, q.held_sent)
        held = jnp.where(found, buf[j], q.held)
        link = None if q.link is None else next_link(g.delay, q.link, u[n + i])
        out.append(SensorQueue(buf, sent, arrive, held, held_sent, link))
        drawn.append(d)
    return tuple(out), jnp.stack(drawn).astype(_I32)


def stitch(obs, queues: tuple, groups: Sequence):
    """The delivered observation: ``obs`` (the observation channel's) with
    each group's components its held packet's."""
    for q, g in zip(queues, groups):
        obs = obs.at[g.start:g.stop].set(q.held)
    return obs


def sensor_ages(queues: tuple, t_now) -> jax.Array:
    """int32 ``[G]``: per group, steps since its held packet was created."""
    return jnp.stack([t_now - q.held_sent for q in queues]).astype(_I32)
