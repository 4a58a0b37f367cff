"""Learner throughput: updates/s and GFLOP/s of the four variants.

For each algorithm, one compiled ``update`` (jit, state donated) is timed on a
fixed synthetic batch with humanoid-sized inputs (obs 244, action 17 by
default). FLOPs come from XLA's cost analysis of the compiled programs: the
critic half every call plus the policy half every ``policy_delay``-th call
(XLA counts a ``lax.cond`` as its costlier branch, so the whole update is not
used for this). A 2048^3 float32 matmul is timed in the same run; ratios are
against it. ``jax.log_compiles`` guards the timed loops: any compile there is
reported (and makes the numbers invalid).
"""

from __future__ import annotations

import logging
import time

import jax
import jax.numpy as jnp
import numpy as np

ALGOS = ("sac", "sac_vc", "dsac", "dadac")


def add_arguments(parser) -> None:
    parser.add_argument("--delay", default="double_gaussian",
                        help="total delay distribution (name, fixed:K, uniform:LO:HI)")
    parser.add_argument("--algos", default=",".join(ALGOS), help="comma-separated variants")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--obs-size", type=int, default=244)
    parser.add_argument("--action-size", type=int, default=17)
    parser.add_argument("--hidden", default="256,256,256", help="hidden sizes")
    parser.add_argument("--activation", default="gelu")
    parser.add_argument("--seconds", type=float, default=10.0,
                        help="timed seconds per variant (at least --min-updates updates)")
    parser.add_argument("--min-updates", type=int, default=20)
    parser.add_argument("--matmul-size", type=int, default=2048)


class _CompileCounter(logging.Handler):
    def __init__(self):
        super().__init__(level=logging.DEBUG)
        self.count = 0

    def emit(self, record):
        msg = record.getMessage()
        if "Compiling" in msg or "compiling" in msg:
            self.count += 1


def _flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0]
    return float(cost.get("flops", float("nan")))


def _matmul_gflops(n: int, seconds: float = 3.0) -> float:
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    f = jax.jit(jnp.matmul).lower(a, b).compile()
    f(a, b).block_until_ready()
    reps, t0 = 0, time.perf_counter()
    while True:
        f(a, b).block_until_ready()
        reps += 1
        dt = time.perf_counter() - t0
        if dt > seconds and reps >= 3:
            break
    return 2.0 * n ** 3 * reps / dt / 1e9


def _synthetic_batch(key, batch_size, window, obs_size, action_size):
    from dadac_jax.types import Batch
    ks = jax.random.split(key, 5)
    done = jax.random.uniform(ks[4], (batch_size, window)) < 0.01
    return Batch(
        obs=jax.random.normal(ks[0], (batch_size, window, obs_size)),
        action=jax.random.uniform(ks[1], (batch_size, window, action_size), minval=-1, maxval=1),
        reward=jax.random.normal(ks[2], (batch_size, window)),
        next_obs=jax.random.normal(ks[3], (batch_size, window, obs_size)),
        terminated=done,
        truncated=jnp.zeros((batch_size, window), bool),
        mask=jnp.ones((batch_size, window), bool),
    )


def bench_variant(algo, args, delay, hidden, counter) -> dict:
    from dadac_jax.learner import LearnerConfig, make_learner
    cfg = LearnerConfig(algo=algo, hidden_sizes=hidden, activation=args.activation,
                        batch_size=args.batch_size)
    learner = make_learner(cfg, args.obs_size, args.action_size, delay)
    state = learner.init(jax.random.key(0))
    batch = _synthetic_batch(jax.random.key(1), args.batch_size, learner.window,
                             args.obs_size, args.action_size)
    key = jax.random.key(2)

    t0 = time.perf_counter()
    update = jax.jit(learner.update, donate_argnums=0).lower(state, batch, key).compile()
    compile_s = time.perf_counter() - t0
    critic_flops = _flops(jax.jit(learner.critic_step).lower(state, batch, key).compile())
    policy_flops = _flops(jax.jit(learner.policy_step).lower(state, batch, key).compile())
    flops = critic_flops + policy_flops / cfg.policy_delay

    keys = list(jax.random.split(key, 4 * cfg.policy_delay))  # no indexing ops while timing
    for k in keys:  # warm-up: both branches of the policy cond
        state, metrics = update(state, batch, k)
    jax.block_until_ready(state)
    before = counter.count
    n, t0 = 0, time.perf_counter()
    with jax.log_compiles(True):
        while True:
            for _ in range(2 * cfg.policy_delay):
                state, metrics = update(state, batch, keys[n % len(keys)])
                n += 1
            jax.block_until_ready(state)
            dt = time.perf_counter() - t0
            if dt >= args.seconds and n >= args.min_updates:
                break
    recompiles = counter.count - before
    finite = bool(all(np.isfinite(float(v)) for v in metrics.values()))
    return {
        "algo": algo,
        "window": learner.window,
        "updates_per_s": n / dt,
        "ms_per_update": 1e3 * dt / n,
        "gflop_per_update": flops / 1e9,
        "critic_gflop": critic_flops / 1e9,
        "policy_gflop": policy_flops / 1e9,
        "gflop_per_s": flops * n / dt / 1e9,
        "compile_s": compile_s,
        "timed_updates": n,
        "recompiles_while_timing": recompiles,
        "metrics_finite": finite,
    }


def main(args) -> dict:
    from dadac_jax import delays
    delay = delays.resolve(args.delay)
    hidden = tuple(int(h) for h in args.hidden.split(","))
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]

    counter = _CompileCounter()
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler",
                 "jax._src.pjit"):
        logging.getLogger(name).addHandler(counter)

    matmul = _matmul_gflops(args.matmul_size)
    print(f"device: {jax.devices()[0].device_kind}  delay: {delay.name} (K = {delay.max_delay})  "
          f"batch {args.batch_size}  obs {args.obs_size}  action {args.action_size}  "
          f"nets {hidden} {args.activation}")
    print(f"matmul {args.matmul_size}^3 float32: {matmul:.1f} GFLOP/s")
    rows = []
    for algo in algos:
        r = bench_variant(algo, args, delay, hidden, counter)
        r["fraction_of_matmul"] = r["gflop_per_s"] / matmul
        rows.append(r)
    matmul_after = _matmul_gflops(args.matmul_size)
    header = (f"{'algo':8s} {'W':>3s} {'updates/s':>10s} {'ms/upd':>8s} {'GFLOP/upd':>10s} "
              f"{'GFLOP/s':>8s} {'vs matmul':>9s} {'compile s':>9s} {'recompiles':>10s}")
    print(header)
    for r in rows:
        print(f"{r['algo']:8s} {r['window']:3d} {r['updates_per_s']:10.1f} {r['ms_per_update']:8.2f} "
              f"{r['gflop_per_update']:10.2f} {r['gflop_per_s']:8.1f} "
              f"{100 * r['fraction_of_matmul']:8.0f}% {r['compile_s']:9.1f} "
              f"{r['recompiles_while_timing']:10d}")
    print(f"matmul rate after the runs: {matmul_after:.1f} GFLOP/s "
          f"(ratios use the first measurement)")
    return {"matmul_gflops": matmul, "matmul_gflops_after": matmul_after, "delay": delay.name,
            "batch_size": args.batch_size, "obs_size": args.obs_size,
            "action_size": args.action_size, "hidden": list(hidden), "variants": rows}
