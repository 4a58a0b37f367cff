"""Learner throughput: updates/s and GFLOP/s of the four variants.

For each algorithm, one compiled ``update`` (jit, state donated) is timed on a
fixed synthetic batch with humanoid-sized inputs (obs 244, action 17 by
default). FLOPs come from XLA's cost analysis of the compiled programs: the
critic half every call plus the policy half every ``policy_delay``-th call
(XLA counts a ``lax.cond`` as its costlier branch, so the whole update is not
used for this). A 2048^3 float32 matmul is timed in the same run, in short
blocks interleaved with the variant's update blocks (so both see the same
machine load); ratios are against it. ``jax.log_compiles`` guards the timed loops: any compile there is
reported (and makes the numbers invalid).
"""

from __future__ import annotations

import logging
import os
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
    parser.add_argument("--block", type=float, default=0.5,
                        help="seconds per interleaved block of updates / matmuls")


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


def _make_matmul(n: int):
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    f = jax.jit(jnp.matmul).lower(a, b).compile()
    f(a, b).block_until_ready()
    return lambda: f(a, b).block_until_ready()


def _timed_block(fn, seconds: float) -> tuple:
    """Runs ``fn()`` repeatedly for about ``seconds``; returns (calls, seconds)."""
    reps, t0 = 0, time.perf_counter()
    while True:
        fn()
        reps += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return reps, dt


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


def bench_variant(algo, args, delay, hidden, counter, matmul) -> dict:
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
    box = {"state": state, "n": 0, "metrics": None}

    def run_updates():  # whole policy_delay cycles, so the two branches mix as in training
        st = box["state"]
        for _ in range(2 * cfg.policy_delay):
            st, box["metrics"] = update(st, batch, keys[box["n"] % len(keys)])
            box["n"] += 1
        jax.block_until_ready(st)
        box["state"] = st

    run_updates()  # warm-up: both branches of the policy cond
    box["n"] = 0
    before = counter.count
    # Interleave short blocks of updates and of the reference matmul, so both
    # see the same machine (other processes' load) in the same proportion.
    upd_t = mm_t = 0.0
    mm_n = 0
    best_upd = best_mm = 0.0  # best block rates: the least disturbed by other load
    mm_flops = 2.0 * args.matmul_size ** 3
    with jax.log_compiles(True):
        while upd_t < args.seconds or box["n"] < args.min_updates:
            n0 = box["n"]
            _, dt = _timed_block(run_updates, args.block)
            upd_t += dt
            best_upd = max(best_upd, (box["n"] - n0) / dt)
            reps, dt = _timed_block(matmul, args.block)
            mm_n, mm_t = mm_n + reps, mm_t + dt
            best_mm = max(best_mm, mm_flops * reps / dt / 1e9)
    # update_cycle: policy_delay updates per call, target networks batched.
    batches = jax.tree.map(lambda x: jnp.stack([x] * cfg.policy_delay), batch)
    cycle = jax.jit(learner.update_cycle, donate_argnums=0).lower(
        box["state"], batches, key).compile()
    cycle_flops = _flops(cycle) / cfg.policy_delay
    cbox = {"state": box["state"], "n": 0}

    def run_cycles():
        st = cbox["state"]
        for _ in range(2):
            st, _ = cycle(st, batches, keys[cbox["n"] % len(keys)])
            cbox["n"] += cfg.policy_delay
        jax.block_until_ready(st)
        cbox["state"] = st

    run_cycles()
    cbox["n"] = 0
    cyc_t, best_cyc = 0.0, 0.0
    with jax.log_compiles(True):
        while cyc_t < args.seconds / 2:
            n0 = cbox["n"]
            _, dt = _timed_block(run_cycles, args.block)
            cyc_t += dt
            best_cyc = max(best_cyc, (cbox["n"] - n0) / dt)
            reps, dt = _timed_block(matmul, args.block)
            mm_n, mm_t = mm_n + reps, mm_t + dt
            best_mm = max(best_mm, mm_flops * reps / dt / 1e9)
    recompiles = counter.count - before
    n, dt, metrics = box["n"], upd_t, box["metrics"]
    matmul_rate = mm_flops * mm_n / mm_t / 1e9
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
        "matmul_gflop_per_s": matmul_rate,
        "fraction_of_matmul": flops * n / dt / 1e9 / matmul_rate,
        "best_block_updates_per_s": best_upd,
        "best_block_gflop_per_s": best_upd * flops / 1e9,
        "best_block_matmul_gflop_per_s": best_mm,
        "best_block_fraction_of_matmul": best_upd * flops / 1e9 / best_mm,
        "cycle_updates_per_s": cbox["n"] / cyc_t,
        "cycle_gflop_per_update": cycle_flops / 1e9,
        "cycle_fraction_of_matmul": cycle_flops * cbox["n"] / cyc_t / 1e9 / matmul_rate,
        "best_block_cycle_updates_per_s": best_cyc,
        "best_block_cycle_fraction_of_matmul": best_cyc * cycle_flops / 1e9 / best_mm,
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

    print(f"device: {jax.devices()[0].device_kind}  delay: {delay.name} (K = {delay.max_delay})  "
          f"batch {args.batch_size}  obs {args.obs_size}  action {args.action_size}  "
          f"nets {hidden} {args.activation}")
    matmul = _make_matmul(args.matmul_size)
    rows = [bench_variant(algo, args, delay, hidden, counter, matmul) for algo in algos]
    print("update(): one critic update per call; cycle: update_cycle(), policy_delay updates "
          "per call (target networks batched over the cycle)")
    print(f"{'':11s} {'--- mean over all blocks ---------------------':46s}  "
          f"{'--- best block (least disturbed) ---':36s}")
    print(f"{'algo':7s} {'W':>2s} {'upd/s':>6s} {'GFLOP/upd':>9s} {'GFLOP/s':>7s} {'matmul':>6s} "
          f"{'ratio':>5s} {'cycle':>6s} {'ratio':>5s}  {'upd/s':>6s} {'ratio':>5s} {'cycle':>6s} "
          f"{'ratio':>5s} {'matmul':>6s}  {'compile s':>9s} {'recompiles':>10s}")
    for r in rows:
        print(f"{r['algo']:7s} {r['window']:2d} {r['updates_per_s']:6.1f} {r['gflop_per_update']:9.2f} "
              f"{r['gflop_per_s']:7.1f} {r['matmul_gflop_per_s']:6.1f} "
              f"{100 * r['fraction_of_matmul']:4.0f}% {r['cycle_updates_per_s']:6.1f} "
              f"{100 * r['cycle_fraction_of_matmul']:4.0f}%  {r['best_block_updates_per_s']:6.1f} "
              f"{100 * r['best_block_fraction_of_matmul']:4.0f}% "
              f"{r['best_block_cycle_updates_per_s']:6.1f} "
              f"{100 * r['best_block_cycle_fraction_of_matmul']:4.0f}% "
              f"{r['best_block_matmul_gflop_per_s']:6.1f}  "
              f"{r['compile_s']:9.1f} {r['recompiles_while_timing']:10d}")
    try:
        load = " (load average %.1f %.1f %.1f)" % os.getloadavg()
    except OSError:
        load = ""
    print(f"matmul {args.matmul_size}^3 float32 interleaved with each variant{load}; "
          f"ratio = achieved update GFLOP/s / that matmul GFLOP/s")
    return {"delay": delay.name, "batch_size": args.batch_size, "obs_size": args.obs_size,
            "action_size": args.action_size, "hidden": list(hidden), "variants": rows}
