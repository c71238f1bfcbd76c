"""Benchmark 2: the machine's limit as XLA reaches it, and apfjax's fraction of it.

Peak float32 FMA throughput: a fused elementwise chain ``x = x * a + b`` (64 links) over
a batch split across the host's CPU devices; peak ``exp`` throughput: a fused chain of
``exp`` calls. Then apfjax's adaptive kernel at 100 obstacles (fixed workload), with the
flops per scenario-step of ``throughput.K_FLOPS``, as a fraction of the FMA peak.

    python benchmarks/machine_limit.py
"""

from __future__ import annotations

import argparse

import common

common.setup()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P  # noqa: E402

from throughput import K_FLOPS, apfjax_runner  # noqa: E402

LINKS = 64


def sharded(x):
    devices = jax.devices()
    if len(devices) == 1:
        return x
    return jax.device_put(x, NamedSharding(Mesh(np.array(devices), ("s",)), P("s")))


def fma_peak(n: int, repeats: int) -> float:
    a = jnp.float32(0.999)
    b = jnp.float32(1e-3)

    @jax.jit
    def chain(x):
        for _ in range(LINKS):
            x = x * a + b
        return x

    x = sharded(jnp.ones((n,), jnp.float32))
    jax.block_until_ready(chain(x))
    t = common.best_time(lambda: jax.block_until_ready(chain(x)), repeats)
    return 2 * LINKS * n / t


def exp_peak(n: int, repeats: int) -> float:
    @jax.jit
    def chain(x):
        for _ in range(16):
            x = jnp.exp(x) * jnp.float32(-0.5)  # stays in [-0.5, 0]: no overflow, no subnormals
        return x

    x = sharded(jnp.full((n,), -0.25, jnp.float32))
    jax.block_until_ready(chain(x))
    t = common.best_time(lambda: jax.block_until_ready(chain(x)), repeats)
    return 16 * n / t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--elements", type=int, default=1 << 22)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenarios", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args()
    fma = fma_peak(args.elements, args.repeats)
    exps = exp_peak(args.elements, args.repeats)
    sc = common.scenarios(args.scenarios, 100, seed=100)
    run, compile_s = apfjax_runner(sc, args.steps)
    run()
    t = common.best_time(run, 3)
    rate = args.scenarios * args.steps / t
    flops = K_FLOPS(100)
    achieved = rate * flops["fma_flops"]
    rows = [
        {"what": "peak float32 FMA (fused chain)", "value": f"{fma / 1e9:.1f} GFLOP/s"},
        {"what": "peak exp (fused chain)", "value": f"{exps / 1e9:.2f} G exp/s"},
        {"what": "apfjax, 100 obstacles", "value": f"{rate / 1e6:.3f} M scenario-steps/s"},
        {"what": "FMA flops per scenario-step", "value": f"{flops['fma_flops']}"},
        {"what": "apfjax FMA throughput", "value": f"{achieved / 1e9:.1f} GFLOP/s = {achieved / fma:.0%} of peak"},
        {"what": "apfjax exp throughput", "value": f"{rate * flops['exp'] / 1e9:.3f} G exp/s = {rate * flops['exp'] / exps:.0%} of peak"},
        {"what": "compile time at 100 obstacles", "value": f"{compile_s:.2f} s"},
    ]
    print(common.table(rows, ["what", "value"]))
    path = common.write("machine_limit", {
        "fma_flops_per_s": fma, "exp_per_s": exps, "apfjax_steps_per_s_100": rate, "fma_flops_per_step": flops["fma_flops"],
        "fraction_of_fma_peak": achieved / fma, "compile_s_100": compile_s,
    })
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
