"""Learning tests on cheap delayed tasks (self-contained envs, one jitted scan each).

Two tasks share one delayed env (:func:`make_env`), with the semantics of the
project's delay model: packets carry the state, that step's reward and the
time-limit flag; the agent holds the newest arrived packet, its reward is the
sum of the rewards of the packets it newly covers, and its episode ends when
it receives the flag. 25-step episodes, time-limit truncation.

* ``POINT``: a 1-D point must reach and stay at 0 (reward ``-|x|``,
  ``x' = clip(x + 0.25 a, -2, 2)``) under an observation delay uniform over
  0..2 steps. Every variant must learn it: the learned policy beats both a
  uniform random policy and the untrained (frozen) one by a margin neither
  can reach.
* ``MATCH``: the delay is what matters. A target ``x ~ U[-1, 1]`` is fixed for
  the episode and always observed; the reward is ``-|a_t - x|``, caused by the
  action at once (the fastest dynamics there are), but it reaches the agent
  with the observation packet 1-3 steps later. A one-step target (SAC, DSAC)
  credits each action with the reward of an earlier one, and nothing the
  agent observes next depends on its action, so its critic is flat in the
  action and it cannot learn; the value-corrected target (DADAC, SAC + VC)
  mixes the offsets the reward can arrive at and learns ``a = x``; so does
  DCAC, from the action buffer and the packet ages the env reports.
"""

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax.core import delays
from dadac_jax.agent.learner import make_learner
from dadac_jax.agent.learner_config import LearnerConfig
from dadac_jax.agent.replay import make_replay
from dadac_jax.core.types import Transition

HORIZON = 25
N_ENVS = 16
#: The training scans compile at XLA's level 1, not the suite's 0: they run
#: hundreds of updates, which level 0's code makes slower than level 1's extra
#: compile time (the file's CPU time 149 s at level 0, 123 s at level 1).
TRAIN_COMPILE = {"xla_backend_optimization_level": 1}


class EnvState(NamedTuple):
    x: jax.Array           # simulator position (POINT) or target (MATCH)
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
    hist: jax.Array        # [K, 1] the last K actions sent, oldest first (DCAC's buffer)
    age: jax.Array         # the held packet's age (obs_age)


class Task(NamedTuple):
    delay: delays.DelayDistribution  # observation delay (no action delay: the total)
    reset: Callable                  # key -> EnvState
    step: Callable                   # (state, action [1]) -> (state after any reset,
    #                                   (reward, obs, done, the held packet's age before any reset))


def make_env(delay: delays.DelayDistribution, match: bool = False) -> Task:
    """The delayed env of one task (``match``: MATCH, else POINT)."""
    k_max = delay.max_delay
    start = 1.0 if match else 1.5

    def reset(key):
        k_x, k_next = jax.random.split(key)
        x = jax.random.uniform(k_x, (), minval=-start, maxval=start)
        z = jnp.zeros((k_max + 1,))
        return EnvState(x, jnp.int32(0), jnp.int32(0), jnp.full((k_max + 1,), -2),
                        jnp.zeros((k_max + 1,), jnp.int32), z, z, jnp.zeros((k_max + 1,), bool),
                        jnp.int32(-1), x[None], k_next, jnp.zeros((k_max, 1)), jnp.int32(0))

    def step(s: EnvState, action):
        k_d, k_reset, k_next = jax.random.split(s.key, 3)
        frozen = s.sim_t >= HORIZON
        if match:
            x, rho = s.x, jnp.where(frozen, 0.0, -jnp.abs(action[0] - s.x))
        else:
            x = jnp.where(frozen, s.x, jnp.clip(s.x + 0.25 * action[0], -2.0, 2.0))
            rho = jnp.where(frozen, 0.0, -jnp.abs(x))
        sim_t = jnp.where(frozen, s.sim_t, s.sim_t + 1)
        d = delay.sample(k_d)
        slot = jax.nn.one_hot(s.t % (k_max + 1), k_max + 1, dtype=bool)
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
        age = (s.t - held).astype(jnp.int32)
        hist = jnp.concatenate([s.hist[1:], action[None]], axis=0)
        stepped = EnvState(x, sim_t, s.t + 1, created, arrive, px, prew, pflag, held, obs, k_next,
                           hist, age)
        fresh = reset(k_reset)
        nxt = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, stepped)
        return nxt, (reward, obs, done, age)

    return Task(delay, reset, step)


def state_info(s: EnvState) -> dict:
    """The env info fields of the states ``s`` (batched): the buffer and the
    packet's ages (no action delay: the producing action was sent at the
    packet's creation step, so its action age is 0)."""
    return {"action_history": s.hist, "obs_age": s.age, "obs_action_age": jnp.zeros_like(s.age)}


def actor_input(learner, s: EnvState) -> jax.Array:
    return jax.vmap(learner.policy_input)(s.obs, state_info(s))


POINT = make_env(delays.uniform(0, 2))
MATCH = make_env(delays.uniform(1, 3), match=True)


def make_setup(algo, task=POINT, matmul_dtype="float32", **estimator):
    cfg = LearnerConfig(algo=algo, hidden_sizes=(64, 64), batch_size=128, gamma=0.9,
                        critic_lr=1e-3, actor_lr=1e-3, alpha_lr=1e-3, tau=0.01,
                        matmul_dtype=matmul_dtype, **estimator)
    learner = make_learner(cfg, 1, 1, task.delay)
    replay = make_replay(4096, N_ENVS, learner.window)
    return learner, replay


def evaluate(policy, key, task=POINT, episodes=64):
    """Mean return of ``policy(states [E], key) -> action [E, 1]`` over full episodes."""
    keys = jax.random.split(key, episodes + 1)
    state = jax.vmap(task.reset)(keys[1:])

    def body(carry, k):
        state, ret, alive = carry
        action = policy(state, k)
        state, (reward, _, done, _) = jax.vmap(task.step)(state, action)
        ret = ret + jnp.where(alive, reward, 0.0)
        return (state, ret, alive & ~done), None

    init = (state, jnp.zeros((episodes,)), jnp.ones((episodes,), bool))
    horizon = HORIZON + task.delay.max_delay + 2
    (_, ret, alive), _ = jax.lax.scan(body, init, jax.random.split(keys[0], horizon))
    return jnp.mean(ret), jnp.any(alive)


def policy_returns(learner, params, key, task=POINT):
    """:func:`evaluate` of the deterministic policy of each parameter set in
    ``params`` (leaves stacked on a leading axis), in one program: its mean
    returns and whether any episode was still running."""
    def one(p):
        return evaluate(lambda s, k: learner.act(p, actor_input(learner, s), k, deterministic=True),
                        key, task)
    returns, alive = jax.jit(jax.vmap(one))(params)
    return np.asarray(returns), np.asarray(alive)


_RANDOM_RETURNS = {}


def random_return(key, task=POINT) -> float:
    """:func:`evaluate` of the uniform random policy (computed once per task and key)."""
    k = (id(task), tuple(np.asarray(jax.random.key_data(key)).tolist()))
    if k not in _RANDOM_RETURNS:
        _RANDOM_RETURNS[k] = float(evaluate(
            lambda s, k: jax.random.uniform(k, s.obs.shape, minval=-1.0, maxval=1.0), key,
            task)[0])
    return _RANDOM_RETURNS[k]


def stack(*trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def make_run(learner, replay, task=POINT, iterations=300, warmup=60, updates_per_step=4):
    """``run(key) -> (initial learner state, trained state, metrics)``: pure, so
    it can be jitted, or vmapped over seeds."""
    k = task.delay.max_delay
    zero_age = jnp.zeros((), jnp.int32)
    fields = learner.replay_fields
    extras = lambda h, age, next_age: {  # noqa: E731
        name: v for name, v in dict(action_history=h, obs_age=age, obs_action_age=0 * age,
                                    next_obs_age=next_age, next_obs_action_age=0 * age).items()
        if name in fields}
    example = Transition(jnp.zeros((1,)), jnp.zeros((1,)), jnp.zeros(()), jnp.zeros((1,)),
                         jnp.zeros((), bool), jnp.zeros((), bool),
                         extras(jnp.zeros((k, 1)), zero_age, zero_age))

    length, batch_size = learner.config.segment_length, learner.config.batch_size
    if length == 1:
        sample = lambda rs, k: replay.sample(rs, k, batch_size)  # noqa: E731
    else:
        sample = lambda rs, k: replay.sample_segments(rs, k, batch_size // length, length)  # noqa: E731

    def iteration(carry, inp):
        ls, rs, es = carry
        i, k = inp
        k_act, k_rand, k_upd = jax.random.split(k, 3)
        policy_a = learner.act(ls.params, actor_input(learner, es), k_act)
        random_a = jax.random.uniform(k_rand, (N_ENVS, 1), minval=-1.0, maxval=1.0)
        action = jnp.where(i < warmup, random_a, policy_a)
        nes, (reward, next_obs, done, next_age) = jax.vmap(task.step)(es, action)
        rs = replay.add(rs, Transition(es.obs, action, reward, next_obs,
                                       jnp.zeros_like(done), done,
                                       extras(es.hist, es.age, next_age)))

        def one_update(ls, k):
            k_s, k_u = jax.random.split(k)
            return learner.update(ls, sample(rs, k_s), k_u)

        updates = lambda l: jax.lax.scan(one_update, l, jax.random.split(k_upd, updates_per_step))  # noqa: E731
        no_metrics = jax.tree.map(lambda m: jnp.zeros(m.shape, m.dtype), jax.eval_shape(updates, ls)[1])
        ls, metrics = jax.lax.cond(i >= warmup, updates, lambda l: (l, no_metrics), ls)
        return (ls, rs, nes), jax.tree.map(jnp.mean, metrics)

    def run(key):
        k_init, k_env, k_run = jax.random.split(key, 3)
        ls = learner.init(k_init)
        rs = replay.init(example)
        es = jax.vmap(task.reset)(jax.random.split(k_env, N_ENVS))
        (trained, _, _), metrics = jax.lax.scan(
            iteration, (ls, rs, es), (jnp.arange(iterations), jax.random.split(k_run, iterations)))
        return ls, trained, metrics

    return run


def train(learner, replay, key, task=POINT, **kwargs):
    return jax.jit(make_run(learner, replay, task, **kwargs), compiler_options=TRAIN_COMPILE)(key)


def test_test_env_conserves_reward_and_ends_episodes():
    """Sanity of the delayed test env: agent rewards sum to the env's."""
    key = jax.random.key(0)
    s = POINT.reset(key)
    total_env, total_agent, ended = 0.0, 0.0, False
    step = jax.jit(POINT.step)
    for t in range(HORIZON + POINT.delay.max_delay + 1):
        x_before, frozen = s.x, s.sim_t >= HORIZON
        s2, (r, _, done, _) = step(s, jnp.array([0.3]))
        if not frozen:
            total_env += -abs(float(jnp.clip(x_before + 0.075, -2, 2)))
        total_agent += float(r)
        if bool(done):
            ended = True
            break
        s = s2
    assert ended and t >= HORIZON - 1
    np.testing.assert_allclose(total_agent, total_env, rtol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("algo, matmul_dtype", [
    ("dadac", "float32"), ("dsac", "float32"), ("sac_vc", "float32"), ("sac", "float32"),
    ("dadac", "bfloat16"),  # mixed precision learns too
])
def test_variant_learns(algo, matmul_dtype):
    learner, replay = make_setup(algo, matmul_dtype=matmul_dtype)
    # 200 iterations: every variant is near -2.3 or better (random and frozen below -19)
    init_ls, ls, metrics = train(learner, replay, jax.random.key(0), iterations=200)
    for name, v in metrics.items():
        assert np.all(np.isfinite(np.asarray(v))), name

    k_eval = jax.random.key(123)
    (learned, frozen_ret), alive = policy_returns(learner, stack(ls.params, init_ls.params), k_eval)
    assert not alive[0]
    random_ret = random_return(k_eval)
    learned, frozen_ret = float(learned), float(frozen_ret)
    print(f"{algo} ({matmul_dtype}): learned {learned:.2f}  random {random_ret:.2f}  frozen {frozen_ret:.2f}")
    bound = -6.0
    assert random_ret < bound and frozen_ret < bound  # the bound is out of their reach
    assert learned > bound, (learned, random_ret, frozen_ret)


SEEDS = 2


def match_returns(algo, **estimator):
    """Per-seed returns on MATCH after training (seeds vmapped), and the
    untrained policy's."""
    k_eval = jax.random.key(123)
    learner, replay = make_setup(algo, MATCH, **estimator)
    run = jax.jit(jax.vmap(make_run(learner, replay, MATCH, iterations=300)),
                  compiler_options=TRAIN_COMPILE)
    init_ls, ls, metrics = run(jax.random.split(jax.random.key(0), SEEDS))
    assert all(np.isfinite(np.asarray(v)).all() for v in metrics.values()), algo
    # the seeds' trained and initial parameters, [2 * SEEDS, ...], evaluated in one program
    both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), ls.params, init_ls.params)
    returns, _ = policy_returns(learner, both, k_eval, MATCH)
    return returns[:SEEDS], returns[SEEDS:]


@pytest.mark.slow
@pytest.mark.parametrize("algo, estimator", [
    ("dadac", dict(offset_samples=1)), ("dadac", dict(segment_length=8)),
    ("sac_vc", dict(offset_samples=1)),
])
def test_cheap_estimators_learn_when_the_reward_arrives_late(algo, estimator):
    """Sampled offsets and shared segments meet, on every seed, the bound the
    exact value correction meets on MATCH (below), which SAC and DSAC miss."""
    returns, frozen = match_returns(algo, **estimator)
    print(algo, estimator, np.round(returns, 2).tolist(), "frozen", np.round(frozen, 2).tolist())
    assert np.all(frozen < -8.0)
    assert np.all(returns > -3.0), (algo, estimator, returns)


@pytest.mark.slow
def test_delay_aware_targets_learn_when_the_reward_arrives_late():
    """On MATCH, DADAC and SAC + VC (every seed) reach a return that SAC, DSAC,
    the random and the frozen policies do not come near: the value correction
    is what learns here. So does DCAC, whose target re-draws the actions whose
    rewards had not yet arrived and whose critic sees the actions in flight.
    Seeds vmapped in one program per variant."""
    k_eval = jax.random.key(123)
    returns = {}
    for algo in ("dadac", "sac_vc", "dcac", "sac", "dsac"):
        returns[algo], untrained = match_returns(algo)
        if algo == "dadac":
            frozen = untrained
    random_ret = random_return(k_eval, MATCH)
    print({a: np.round(r, 2).tolist() for a, r in returns.items()}, "random", round(random_ret, 2),
          "frozen", np.round(frozen, 2).tolist())
    # -3 over 25 steps is a mean |a - x| of 0.12; random is about -17, frozen about -12
    bound = -3.0
    assert random_ret < bound - 5 and np.all(frozen < bound - 5)
    naive_best = max(returns["sac"].max(), returns["dsac"].max())
    for algo in ("dadac", "sac_vc", "dcac"):
        assert np.all(returns[algo] > bound), (algo, returns)
        assert returns[algo].min() > naive_best + 4.0, (algo, returns)
