"""Benchmark 2: the machine's limit as XLA reaches it, and apfjax's fraction of it.

Peak float32 FMA throughput from simple fused elementwise kernels over a batch split
across the host's CPU devices: ``x = x * a + b`` as one dependent chain per element (this
measures FMA latency more than throughput), as 12 independent chains per element (enough
to fill the FMA pipelines), and the same 12 chains compiled with 512-bit vectors
(``xla_cpu_prefer_vector_width=512``; XLA:CPU emits 256-bit vectors by default). The peak
is the best of them. Peak ``exp`` throughput likewise: one chain of ``exp`` per element and
8 independent ones. Then apfjax's adaptive kernel at 100 obstacles (fixed workload) on
every obstacle slot, with the flops per scenario-step of ``throughput.K_FLOPS``, as a
fraction of each peak (culled, the kernel skips most of those flops, so their count
would overstate what it computes).

    python benchmarks/machine_limit.py
"""

from __future__ import annotations

import argparse

import common

common.setup()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from throughput import K_FLOPS, apfjax_runner  # noqa: E402

WIDE = {"xla_cpu_prefer_vector_width": 512}


def _rate(fn, x, work: float, repeats: int, options=None) -> float:
    compiled = jax.jit(fn).lower(x).compile(options) if options else jax.jit(fn).lower(x).compile()
    jax.block_until_ready(compiled(x))
    return work / common.best_time(lambda: jax.block_until_ready(compiled(x)), repeats)


def fma_peak(n: int, repeats: int, chains: int, links: int, options=None) -> float:
    """FLOP/s of ``chains`` independent chains of ``links`` multiply-adds per element."""
    def kernel(x):
        xs = [x + np.float32(0.01 * c) for c in range(chains)]
        for _ in range(links):
            xs = [v * np.float32(0.999) + np.float32(1e-3) for v in xs]
        return sum(xs[1:], xs[0])

    return _rate(kernel, common.sharded(jnp.ones((n,), jnp.float32)), 2.0 * chains * links * n, repeats, options)


def exp_peak(n: int, repeats: int, chains: int, links: int = 16) -> float:
    """exp/s of ``chains`` independent chains of ``links`` exps per element."""
    def kernel(x):
        xs = [x - np.float32(0.01 * c) for c in range(chains)]
        for _ in range(links):
            xs = [jnp.exp(v) * np.float32(-0.5) for v in xs]  # stays in [-0.5, 0]: no overflow, no subnormals
        return sum(xs[1:], xs[0])

    return _rate(kernel, common.sharded(jnp.full((n,), -0.25, jnp.float32)), float(chains * links * n), repeats)


def step_floor(M: int, fma_flops_per_s: float, exp_per_s: float) -> float:
    """Scenario-steps/s of the adaptive step's cost floor at ``M`` obstacles: per heading
    and obstacle two multiply-adds and a min (the min counted as one more FMA's issue
    slot), and one exp per heading, at the measured peaks; every other part of a step
    (the attractive term, the heading choice, the status and the metrics) counted free."""
    fma_per_s = fma_flops_per_s / 2  # multiply-adds per second
    seconds = common.K * M * 3 / fma_per_s + common.K / exp_per_s
    return 1.0 / seconds


def limits(elements: int = 1 << 22, repeats: int = 5) -> dict:
    """The machine's measured limits: {"fma": {kernel: FLOP/s}, "exp": {kernel: exp/s},
    "fma_peak", "exp_peak", "default_width_fma"}, as :func:`main` prints them."""
    n, r = elements, repeats
    fmas = {
        "one dependent chain": fma_peak(n, r, 1, 64),
        "12 independent chains": fma_peak(n // 4, r, 12, 32),
        "12 chains, 512-bit vectors": fma_peak(n // 4, r, 12, 32, WIDE),
    }
    exps = {"one dependent chain": exp_peak(n, r, 1), "8 independent chains": exp_peak(n // 4, r, 8)}
    return {"fma": fmas, "exp": exps, "fma_peak": max(fmas.values()), "exp_peak": max(exps.values()),
            "default_width_fma": max(fmas["one dependent chain"], fmas["12 independent chains"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--elements", type=int, default=1 << 22)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenarios", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args()
    lim = limits(args.elements, args.repeats)
    fmas, exps, fma, exp_best, default_fma = lim["fma"], lim["exp"], lim["fma_peak"], lim["exp_peak"], lim["default_width_fma"]
    sc = common.scenarios(args.scenarios, 100, seed=100)
    run, compile_s = apfjax_runner(sc, args.steps, cull=0, every_lane=True)
    run()
    t = common.best_time(run, 3)
    rate = args.scenarios * args.steps / t
    flops = K_FLOPS(100)
    achieved = rate * flops["fma_flops"]
    rows = [{"what": f"float32 FMA, {k}", "value": f"{v / 1e9:.1f} GFLOP/s"} for k, v in fmas.items()]
    rows += [{"what": f"exp, {k}", "value": f"{v / 1e9:.2f} G exp/s"} for k, v in exps.items()]
    rows += [
        {"what": "apfjax, 100 obstacles, every slot", "value": f"{rate / 1e6:.3f} M scenario-steps/s"},
        {"what": "FMA flops per scenario-step", "value": f"{flops['fma_flops']}"},
        {"what": "apfjax FMA throughput", "value": f"{achieved / 1e9:.1f} GFLOP/s"},
        {"what": "  of the peak (best kernel)", "value": f"{achieved / fma:.0%}"},
        {"what": "  of the 256-bit peak (XLA's default)", "value": f"{achieved / default_fma:.0%}"},
        {"what": "  of the one-chain kernel", "value": f"{achieved / fmas['one dependent chain']:.0%}"},
        {"what": "apfjax exp throughput", "value": f"{rate * flops['exp'] / 1e9:.3f} G exp/s = {rate * flops['exp'] / exp_best:.0%} of peak"},
        {"what": "compile time at 100 obstacles, every slot", "value": f"{compile_s:.2f} s"},
    ]
    print(common.table(rows, ["what", "value"]))
    path = common.write("machine_limit", {
        "fma_flops_per_s": fmas, "fma_peak": fma, "exp_per_s": exps, "exp_peak": exp_best,
        "apfjax_steps_per_s_100": rate, "fma_flops_per_step": flops["fma_flops"], "fraction_of_fma_peak": achieved / fma,
        "fraction_of_default_width_peak": achieved / default_fma, "compile_s_100": compile_s,
    })
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
