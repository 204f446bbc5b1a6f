"""The platform excursions' cost (issue 16 item 2): Table 3 configuration 2 x 256 seeds x 60 s
through simulate, platform reductions off and on, twice each (the second of each: no compile).

    python benchmarks/platform_cost.py
"""
import time, numpy as np, jaxfid
from jaxfid.runtime import configure; configure()
from jaxfid.studies.engine import simulate
cfg = jaxfid.table3_config("2")
seeds = np.arange(256)
for plat in (False, True, False, True):
    t = time.perf_counter(); r = simulate([cfg], seeds, platform=plat); w = time.perf_counter() - t
    print(f"platform={plat}: wall {w:.2f} s, compile {r.timing['compile_s']:.2f} s, run {r.timing['run_s']:.2f} s")
