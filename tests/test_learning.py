"""Each of the four variants learns a cheap delayed task (self-contained env).

The env is a 1-D point that must reach and stay at 0 (reward ``-|x|`` per
step, ``x' = clip(x + 0.25 a, -2, 2)``, 25 steps, time-limit truncation),
seen through a random observation delay (uniform over 0, 1 and 2 steps) with
the semantics of DESIGN.md section 3: packets carry the state, that step's
reward and the time-limit flag; the agent holds the newest arrived packet,
its reward is the sum of the rewards of the packets it newly covers, and its
episode ends when it receives the flag. Everything (env, replay, learner,
loop) is one jitted ``lax.scan``.

The bound: the learned deterministic policy's mean return must beat both a
uniform random policy and the untrained (frozen) policy by a margin neither
can reach.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax import delays
from dadac_jax.learner import LearnerConfig, make_learner
from dadac_jax.replay import make_replay
from dadac_jax.types import Transition

DELAY = delays.uniform(0, 2)  # observation delay; no action delay: total = this
K = DELAY.max_delay
HORIZON = 25
N_ENVS = 16


class EnvState(NamedTuple):
    x: jax.Array           # simulator position
    sim_t: jax.Array       # simulator steps taken (frozen at HORIZON)
    t: jax.Array           # agent step within the episode
    created: jax.Array     # [K+1] packet creation steps (-2: empty slot)
    arrive: jax.Array      # [K+1] arrival steps
    px: jax.Array          # [K+1] packet positions
    prew: jax.Array        # [K+1] packet step rewards
    pflag: jax.Array       # [K+1] packet time-limit flags
    held: jax.Array        # creation step of the held packet (-1: initial obs)
    obs: jax.Array         # [1] held observation
    key: jax.Array


def env_reset(key):
    k_x, k_next = jax.random.split(key)
    x = jax.random.uniform(k_x, (), minval=-1.5, maxval=1.5)
    z = jnp.zeros((K + 1,))
    return EnvState(x, jnp.int32(0), jnp.int32(0), jnp.full((K + 1,), -2), jnp.zeros((K + 1,), jnp.int32),
                    z, z, jnp.zeros((K + 1,), bool), jnp.int32(-1), x[None], k_next)


def env_step(s: EnvState, action):
    """Returns (next state after any reset, transition pieces)."""
    k_d, k_reset, k_next = jax.random.split(s.key, 3)
    frozen = s.sim_t >= HORIZON
    x = jnp.where(frozen, s.x, jnp.clip(s.x + 0.25 * action[0], -2.0, 2.0))
    rho = jnp.where(frozen, 0.0, -jnp.abs(x))
    sim_t = jnp.where(frozen, s.sim_t, s.sim_t + 1)
    d = DELAY.sample(k_d)
    slot = jax.nn.one_hot(s.t % (K + 1), K + 1, dtype=bool)
    created = jnp.where(slot, s.t, s.created)
    arrive = jnp.where(slot, s.t + d, s.arrive)
    px, prew = jnp.where(slot, x, s.px), jnp.where(slot, rho, s.prew)
    pflag = jnp.where(slot, sim_t >= HORIZON, s.pflag)
    arrived = (arrive <= s.t) & (created > s.held)
    newest = jnp.argmax(jnp.where(arrived, created, -3))
    got = jnp.any(arrived)
    held = jnp.where(got, created[newest], s.held)
    reward = jnp.sum(jnp.where((created > s.held) & (created <= held), prew, 0.0))
    obs = jnp.where(got, px[newest], s.obs[0])[None]
    done = got & pflag[newest]
    stepped = EnvState(x, sim_t, s.t + 1, created, arrive, px, prew, pflag, held, obs, k_next)
    fresh = env_reset(k_reset)
    nxt = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, stepped)
    return nxt, (reward, obs, done)


def make_setup(algo, seed=0, matmul_dtype="float32"):
    cfg = LearnerConfig(algo=algo, hidden_sizes=(64, 64), batch_size=128, gamma=0.9,
                        critic_lr=1e-3, actor_lr=1e-3, alpha_lr=1e-3, tau=0.01,
                        matmul_dtype=matmul_dtype)
    learner = make_learner(cfg, 1, 1, DELAY)
    replay = make_replay(4096, N_ENVS, learner.window)
    return learner, replay


def evaluate(policy, key, episodes=64):
    """Mean return of ``policy(obs [E, 1], key) -> action [E, 1]`` over full episodes."""
    keys = jax.random.split(key, episodes + 1)
    state = jax.vmap(env_reset)(keys[1:])

    def body(carry, k):
        state, ret, alive = carry
        action = policy(state.obs, k)
        state, (reward, _, done) = jax.vmap(env_step)(state, action)
        ret = ret + jnp.where(alive, reward, 0.0)
        return (state, ret, alive & ~done), None

    init = (state, jnp.zeros((episodes,)), jnp.ones((episodes,), bool))
    (_, ret, alive), _ = jax.lax.scan(body, init, jax.random.split(keys[0], HORIZON + K + 2))
    return jnp.mean(ret), jnp.any(alive)


def train(learner, replay, key, iterations=500, warmup=60, updates_per_step=4):
    k_init, k_env, k_run = jax.random.split(key, 3)
    example = Transition(jnp.zeros((1,)), jnp.zeros((1,)), jnp.zeros(()), jnp.zeros((1,)),
                         jnp.zeros((), bool), jnp.zeros((), bool))

    def iteration(carry, inp):
        ls, rs, es = carry
        i, k = inp
        k_act, k_rand, k_upd = jax.random.split(k, 3)
        policy_a = learner.act(ls.params, es.obs, k_act)
        random_a = jax.random.uniform(k_rand, (N_ENVS, 1), minval=-1.0, maxval=1.0)
        action = jnp.where(i < warmup, random_a, policy_a)
        nes, (reward, next_obs, done) = jax.vmap(env_step)(es, action)
        rs = replay.add(rs, Transition(es.obs, action, reward, next_obs,
                                       jnp.zeros_like(done), done))

        def one_update(ls, k):
            k_s, k_u = jax.random.split(k)
            return learner.update(ls, replay.sample(rs, k_s, learner.config.batch_size), k_u)

        updates = lambda l: jax.lax.scan(one_update, l, jax.random.split(k_upd, updates_per_step))  # noqa: E731
        no_metrics = jax.tree.map(lambda m: jnp.zeros(m.shape, m.dtype), jax.eval_shape(updates, ls)[1])
        ls, metrics = jax.lax.cond(i >= warmup, updates, lambda l: (l, no_metrics), ls)
        return (ls, rs, nes), jax.tree.map(jnp.mean, metrics)

    @jax.jit
    def run():
        ls = learner.init(k_init)
        rs = replay.init(example)
        es = jax.vmap(env_reset)(jax.random.split(k_env, N_ENVS))
        init_ls = ls
        (ls, _, _), metrics = jax.lax.scan(
            iteration, (ls, rs, es), (jnp.arange(iterations), jax.random.split(k_run, iterations)))
        return init_ls, ls, metrics

    return run()


def test_test_env_conserves_reward_and_ends_episodes():
    """Sanity of the delayed test env: agent rewards sum to the env's."""
    key = jax.random.key(0)
    s = env_reset(key)
    total_env, total_agent, ended = 0.0, 0.0, False
    step = jax.jit(env_step)
    for t in range(HORIZON + K + 1):
        x_before, frozen = s.x, s.sim_t >= HORIZON
        s2, (r, _, done) = step(s, jnp.array([0.3]))
        if not frozen:
            total_env += -abs(float(jnp.clip(x_before + 0.075, -2, 2)))
        total_agent += float(r)
        if bool(done):
            ended = True
            break
        s = s2
    assert ended and t >= HORIZON - 1
    np.testing.assert_allclose(total_agent, total_env, rtol=1e-5)


@pytest.mark.parametrize("algo, matmul_dtype", [
    ("dadac", "float32"), ("dsac", "float32"), ("sac_vc", "float32"), ("sac", "float32"),
    ("dadac", "bfloat16"),  # mixed precision learns too
])
def test_variant_learns(algo, matmul_dtype):
    learner, replay = make_setup(algo, matmul_dtype=matmul_dtype)
    init_ls, ls, metrics = train(learner, replay, jax.random.key(0))
    for name, v in metrics.items():
        assert np.all(np.isfinite(np.asarray(v))), name

    k_eval = jax.random.key(123)
    learned, alive = evaluate(
        lambda o, k: learner.act(ls.params, o, k, deterministic=True), k_eval)
    assert not bool(alive)
    random_ret, _ = evaluate(
        lambda o, k: jax.random.uniform(k, o.shape, minval=-1.0, maxval=1.0), k_eval)
    frozen_ret, _ = evaluate(
        lambda o, k: learner.act(init_ls.params, o, k, deterministic=True), k_eval)
    learned, random_ret, frozen_ret = float(learned), float(random_ret), float(frozen_ret)
    print(f"{algo} ({matmul_dtype}): learned {learned:.2f}  random {random_ret:.2f}  frozen {frozen_ret:.2f}")
    bound = -6.0
    assert random_ret < bound and frozen_ret < bound  # the bound is out of their reach
    assert learned > bound, (learned, random_ret, frozen_ret)
