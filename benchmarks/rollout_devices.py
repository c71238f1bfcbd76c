"""``apfjax.rollout`` on one JAX device against one device per core:
the same fixed workload (10-obstacle random scenes, every run stepping ``STEPS`` steps,
metrics only, float32), each in a fresh process since the device count is fixed when JAX
starts; best of 3 after a warm-up call.

    python benchmarks/rollout_devices.py [--scenarios 4096]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import common

STEPS = 200
CHILD = """
import json, sys, time
import apfjax, common
n = int(sys.argv[1]); steps = int(sys.argv[2])
sc = common.scenarios(n, 10, seed=3)
params = apfjax.Params(budget_ratio=1e6)  # no run ends before the scan: a fixed workload
run = lambda: apfjax.rollout(sc, params, max_steps=steps, trajectories=False)
run()
import jax
print(json.dumps({"devices": len(jax.devices()), "seconds": common.best_time(run, 3)}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=4096)
    args = ap.parse_args()
    here = Path(__file__).resolve().parent
    rows = []
    for devices in (1, len(os.sched_getaffinity(0))):
        env = {**os.environ, "JAX_NUM_CPU_DEVICES": str(devices), "PYTHONPATH": str(here)}
        done = subprocess.run([sys.executable, "-c", CHILD, str(args.scenarios), str(STEPS)], capture_output=True, text=True,
                              env=env, cwd=here, check=True)
        out = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append({"devices": out["devices"], "seconds": round(out["seconds"], 4),
                     "M_steps_per_s": round(args.scenarios * STEPS / out["seconds"] / 1e6, 3)})
    for r in rows:
        r["ratio"] = round(r["M_steps_per_s"] / rows[0]["M_steps_per_s"], 3)
    print(f"apfjax.rollout, {args.scenarios} scenarios x {STEPS} steps, 10 obstacles, float32, metrics only")
    print(common.table(rows, ["devices", "seconds", "M_steps_per_s", "ratio"]))
    print(f"written: {common.write('rollout_devices', {'scenarios': args.scenarios, 'steps': STEPS, 'rows': rows})}")


if __name__ == "__main__":
    main()
