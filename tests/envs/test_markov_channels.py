"""Markov channels on both env paths (the jittable transform and the host
wrapper): the delays each path draws follow the channel's law, checked
against the law itself in plain Python: the delay PMF of the link state the
packet was sent in, the link's transition frequencies and its time in each
state; the link runs on across episodes; an independent channel with the
same marginal has the marginal and none of the correlation."""

from __future__ import annotations

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dadac_envs as envs
from dadac_jax.core import delays
from dadac_envs.gymnasium_delay import DelayedEnv, MarkovChannel
from dadac_envs.host import delayed_env

#: The action channel: link state 0 delivers at once, state 1 after 2 steps.
ACTION = "markov:fixed:0/fixed:2@0.8,0.2/0.4,0.6"
OBS = "bursty_link"
N_ENVS = 40  # envs on the JAX path
STEPS = 14_000  # packets per channel


def _jax_draws(obs_delay, action_delay, episode_length=200, steps=STEPS, seed=0):
    """Per env, the link state each step's packets were sent in and their
    delays: ``{channel: (links [N, T], delays [N, T])}``."""
    T = steps // N_ENVS
    env = envs.make("pendulum", obs_delay=obs_delay, action_delay=action_delay,
                    episode_length=episode_length, record_delays=True)
    s0 = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), N_ENVS))

    def step(s, _):
        s = jax.vmap(env.step)(s, jnp.zeros((N_ENVS, env.action_size)))
        return s, {k: v for k, v in s.info.items() if k.endswith(("_link", "_delay_sample"))}

    _, info = jax.jit(lambda s: jax.lax.scan(step, s, None, length=T))(s0)
    out = {}
    for ch in ("obs", "action"):
        if f"{ch}_link" in info:  # the state a packet is sent in: the one after the step before
            after = np.asarray(info[f"{ch}_link"]).T
            links = np.concatenate([np.asarray(s0.info[f"{ch}_link"])[:, None], after[:, :-1]], 1)
        else:
            links = None
        out[ch] = (links, np.asarray(info[f"{ch}_delay_sample"]).T)
    return out


def _host_draws(obs_delay, action_delay, episode_length=200, steps=STEPS, seed=0):
    """The same from the host wrapper over ``steps`` steps of one env."""
    make = lambda: gym.make("Pendulum-v1", max_episode_steps=episode_length)  # noqa: E731
    env = delayed_env(make, obs_delay=obs_delay, action_delay=action_delay, record_delays=True)
    _, info = env.reset(seed=seed)
    rows = {ch: ([info.get(f"{ch}_link")], []) for ch in ("obs", "action")}
    for _ in range(steps):
        _, _, term, trunc, info = env.step(np.zeros(1, np.float32))
        for ch, (links, drawn) in rows.items():
            links.append(info.get(f"{ch}_link"))
            drawn.append(info[f"{ch}_delay_sample"])
        if term or trunc:
            env.reset()
    return {ch: (None if links[0] is None else np.asarray(links[:-1])[None],
                 np.asarray(drawn)[None]) for ch, (links, drawn) in rows.items()}


def _check_law(channel: delays.MarkovDelay, links, drawn, tol=0.035):
    """The draws against the channel's law (plain numpy counting)."""
    pmfs, p = np.asarray(channel.pmfs, np.float64), np.asarray(channel.transition, np.float64)
    k = pmfs.shape[1]
    for s in range(channel.states):
        mine = drawn[links == s]
        assert mine.size > 1500, (s, mine.size)
        np.testing.assert_allclose(np.bincount(mine, minlength=k) / mine.size, pmfs[s], atol=tol,
                                   err_msg=f"the delays drawn in link state {s}")
    counts = np.zeros_like(p)
    np.add.at(counts, (links[:, :-1].ravel(), links[:, 1:].ravel()), 1)
    np.testing.assert_allclose(counts / counts.sum(1, keepdims=True), p, atol=tol,
                               err_msg="the link's transitions")
    np.testing.assert_allclose(np.bincount(links.ravel(), minlength=len(p)) / links.size,
                               channel.stationary, atol=tol, err_msg="the link's time per state")
    np.testing.assert_allclose(np.bincount(drawn.ravel(), minlength=k) / drawn.size, channel.pmf,
                               atol=tol, err_msg="the marginal")


def _stays_long(drawn, long=5):
    """P(the next delay is long | this one is long): the channel's memory."""
    now, nxt = drawn[:, :-1] >= long, drawn[:, 1:] >= long
    return (now & nxt).sum() / now.sum()


@pytest.mark.parametrize("draws", [_jax_draws, _host_draws], ids=["jax", "host"])
def test_each_packet_draws_from_its_link_states_pmf_and_the_link_follows_its_chain(draws):
    got = draws(OBS, ACTION)
    for ch, spec in (("obs", OBS), ("action", ACTION)):
        _check_law(delays.get(spec), *got[ch])
    # bursty: a long delay is followed by a long one 3/4 of the time (the
    # link stays congested), against 1/6 for independent draws
    assert _stays_long(got["obs"][1]) == pytest.approx(0.75, abs=0.03)
    iid = draws("iid:" + OBS, None, steps=STEPS // 2)["obs"]
    assert iid[0] is None  # no link state
    np.testing.assert_allclose(np.bincount(iid[1].ravel(), minlength=10) / iid[1].size,
                               delays.get(OBS).pmf, atol=0.02)
    assert _stays_long(iid[1]) == pytest.approx(1 / 6, abs=0.03)


@pytest.mark.parametrize("draws", [_jax_draws, _host_draws], ids=["jax", "host"])
def test_the_link_runs_on_across_episodes(draws):
    """A sticky link (it changes state once in 200 steps) under episodes of
    4 steps: drawn afresh each episode it would change at every other
    episode end."""
    sticky = "markov:fixed:1/fixed:3@0.995,0.005/0.005,0.995"
    links, drawn = draws(sticky, None, episode_length=4, steps=4000)["obs"]
    np.testing.assert_array_equal(drawn, np.where(links == 0, 1, 3))
    changes = (links[:, 1:] != links[:, :-1]).mean()
    assert changes < 0.012, changes


def test_the_host_wrapper_takes_the_channel_in_numpy_and_seeds_its_link():
    channel = delays.get(OBS)
    env = DelayedEnv(gym.make("Pendulum-v1"), obs_delay=channel, record_delays=True, seed=1)
    starts = {env.reset(seed=s)[1]["obs_link"] for s in range(40)}
    assert starts == {0, 1}  # each seed draws the first link state
    assert env.reset(seed=7)[1]["obs_link"] == env.reset(seed=7)[1]["obs_link"]
    np.testing.assert_allclose(env.total_delay_pmf, channel.pmf, atol=1e-7)
    numpy = MarkovChannel(*(np.asarray(getattr(channel, f), np.float64)
                            for f in MarkovChannel._fields))
    bad = numpy._replace(transition=np.array([[0.5, 0.5], [0.5, 0.4]]))
    with pytest.raises(ValueError, match="transition, row 1: delay PMF sums to 0.9"):
        DelayedEnv(gym.make("Pendulum-v1"), obs_delay=bad)


def test_a_markov_observation_channel_does_not_switch():
    with pytest.raises(ValueError, match="a Markov observation channel .* does not switch"):
        envs.make("pendulum", obs_delay=OBS, obs_delay_switch=(100, "gamma"))
    with pytest.raises(ValueError, match="does not switch"):
        envs.make("pendulum", obs_delay="gamma", obs_delay_switch=(100, OBS))
