"""Learner throughput: updates/s and GFLOP/s of every algorithm; update time against K.

For each algorithm and matmul dtype (``--matmul-dtypes``: float32, and
bfloat16 mixed precision, ``LearnerConfig.matmul_dtype``), the compiled
``update`` (jit, state donated) is timed on a fixed synthetic batch with
humanoid-sized inputs (obs 244, action 17 by default), and so is
``update_cycle`` (``policy_delay`` updates per call, the target networks
batched over the cycle). float32 programs are compiled twice: with XLA's
default CPU options, and with YNNPACK fusions off
(``xla_cpu_experimental_ynn_fusion_type=""``, dots then go to Eigen), which
is faster for these shapes on the 2-core CPU this project targets; a caller
opts in with ``jax.jit(..., compiler_options=NO_YNN)``. bfloat16 programs use
the default options only (YNNPACK is what runs bfloat16 dots on the AMX
units; without it they are slower than float32).

FLOPs per update come from XLA's cost analysis of the compiled programs: the
critic half every call plus the policy half every ``policy_delay``-th call
(XLA counts a ``lax.cond`` as its costlier branch, so the whole update is not
used), and ``update_cycle``'s own count divided by ``policy_delay``. A large
square matmul (``--matmul-size``, float32 and, when bfloat16 is measured, a
bfloat16 one accumulating in float32; each under both compiler settings, the
faster counts) is timed in short blocks interleaved with the update blocks,
so all see the same load from other processes. Each row's ratio is against
the matmul of its own dtype; bfloat16 rows also give the ratio against the
float32 matmul. The "best" columns use the fastest block of each, the least
disturbed by other load. ``jax.log_compiles`` guards the timed loops: any
compile there is counted and reported.
"""

from __future__ import annotations

import logging
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from dadac_jax.algorithms import ALGOS  # every row of the algorithm table

_CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
#: XLA CPU options: YNNPACK fusions off (Eigen dots); faster here, see module doc.
NO_YNN = {"xla_cpu_experimental_ynn_fusion_type": ""}
COMPILERS = (("default", {}), ("no_ynn", NO_YNN))
#: The compiler settings measured for each matmul dtype (see the module doc).
COMPILERS_FOR = {"float32": COMPILERS, "bfloat16": COMPILERS[:1]}


def add_arguments(parser) -> None:
    parser.add_argument("--delay", default="double_gaussian",
                        help="total delay distribution (name, fixed:K, uniform:LO:HI)")
    parser.add_argument("--algos", default=",".join(ALGOS), help="comma-separated variants")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--obs-size", type=int, default=244)
    parser.add_argument("--action-size", type=int, default=17)
    parser.add_argument("--hidden", default="256,256,256", help="hidden sizes")
    parser.add_argument("--activation", default="gelu")
    parser.add_argument("--matmul-dtypes", default="float32,bfloat16",
                        help="dense-layer matmul operand dtypes to measure (comma-separated): "
                             "float32, bfloat16 (mixed precision, float32 accumulation)")
    parser.add_argument("--seconds", type=float, default=4.0,
                        help="timed seconds per variant and mode")
    parser.add_argument("--block", type=float, default=0.3,
                        help="seconds per interleaved timing block")
    parser.add_argument("--matmul-size", type=int, default=2048)
    parser.add_argument("--k-values", default="1,6,10,20",
                        help="K-scaling table: update time against the largest delay K "
                             "(delay uniform over 1..K) for --k-algos; empty to skip")
    parser.add_argument("--k-algos", default="dadac,state_aug_mlp")


class _CompileCounter(logging.Handler):
    def __init__(self):
        super().__init__(level=logging.DEBUG)
        self.count = 0

    def emit(self, record):
        if "ompiling" in record.getMessage():
            self.count += 1


def _flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0]
    return float(cost.get("flops", float("nan")))


def _synthetic_batch(key, batch_size, window, obs_size, action_size, learner=None):
    """Random humanoid-sized windows, with the extras ``learner.replay_fields`` names."""
    from dadac_jax.types import Batch
    ks = jax.random.split(key, 6)
    done = jax.random.uniform(ks[4], (batch_size, window)) < 0.01
    extras = {}
    for i, name in enumerate(learner.replay_fields if learner is not None else ()):
        shape = {"action_history": (learner.action_history, action_size), "true_obs": (obs_size,),
                 "next_true_obs": (obs_size,)}.get(name, ())
        x = jax.random.normal(jax.random.fold_in(ks[5], i), (batch_size, window) + shape)
        extras[name] = jnp.ones_like(x) if name == "env_stepped" else (
            jnp.zeros_like(x) if name in ("env_terminated", "env_truncated") else x)
    return Batch(
        obs=jax.random.normal(ks[0], (batch_size, window, obs_size)),
        action=jax.random.uniform(ks[1], (batch_size, window, action_size), minval=-1, maxval=1),
        reward=jax.random.normal(ks[2], (batch_size, window)),
        next_obs=jax.random.normal(ks[3], (batch_size, window, obs_size)),
        terminated=done,
        truncated=jnp.zeros((batch_size, window), bool),
        mask=jnp.ones((batch_size, window), bool),
        extras=extras,
    )


class _Timer:
    """A callable block of work, its accumulated time and its best rate."""

    def __init__(self, run, units_per_run):
        self.run, self.units = run, units_per_run
        self.total_units = 0.0
        self.total_s = 0.0
        self.total_cpu_s = 0.0
        self.best = 0.0

    def block(self, seconds):
        units, t0, c0 = 0, time.perf_counter(), time.process_time()
        while True:
            self.run()
            units += self.units
            dt = time.perf_counter() - t0
            if dt >= seconds:
                break
        self.total_units += units
        self.total_s += dt
        self.total_cpu_s += time.process_time() - c0
        self.best = max(self.best, units / dt)

    @property
    def per_cpu(self):
        """Rate per CPU-second of this process, times the core count: the rate
        had it had all cores (an estimate on a machine shared with others)."""
        return self.total_units / self.total_cpu_s * _CORES if self.total_cpu_s else float("nan")

    @property
    def mean(self):
        return self.total_units / self.total_s if self.total_s else float("nan")


def _matmul_timer(n, options, dtype="float32"):
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32).astype(dtype)
    matmul = lambda x, y: jnp.matmul(x, y, preferred_element_type=jnp.float32)  # noqa: E731
    f = jax.jit(matmul, compiler_options=options or None).lower(a, a).compile()
    f(a, a).block_until_ready()
    return _Timer(lambda: f(a, a).block_until_ready(), 2.0 * n ** 3 / 1e9)


def _setup(algo, args, delay, hidden, matmul_dtype="float32"):
    """The learner for ``algo``, its initial state and a synthetic batch for it."""
    from dadac_jax.learner import LearnerConfig, make_learner
    cfg = LearnerConfig(algo=algo, hidden_sizes=hidden, activation=args.activation,
                        batch_size=args.batch_size, matmul_dtype=matmul_dtype)
    learner = make_learner(cfg, args.obs_size, args.action_size, delay)
    batch = _synthetic_batch(jax.random.key(1), args.batch_size, learner.window,
                             args.obs_size, args.action_size, learner)
    return learner, learner.init(jax.random.key(0)), batch


def bench_variant(algo, dtype, args, delay, hidden, counter, matmuls) -> dict:
    """One algorithm at one matmul dtype; ``matmuls``: {(dtype, compiler): timer}."""
    learner, state, batch = _setup(algo, args, delay, hidden, dtype)
    compilers = COMPILERS_FOR[dtype]
    d = learner.config.policy_delay
    batches = jax.tree.map(lambda x: jnp.stack([x] * d), batch)
    key = jax.random.key(2)
    keys = list(jax.random.split(key, 4 * d))  # a list: no indexing ops while timing

    critic_flops = _flops(jax.jit(learner.critic_step).lower(state, batch, key).compile())
    policy_flops = _flops(jax.jit(learner.policy_step).lower(state, batch, key).compile())
    flops = critic_flops + policy_flops / d  # per update, as the schedule mixes them

    timers, info = {}, {}
    for cname, options in compilers:
        t0 = time.perf_counter()
        update = jax.jit(learner.update, donate_argnums=0,
                         compiler_options=options or None).lower(state, batch, key).compile()
        compile_s = time.perf_counter() - t0
        cycle = jax.jit(learner.update_cycle, donate_argnums=0,
                        compiler_options=options or None).lower(state, batches, key).compile()
        info[cname] = {"update_compile_s": compile_s,
                       "cycle_gflop_per_update": _flops(cycle) / d / 1e9}

        def make_update_run(update=update):
            box = {"state": jax.tree.map(jnp.copy, state), "i": 0, "metrics": None}

            def run():  # whole cycles, so both branches of the policy cond mix as in training
                st = box["state"]
                for _ in range(2 * d):
                    st, box["metrics"] = update(st, batch, keys[box["i"] % len(keys)])
                    box["i"] += 1
                jax.block_until_ready(st)
                box["state"] = st
            return run, box

        def make_cycle_run(cycle=cycle):
            box = {"state": jax.tree.map(jnp.copy, state), "i": 0}

            def run():
                st = box["state"]
                for _ in range(2):
                    st, _ = cycle(st, batches, keys[box["i"] % len(keys)])
                    box["i"] += 1
                jax.block_until_ready(st)
                box["state"] = st
            return run, box

        run, box = make_update_run()
        run()  # warm-up
        timers[f"update/{cname}"] = _Timer(run, 2 * d)
        info[cname]["update_box"] = box
        run, _ = make_cycle_run()
        run()
        timers[f"cycle/{cname}"] = _Timer(run, 2 * d)

    before = counter.count
    with jax.log_compiles(True):
        spent = 0.0
        while spent < args.seconds:
            for t in list(timers.values()) + list(matmuls.values()):
                t.block(args.block)
            spent = min(t.total_s for t in timers.values())
    recompiles = counter.count - before

    metrics = info["default"]["update_box"]["metrics"]
    finite = bool(all(np.isfinite(float(v)) for v in metrics.values()))
    same = [t for (d, _), t in matmuls.items() if d == dtype]
    mm_mean = max(t.mean for t in same)
    mm_best = max(t.best for t in same)
    mm_cpu = max(t.per_cpu for t in same)
    mm_f32 = max(t.mean for (d, _), t in matmuls.items() if d == "float32")
    row = {"algo": algo, "matmul_dtype": dtype, "window": learner.window,
           "gflop_per_update": flops / 1e9,
           "critic_gflop": critic_flops / 1e9, "policy_gflop": policy_flops / 1e9,
           "matmul_gflop_per_s": mm_mean, "best_matmul_gflop_per_s": mm_best,
           "cpu_normalised_matmul_gflop_per_s": mm_cpu,
           "recompiles_while_timing": recompiles, "metrics_finite": finite}
    for name, t in timers.items():
        kind, cname = name.split("/")
        f = flops if kind == "update" else info[cname]["cycle_gflop_per_update"] * 1e9
        row[name] = {"updates_per_s": t.mean, "gflop_per_s": t.mean * f / 1e9,
                     "ratio": t.mean * f / 1e9 / mm_mean,
                     "best_updates_per_s": t.best, "best_ratio": t.best * f / 1e9 / mm_best,
                     "cpu_normalised_updates_per_s": t.per_cpu,
                     "cpu_normalised_ratio": t.per_cpu * f / 1e9 / mm_cpu,
                     "ratio_to_float32_matmul": t.mean * f / 1e9 / mm_f32}
    row["compile_s"] = {c: info[c]["update_compile_s"] for c, _ in compilers}
    # The fastest way to run this variant (mean over blocks), for summaries.
    fastest = max(timers, key=lambda m: row[m]["updates_per_s"])
    row.update(fastest_mode=fastest, updates_per_s=row[fastest]["updates_per_s"],
               gflop_per_s=row[fastest]["gflop_per_s"], ratio=row[fastest]["ratio"],
               ratio_to_float32_matmul=row[fastest]["ratio_to_float32_matmul"])
    return row


def k_scaling(args, hidden, counter) -> dict:
    """ms per update (default compiler, update() in whole policy cycles) against K."""
    from dadac_jax import delays

    ks = [int(k) for k in args.k_values.split(",") if k.strip()]
    algos = [a.strip() for a in args.k_algos.split(",") if a.strip()]
    table = {}
    for k in ks:
        delay = delays.uniform(1, k)
        table[k] = {}
        for algo in algos:
            learner, state, batch = _setup(algo, args, delay, hidden)
            update = jax.jit(learner.update, donate_argnums=0)
            keys = list(jax.random.split(jax.random.key(2), 2 * learner.config.policy_delay))
            box = {"state": update(state, batch, keys[0])[0]}

            def run(box=box, update=update, batch=batch, keys=keys):
                st = box["state"]
                for kk in keys:
                    st, _ = update(st, batch, kk)
                box["state"] = jax.block_until_ready(st)

            run()
            timer = _Timer(run, len(keys))
            before = counter.count
            with jax.log_compiles(True):
                while timer.total_s < args.seconds / 2:
                    timer.block(args.block)
            table[k][algo] = {"ms_per_update": 1e3 / timer.mean, "window": learner.window,
                              "actor_input": learner.policy_input_size,
                              "recompiles_while_timing": counter.count - before}
    print(f"\nupdate time against the largest delay K (delay uniform over 1..K, batch "
          f"{args.batch_size}, nets {hidden}): ms per update")
    print("| K | " + " | ".join(f"{a} (window, actor input)" for a in algos)
          + (f" | {algos[0]} / {algos[1]} |" if len(algos) == 2 else " |"))
    print("|---|" + "---|" * (len(algos) + (len(algos) == 2)))
    for k in ks:
        cells = [f"{table[k][a]['ms_per_update']:.1f} ({table[k][a]['window']}, "
                 f"{table[k][a]['actor_input']})" for a in algos]
        if len(algos) == 2:
            cells.append(f"{table[k][algos[0]]['ms_per_update'] / table[k][algos[1]]['ms_per_update']:.2f}x")
        print(f"| {k} | " + " | ".join(cells) + " |", flush=True)
    return {str(k): v for k, v in table.items()}


def main(args) -> dict:
    from dadac_jax import delays
    delay = delays.resolve(args.delay)
    hidden = tuple(int(h) for h in args.hidden.split(","))
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    dtypes = [d.strip() for d in args.matmul_dtypes.split(",") if d.strip()]
    for d in dtypes:
        if d not in COMPILERS_FOR:
            raise ValueError(f"unknown matmul dtype {d!r} in --matmul-dtypes; valid: "
                             f"{sorted(COMPILERS_FOR)}")
    if "float32" not in dtypes:
        dtypes.insert(0, "float32")  # the reference every ratio is quoted against

    counter = _CompileCounter()
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler",
                 "jax._src.pjit"):
        logging.getLogger(name).addHandler(counter)

    print(f"device: {jax.devices()[0].device_kind}  delay: {delay.name} (K = {delay.max_delay})  "
          f"batch {args.batch_size}  obs {args.obs_size}  action {args.action_size}  "
          f"nets {hidden} {args.activation}")
    matmuls = {(d, c): _matmul_timer(args.matmul_size, o, d) for d in dtypes for c, o in COMPILERS}
    rows = [bench_variant(a, d, args, delay, hidden, counter, matmuls) for a in algos for d in dtypes]
    k_table = k_scaling(args, hidden, counter) if args.k_values.strip() else {}

    modes = [f"{k}/{c}" for k in ("update", "cycle") for c, _ in COMPILERS]
    n = args.matmul_size
    print(f"\nupdates/s (ratio = achieved GFLOP/s / {n}^3 matmul GFLOP/s of the row's dtype); "
          "mean over all blocks [best block]; '-': not measured (see the module doc)")
    print(f"{'algo':13s} {'dtype':8s} {'W':>2s} {'GFLOP/upd':>9s} "
          + " ".join(f"{m:>22s}" for m in modes) + f" {'matmul':>13s} {'recompiles':>10s}")
    for r in rows:
        cells = " ".join(
            f"{r[m]['updates_per_s']:6.1f} {100 * r[m]['ratio']:3.0f}% "
            f"[{r[m]['best_updates_per_s']:5.1f} {100 * r[m]['best_ratio']:3.0f}%]"
            if m in r else f"{'-':>22s}" for m in modes)
        print(f"{r['algo']:13s} {r['matmul_dtype']:8s} {r['window']:2d} "
              f"{r['gflop_per_update']:9.2f} {cells} "
              f"{r['matmul_gflop_per_s']:5.0f} [{r['best_matmul_gflop_per_s']:5.0f}] "
              f"{r['recompiles_while_timing']:10d}")
    print(f"\nCPU-time normalised (rate per CPU-second of this process x {_CORES} cores: "
          "an estimate of the unshared rate): updates/s and ratio")
    print(f"{'algo':13s} {'dtype':8s} " + " ".join(f"{m:>15s}" for m in modes) + f" {'matmul':>7s}")
    for r in rows:
        print(f"{r['algo']:13s} {r['matmul_dtype']:8s} " + " ".join(
            f"{r[m]['cpu_normalised_updates_per_s']:9.1f} {100 * r[m]['cpu_normalised_ratio']:3.0f}%"
            if m in r else f"{'-':>15s}" for m in modes)
            + f" {r['cpu_normalised_matmul_gflop_per_s']:7.0f}")
    f32 = max(t.mean for (d, _), t in matmuls.items() if d == "float32")
    print(f"\nfastest mode of each (mean over blocks); float32 {n}^3 matmul: {f32:.0f} GFLOP/s")
    print("| algo | matmul dtype | mode | updates/s | GFLOP/s | vs own-dtype matmul "
          "| vs float32 matmul |")
    print("|---|---|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['algo']} | {r['matmul_dtype']} | {r['fastest_mode']} | "
              f"{r['updates_per_s']:.1f} | {r['gflop_per_s']:.0f} | {100 * r['ratio']:.0f}% | "
              f"{100 * r['ratio_to_float32_matmul']:.0f}% |")
    try:
        print("load average at the end: %.1f %.1f %.1f" % os.getloadavg())
    except OSError:
        pass
    return {"delay": delay.name, "batch_size": args.batch_size, "obs_size": args.obs_size,
            "action_size": args.action_size, "hidden": list(hidden), "variants": rows,
            "matmul_gflop_per_s": {f"{d}/{c}": t.mean for (d, c), t in matmuls.items()},
            "k_scaling": k_table}
