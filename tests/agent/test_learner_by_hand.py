"""One critic update of the learner against a by-hand numpy reference.

Guards the wiring of the critic target inside ``learner.update`` for dadac,
sac_vc, dsac and sac, in both discount modes: with fixed parameters, a fixed
key and a small batch whose windows end (terminate, truncate, run past the
written buffer) at known places, the expected values are recomputed here in
plain numpy from the networks' forward outputs only:

* the offset weights ``w_k = p_k valid_k / sum_j p_j valid_j`` with the
  episode-end cut (``p`` = the delay PMF for dadac / sac_vc, one-hot at 0 for
  dsac / sac);
* the per-offset mean targets, with ``s'_k = next_obs_{t+k}``,
  ``a'_k ~ pi(.|s'_k)`` and ``Qbar`` the target twin critic,
  ``y_k = r_{t+k} + g_k (1 - terminated_{t+k}) (min_i Qbar_i(s'_k, a'_k)
  - alpha log pi(a'_k|s'_k))``, with ``g_k = gamma^max(k,1)`` ("offset") or
  ``gamma`` ("one");
* for the Gaussian critics, the sampled-return target ``z_k`` from the target
  head with the smaller mean, clipped to ``mu +- 3 b``, and the DSAC-T
  gradient; for the expected-value critics the twin squared error;
* the critic loss, the running ``b`` / ``omega`` and the critic parameters
  after the first Adam step with a known learning rate.

Besides ``learner.init`` for the starting state, the only library pieces the
reference uses are the flax modules' forward passes (``learner.actor.apply``,
``learner.critic.apply``, and ``jax.grad`` through the critic's forward pass
for the chain rule) and the same ``jax.random`` calls ``update`` makes, so
that ``a'_k`` and the noise of ``z_k`` are the same draws. A wrong entropy
sign, swapped discount modes or offset weights that ignore episode ends make
it fail.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax.core import delays
from dadac_jax.agent.learner import make_learner
from dadac_jax.agent.learner_config import LearnerConfig
from dadac_jax.core.types import Batch

OBS, ACT, B = 3, 2, 8
PMF = (0.0, 0.5, 0.3, 0.2)  # total delay 1..3: offsets k = 0..3, p_0 = 0
DELAY = delays.from_pmf(list(PMF))
GAMMA = 0.9            # far from 1, so gamma^k and gamma differ clearly
INIT_ALPHA = 0.5       # a large entropy term
CRITIC_LR = 1e-2
ADAM_EPS = 1e-2        # so the first Adam step depends on |g|, not just its sign
TAU_B = 0.1
DSAC_EPS = 0.1
CLIP_SCALE = 3.0
NOISE_CLIP = 3.0

ALGOS = ("dadac", "sac_vc", "dsac", "sac")
MODES = ("offset", "one")
DISTRIBUTIONAL = {"dadac": True, "sac_vc": False, "dsac": True, "sac": False}
VALUE_CORRECTION = {"dadac": True, "sac_vc": True, "dsac": False, "sac": False}

# "fresh": the first update (b, omega are set to this batch's statistics).
# "carried": running b, omega from earlier updates (step 2, so no policy step
# either), small enough that the clip of z_k to mu +- 3b binds; the Adam
# moments are still fresh, so the step is still Adam's first.
CARRIED_B = (0.02, 0.05)
CARRIED_OMEGA = (0.3, 0.6)
STATES = ("fresh", "carried")
TARGET_SEED = 1  # perturbs the target critic away from the online one (both heads
#                 then supply some z_k, for dsac as for dadac)


# ------------------------------------------------------------------ fixtures

def random_windows(rng, rows: int, width: int):
    """Numpy ``(obs, action, reward, next_obs, terminated, truncated, mask)``
    of ``rows`` windows of ``width`` steps: random data, no episode end, all
    written (fixtures then place ends and holes by hand)."""
    obs = rng.normal(size=(rows, width, OBS)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(rows, width, ACT)).astype(np.float32)
    reward = rng.normal(size=(rows, width)).astype(np.float32)
    next_obs = rng.normal(size=(rows, width, OBS)).astype(np.float32)
    return (obs, action, reward, next_obs, np.zeros((rows, width), bool),
            np.zeros((rows, width), bool), np.ones((rows, width), bool))


def make_batch() -> Batch:
    """Eight windows of four steps with the episode ends placed by hand.

    ======  =====================================  ===========================
    sample  flags                                  usable offsets (p = PMF)
    ======  =====================================  ===========================
    0       none                                   0..3
    1       terminated at t+1                      0, 1 (1 does not bootstrap)
    2       truncated at t+2                       0..2 (2 bootstraps)
    3       terminated at t                        0 only, p_0 = 0: no sample
    4       t+3 not written (NaN data there)       0..2
    5       terminated at t+3                      0..3 (3 does not bootstrap)
    6       truncated at t+1, terminated at t+2    0, 1 (t+2: next episode)
    7       none                                   0..3
    ======  =====================================  ===========================
    """
    obs, action, reward, next_obs, terminated, truncated, mask = random_windows(
        np.random.default_rng(1234), B, len(PMF))
    terminated[1, 1] = True
    truncated[2, 2] = True
    terminated[3, 0] = True
    mask[4, 3] = False
    for x in (obs, action, reward, next_obs):
        x[4, 3] = np.nan
    terminated[5, 3] = True
    truncated[6, 1] = True
    terminated[6, 2] = True
    return Batch(*(jnp.asarray(x) for x in (obs, action, reward, next_obs, terminated,
                                            truncated, mask)))


_FORWARD = {}


def forward_passes(learner):
    """Jitted ``init``, ``actor.apply``, ``critic.apply`` and the critic's chain
    rule, shared by learners with equal modules (none depends on the target
    maths, so sac / sac_vc and dsac / dadac in either mode share them)."""
    key = (learner.actor, learner.critic)
    if key not in _FORWARD:
        critic = learner.critic

        def critic_grads(params, obs, act, d_mean, d_std):
            """Chain rule through the critic's forward pass:
            ``dL/dtheta = sum dL/dmu dmu/dtheta (+ sum dL/dsigma dsigma/dtheta)``."""
            def linearised(p):
                out = critic.apply(p, obs, act)
                total = jnp.sum(d_mean * out.mean)
                return total if d_std is None else total + jnp.sum(d_std * out.std)
            return jax.grad(linearised)(params)

        _FORWARD[key] = (jax.jit(learner.init), jax.jit(learner.actor.apply),
                         jax.jit(critic.apply), jax.jit(critic_grads))
    return _FORWARD[key]


class Compiled:
    """A learner, its jitted ``update`` and the reference's jitted forward passes."""

    def __init__(self, algo, mode):
        config = LearnerConfig(algo=algo, discount_mode=mode, hidden_sizes=(8, 8), batch_size=B,
                               gamma=GAMMA, init_alpha=INIT_ALPHA, critic_lr=CRITIC_LR,
                               adam_eps=ADAM_EPS, tau_b=TAU_B, dsac_eps=DSAC_EPS,
                               clip_scale=CLIP_SCALE, policy_delay=2)
        self.learner = learner = make_learner(config, OBS, ACT, DELAY)
        self.update = jax.jit(learner.update)
        self.init, self.actor, self.critic, self.critic_grads = forward_passes(learner)


_COMPILED = {}


def compiled(algo, mode) -> Compiled:
    """Built (and compiled) once per (algo, mode)."""
    if (algo, mode) not in _COMPILED:
        _COMPILED[algo, mode] = Compiled(algo, mode)
    return _COMPILED[algo, mode]


def initial_state(c: Compiled, which):
    """Initial state with a target critic that differs from the online critic.

    (``init`` only depends on the networks and the traced hyperparameters,
    which are the same for every (algo, mode) here.)
    """
    state = c.init(jax.random.key(0))
    rng = np.random.default_rng(TARGET_SEED)
    target = jax.tree.map(lambda x: x + (0.1 * rng.normal(size=x.shape)).astype(np.float32),
                          state.target_critic)
    state = state._replace(target_critic=target)
    if which == "carried":
        state = state._replace(step=jnp.asarray(2, jnp.int32),
                               b=jnp.asarray(CARRIED_B, jnp.float32),
                               omega=jnp.asarray(CARRIED_OMEGA, jnp.float32))
    return state


# ---------------------------------------------------------- numpy reference

def f64(x):
    return np.asarray(x, np.float64)


def ref_offset_weights(pmf, terminated, truncated, in_buffer):
    """``valid_k``: no end (terminated or truncated) at ``t..t+k-1`` and
    ``t..t+k`` all written; ``w_k = p_k valid_k / sum_j p_j valid_j``.

    Returns ``(w [B, W], sample_valid [B])``; a sample whose valid offsets all
    have ``p_k = 0`` has ``w = 0`` and is not a sample of the loss.
    """
    n_b, n_w = terminated.shape
    w = np.zeros((n_b, n_w))
    for i in range(n_b):
        valid = [not any(terminated[i, j] or truncated[i, j] for j in range(k))
                 and all(in_buffer[i, j] for j in range(k + 1)) for k in range(n_w)]
        total = sum(pmf[k] for k in range(n_w) if valid[k])
        if total > 0:
            w[i] = [pmf[k] / total if valid[k] else 0.0 for k in range(n_w)]
    return w, w.sum(axis=1) > 0


def ref_discounts(gamma, n, mode):
    """``g_k = gamma^max(k, 1)`` ("offset") or ``gamma`` ("one"), ``k < n``."""
    return np.array([gamma ** max(k, 1) if mode == "offset" else gamma for k in range(n)])


def ref_tanh_gaussian(mean, log_std, noise):
    """``a = tanh(u)``, ``u = mean + exp(log_std) noise`` and
    ``log pi(a) = sum_i [log N(u_i; mean_i, std_i) - log(1 - tanh(u_i)^2)]``,
    with ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``."""
    u = mean + np.exp(log_std) * noise
    log_normal = -0.5 * noise ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - np.logaddexp(0.0, -2.0 * u))
    return np.tanh(u), np.sum(log_normal - log_det, axis=-1)


def update_draws(key, window):
    """The standard normals ``update`` draws: for ``a'_k`` ``[B, W, A]`` and for
    ``z_k`` ``[B, W]`` (key -> critic / policy halves; critic -> a' / z)."""
    k_critic, _ = jax.random.split(key)
    k_next, k_z = jax.random.split(k_critic)
    return (f64(jax.random.normal(k_next, (B, window, ACT))),
            f64(jax.random.normal(k_z, (B, window))))


def ref_targets(c, state, batch, key, algo, mode):
    """Offset weights, mean targets ``y [B, W]`` and (Gaussian critics)
    sampled-return targets ``z [B, W]`` over the window the variant uses.

    ``y_k = r + g_k (1 - term) (min_i Qbar_i(s', a') - alpha log pi(a'|s'))``,
    ``z_k = r + g_k (1 - term) (m + s clip(xi, -3, 3) - alpha log pi(a'|s'))``
    with ``(m, s)`` the target head with the smaller mean (the first on a tie).
    Offsets with ``w_k = 0`` are left at 0 (their data may be NaN).
    """
    pmf = np.array(PMF) if VALUE_CORRECTION[algo] else np.array([1.0])
    n_w = len(pmf)
    te, tr, m = (np.asarray(x)[:, :n_w] for x in (batch.terminated, batch.truncated, batch.mask))
    r = f64(batch.reward)[:, :n_w]
    w, sample_valid = ref_offset_weights(pmf, te, tr, m)
    used = w > 0
    s_next = np.where(used[..., None], np.asarray(batch.next_obs)[:, :n_w], 0.0).astype(np.float32)
    noise, xi = update_draws(key, n_w)

    alpha = math.exp(float(state.params.log_alpha))
    mean, log_std = (f64(x) for x in c.actor(state.params.actor, s_next))
    a_next, log_pi = ref_tanh_gaussian(mean, log_std, noise)
    out = c.critic(state.target_critic, s_next, a_next.astype(np.float32))
    q = f64(out.mean)  # [2, B, W]
    g = ref_discounts(GAMMA, n_w, mode)[None, :]
    boot = g * (1.0 - te)

    soft_min = np.minimum(q[0], q[1]) - alpha * log_pi
    y = np.where(used, r + boot * soft_min, 0.0)
    res = dict(w=w, sample_valid=sample_valid, y=y)
    if DISTRIBUTIONAL[algo]:
        head = np.where(q[0] <= q[1], 0, 1)
        std = f64(out.std)
        m_sel = np.where(head == 0, q[0], q[1])
        s_sel = np.where(head == 0, std[0], std[1])
        sampled = m_sel + s_sel * np.clip(xi, -NOISE_CLIP, NOISE_CLIP) - alpha * log_pi
        res.update(z=np.where(used, r + boot * sampled, 0.0), head=np.where(used, head, -1))
    return res


def ref_dsac_t(mu, sigma, y, z, w, b, omega, valid):
    """DSAC-T for both heads: ``(loss, dL/dmu [2, B], dL/dsigma [2, B], clipped)``.

    Per head ``h`` and sample, with ``zc_k = mu + clip(z_k - mu, -3b, 3b)``
    (centre and targets constants):

        dL/dmu    = -omega sum_k w_k (y_k - mu) / (sigma^2 + eps)
        dL/dsigma = -omega sum_k w_k ((zc_k - mu)^2 - sigma^2) / (sigma^3 + eps)

    and the surrogate ``L = dL/dmu * mu + dL/dsigma * sigma`` (coefficients
    frozen); the loss is the mean over valid samples, summed over the heads,
    so the returned gradients carry the ``1 / n_valid``. ``clipped [2, B, W]``:
    where ``|z_k - mu| > 3 b`` (the clip binds).
    """
    n = max(valid.sum(), 1)
    mu_, s_ = mu[:, :, None], sigma[:, :, None]  # [2, B, 1] against [B, W]
    bound = CLIP_SCALE * b[:, None, None]
    zc = mu_ + np.clip(z[None] - mu_, -bound, bound)
    d_mu = -omega[:, None] * np.sum(w * (y[None] - mu_) / (s_ ** 2 + DSAC_EPS), axis=-1)
    d_sigma = -omega[:, None] * np.sum(w * ((zc - mu_) ** 2 - s_ ** 2) / (s_ ** 3 + DSAC_EPS),
                                       axis=-1)
    per_sample = d_mu * mu + d_sigma * sigma
    loss = np.sum(np.where(valid, per_sample, 0.0)) / n
    scale = np.where(valid, 1.0 / n, 0.0)
    clipped = np.abs(z[None] - mu_) > bound
    return loss, d_mu * scale, d_sigma * scale, clipped


def ref_twin_mse(q, y, w, valid):
    """Expected-value critics: ``L = sum_h mean_valid 1/2 (Q_h - sum_k w_k y_k)^2``;
    ``dL/dQ_h = (Q_h - ybar) / n_valid``."""
    n = max(valid.sum(), 1)
    y_bar = np.sum(w * y, axis=-1)
    loss = np.sum(np.where(valid, 0.5 * (q - y_bar) ** 2, 0.0)) / n
    return loss, np.where(valid, (q - y_bar) / n, 0.0)


def first_adam_step(params, grads, lr, eps):
    """Adam's first step (zero moments, bias-corrected): ``p - lr g / (|g| + eps)``."""
    return jax.tree.map(lambda p, g: f64(p) - lr * f64(g) / (np.abs(f64(g)) + eps), params, grads)


def reference_update(c, state, batch, key, algo, mode):
    """The expected metrics, running ``b``/``omega`` and updated critic."""
    t = ref_targets(c, state, batch, key, algo, mode)
    w, valid, y = t["w"], t["sample_valid"], t["y"]
    obs0 = np.where(valid[:, None], np.asarray(batch.obs)[:, 0], 0.0).astype(np.float32)
    act0 = np.where(valid[:, None], np.asarray(batch.action)[:, 0], 0.0).astype(np.float32)
    out = c.critic(state.params.critic, obs0, act0)
    mu = f64(out.mean)
    n = max(valid.sum(), 1)
    mean_valid = lambda x: np.sum(np.where(valid, x, 0.0), axis=-1) / n  # noqa: E731
    b, omega = f64(state.b), f64(state.omega)
    extra = {}
    if DISTRIBUTIONAL[algo]:
        sigma = f64(out.std)
        batch_sigma, batch_var = mean_valid(sigma), mean_valid(sigma ** 2)
        if int(state.step) == 0:
            b, omega = batch_sigma, batch_var
        else:
            b = (1 - TAU_B) * b + TAU_B * batch_sigma
            omega = (1 - TAU_B) * omega + TAU_B * batch_var
        loss, d_mu, d_sigma, clipped = ref_dsac_t(mu, sigma, y, t["z"], w, b, omega, valid)
        mean_sigma = float(np.mean(batch_sigma))
        extra = dict(clipped=clipped & (w > 0)[None], head=t["head"])
    else:
        loss, d_mu = ref_twin_mse(mu, y, w, valid)
        d_sigma, mean_sigma = None, 0.0
    f32 = lambda x: None if x is None else jnp.asarray(x, jnp.float32)  # noqa: E731
    grads = c.critic_grads(state.params.critic, obs0, act0, f32(d_mu), f32(d_sigma))
    metrics = dict(
        critic_loss=loss,
        mean_target=float(mean_valid(np.sum(w * y, axis=-1))),
        mean_q=float(mean_valid(mu.mean(axis=0))),
        mean_sigma=mean_sigma,
        valid_fraction=float(valid.mean()),
        mean_valid_offsets=float(np.mean(np.sum(w > 0, axis=-1))),
    )
    critic = first_adam_step(state.params.critic, grads, CRITIC_LR, ADAM_EPS)
    return dict(metrics=metrics, b=b, omega=omega, critic=critic, targets=t, **extra)


# --------------------------------------------------------------------- tests

KEY = jax.random.key(7)
RTOL, ATOL = 1e-5, 1e-6


def test_batch_exercises_the_episode_end_cut():
    """The hand-placed ends change the dadac weights (else the cut is untested)."""
    batch = make_batch()
    flags = [np.asarray(x) for x in (batch.terminated, batch.truncated, batch.mask)]
    w, valid = ref_offset_weights(np.array(PMF), *flags)
    w_uncut, _ = ref_offset_weights(np.array(PMF), np.zeros_like(flags[0]),
                                    np.zeros_like(flags[1]), flags[2])
    assert valid.tolist() == [True, True, True, False, True, True, True, True]
    assert np.sum(np.any(np.abs(w - w_uncut) > 1e-6, axis=1)) == 4  # samples 1, 2, 3, 6
    np.testing.assert_allclose(w[1], [0, 1, 0, 0])
    np.testing.assert_allclose(w[2], [0, 0.5 / 0.8, 0.3 / 0.8, 0])
    np.testing.assert_allclose(w[4], [0, 0.5 / 0.8, 0.3 / 0.8, 0])
    np.testing.assert_allclose(w[5], PMF)


@pytest.mark.parametrize("which", STATES)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("algo", ALGOS)
def test_one_update_matches_the_by_hand_reference(algo, mode, which):
    c = compiled(algo, mode)
    state = initial_state(c, which)
    batch = make_batch()
    want = reference_update(c, state, batch, KEY, algo, mode)
    new_state, metrics = c.update(state, batch, KEY)

    for name, value in want["metrics"].items():
        np.testing.assert_allclose(float(metrics[name]), value, rtol=RTOL, atol=ATOL,
                                   err_msg=f"metric {name}")
    np.testing.assert_allclose(f64(new_state.b), want["b"], rtol=RTOL, atol=ATOL, err_msg="b")
    np.testing.assert_allclose(f64(new_state.omega), want["omega"], rtol=RTOL, atol=ATOL,
                               err_msg="omega")
    # The Adam step itself (the parameter change), to a small fraction of lr.
    old, _ = jax.tree_util.tree_flatten_with_path(state.params.critic)
    for (path, before), after, expected in zip(old, jax.tree.leaves(new_state.params.critic),
                                               jax.tree.leaves(want["critic"])):
        np.testing.assert_allclose(f64(before) - f64(after), f64(before) - expected, rtol=1e-4,
                                   atol=1e-5 * CRITIC_LR,
                                   err_msg=f"critic{jax.tree_util.keystr(path)}")
    assert int(new_state.step) == int(state.step) + 1
    # a critic-only step: actor, temperature and target critic untouched
    for a, b in ((new_state.params.actor, state.params.actor),
                 (new_state.target_critic, state.target_critic),
                 (new_state.params.log_alpha, state.params.log_alpha)):
        assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    # The fixture reaches the branches it is meant to.
    if DISTRIBUTIONAL[algo]:
        head = want["head"]
        assert (head == 0).any() and (head == 1).any(), "both target heads should supply z"
        if which == "carried":
            assert want["clipped"].any() and not want["clipped"].all()
