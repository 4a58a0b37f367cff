"""End-to-end trainer throughput: time to first update, steady env steps/s, seeds, devices.

Every measurement runs in a fresh subprocess (so "cold" really is cold and
host-device counts can differ), at 1 gradient update per env step:

  first update   seconds from process start to the end of the first chunk that
                 made an update, with an empty compilation cache and program
                 store (cold) and again with what that run left there (warm:
                 programs read back, not traced; compiles are cache hits).
                 It runs what ``train()`` runs: ``train.compile_programs``
  steady state   env steps/s per seed after compilation, over --chunks chunks
  seeds          aggregate env steps/s (seeds x per-seed) with 1, 2, 4, 8 seeds
                 vmapped in one program
  devices        the same config on 1 and 2 host devices
                 (--xla_force_host_platform_device_count), envs and replay
                 sharded over them

Each ``--algos`` entry is a variant ``ALGO[:KEY=VALUE]...`` with the keys of
:data:`VARIANT_KEYS`: ``dadac:M=1`` is DADAC with ``offset_samples=1``,
``dadac:M=1:dtype=bfloat16`` the same with bfloat16 matmuls. The seeds and
devices tables run ``--scaling-algos``.

Ratios are measured in the same run; the machine is shared, so only they mean
much.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: A variant's ``KEY=VALUE`` options: the LearnerConfig field each sets, and its type.
VARIANT_KEYS = {"M": ("offset_samples", int), "L": ("segment_length", int),
                "dtype": ("matmul_dtype", str)}


def parse_variant(variant: str) -> tuple:
    """``"dadac:M=1:dtype=bfloat16"`` -> ``("dadac", {"offset_samples": 1,
    "matmul_dtype": "bfloat16"})``; ValueError on an option it does not know."""
    algo, *options = variant.split(":")
    fields = {}
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or key not in VARIANT_KEYS:
            raise ValueError(f"variant {variant!r}: option {option!r} is not KEY=VALUE with KEY "
                             f"one of {', '.join(VARIANT_KEYS)}")
        name, kind = VARIANT_KEYS[key]
        fields[name] = kind(value)
    return algo, fields


def add_arguments(p: argparse.ArgumentParser) -> None:
    from dadac_jax.networks import MATMUL_DTYPES

    p.add_argument("--env", default="humanoid")
    p.add_argument("--delay", default="double_gaussian", help="observation delay")
    p.add_argument("--algos", default="dadac,dadac:M=1,dadac:M=1:dtype=bfloat16,sac",
                   help="comma-separated variants for the first-update table, "
                        "ALGO[:M=m][:L=l][:dtype=D] (see the module doc)")
    p.add_argument("--scaling-algos", default="dadac,sac",
                   help="comma-separated variants for the seeds and devices tables")
    p.add_argument("--seeds", default="1,2,4,8", help="seed counts for the seeds table")
    p.add_argument("--devices", default="1,2", help="host device counts for the devices table")
    p.add_argument("--num-envs", type=int, default=1, help="envs per seed (devices table: at least 2)")
    p.add_argument("--chunk-steps", type=int, default=64, help="env steps per chunk while timing")
    p.add_argument("--chunks", type=int, default=3, help="chunks timed after the first")
    p.add_argument("--hidden", default="256,256,256")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--matmul-dtype", default="float32", choices=MATMUL_DTYPES,
                   help="the learner's dense-layer matmul operands (LearnerConfig.matmul_dtype)")
    p.add_argument("--sections", default="first,seeds,devices",
                   help="which tables: first (cold/warm first update), seeds, devices")


def _config(args, variant: str, seeds: int, num_envs: int):
    from dadac_jax.learner import LearnerConfig
    from dadac_jax.train import TrainConfig

    algo, fields = parse_variant(variant)
    fields = {"matmul_dtype": args.get("matmul_dtype", "float32"), **fields}
    learner = LearnerConfig(algo=algo, hidden_sizes=tuple(int(h) for h in args["hidden"].split(",")),
                            batch_size=args["batch_size"], **fields)
    return TrainConfig(env=args["env"], obs_delay=args["delay"], learner=learner, num_envs=num_envs,
                       total_steps=10**6, warmup_steps=0, replay_size=20_000 * seeds,
                       chunk_steps=args["chunk_steps"], eval_every=0, seeds=seeds)


def worker(spec: dict) -> dict:
    """Runs in the subprocess: builds, compiles, times. Prints one JSON line."""
    t_start = spec["t_start"]
    import jax

    from dadac_jax import compile_cache, train

    compile_cache.enable(spec["cache_dir"])
    config = _config(spec, spec["algo"], spec["seeds"], spec["num_envs"])
    progs = train.compile_programs(config)  # what train() does before its first chunk
    t_compiled = time.time() - t_start
    state = progs.init()
    run = progs.run_chunk
    state, m = run(state)
    jax.block_until_ready(state)
    first_update = time.time() - t_start
    times = []
    for _ in range(spec["chunks"]):
        t0 = time.perf_counter()
        state, m = run(state)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    per_seed = config.steps_per_chunk / (sum(times) / len(times))
    return {"first_update_s": first_update, "compiled_s": t_compiled,
            "programs_from_store": progs.stored, "steps_per_s_per_seed": per_seed,
            "aggregate_steps_per_s": per_seed * config.seeds, "devices": len(jax.devices()),
            "updates": int(state.updates)}


def _run(spec: dict, devices: int = 1) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    code = ("import json, sys, time; t=time.time(); spec=json.loads(sys.argv[1]); spec['t_start']=t;"
            "from experiments.bench_train import worker; print('RESULT ' + json.dumps(worker(spec)))")
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(spec)], cwd=ROOT, env=env,
                          capture_output=True, text=True)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    raise RuntimeError(f"benchmark worker failed ({spec}):\n{proc.stderr[-3000:]}")


def main(args) -> dict:
    from dadac_jax import compile_cache

    base = {"env": args.env, "delay": args.delay, "hidden": args.hidden, "batch_size": args.batch_size,
            "matmul_dtype": args.matmul_dtype,
            "chunk_steps": args.chunk_steps, "chunks": args.chunks}
    sections = set(args.sections.split(","))
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    scaling_algos = [a.strip() for a in args.scaling_algos.split(",") if a.strip()]
    for variant in algos + scaling_algos:  # a bad variant fails here, not in a worker
        _config(base, variant, 1, args.num_envs)
    results: dict = {"env": args.env, "delay": args.delay, "matmul_dtype": args.matmul_dtype,
                     "first": {}, "seeds": {}, "devices": {}}
    warm_cache = str(compile_cache.default_dir())

    if "first" in sections:
        print(f"\n## time to first update ({args.env}, {args.delay}, 1 update/env step, "
              f"{args.matmul_dtype} matmuls unless the variant names a dtype)\n")
        print("| algo | cold cache (s) | warm cache (s) | steady env steps/s |")
        print("|---|---|---|---|")
        for algo in algos:
            with tempfile.TemporaryDirectory() as tmp:  # compile cache and program store
                spec = dict(base, algo=algo, seeds=1, num_envs=args.num_envs,
                            cache_dir=os.path.join(tmp, "jax_compile_cache"))
                cold = _run(spec)
                warm = _run(spec)
            results["first"][algo] = {"cold": cold, "warm": warm}
            print(f"| {algo} | {cold['first_update_s']:.1f} | {warm['first_update_s']:.1f} | "
                  f"{warm['steps_per_s_per_seed']:.1f} |", flush=True)

    def scaling_table(name, title, counts, unit, measure):
        """One row per algo: aggregate env steps/s at each count, last vs first."""
        print(f"\n## {title} ({args.matmul_dtype} matmuls)\n")
        print("| algo | " + " | ".join(f"{c} {unit}" for c in counts) + f" | {counts[-1]} vs {counts[0]} |")
        print("|---|" + "---|" * (len(counts) + 1))
        for algo in scaling_algos:
            row = {c: measure(algo, c) for c in counts}
            results[name][algo] = row
            agg = [row[c]["aggregate_steps_per_s"] for c in counts]
            print(f"| {algo} | " + " | ".join(f"{a:.1f}" for a in agg) + f" | {agg[-1] / agg[0]:.2f}x |",
                  flush=True)

    if "seeds" in sections:
        scaling_table("seeds", "seeds in one program (aggregate env steps/s)",
                      [int(s) for s in args.seeds.split(",")], "seed(s)",
                      lambda algo, s: _run(dict(base, algo=algo, seeds=s, num_envs=args.num_envs,
                                                cache_dir=warm_cache)))
    if "devices" in sections:
        counts = [int(d) for d in args.devices.split(",")]
        n = max(args.num_envs, max(counts))
        scaling_table("devices", f"host devices ({n} envs, sharded over devices; env steps/s)",
                      counts, "device(s)",
                      lambda algo, d: _run(dict(base, algo=algo, seeds=1, num_envs=n,
                                                cache_dir=warm_cache), devices=d))
    return results
