"""XLA's own count of the compiled kernel (``Compiled.cost_analysis`` and
``memory_analysis``): flops, bytes accessed, temporaries and arguments of the rollout of
Table 3 configuration 1 (60 s, 64 seeds, one device), without and with the Welch spectra.
Deterministic, so it compares two trees where a wall-clock A/B on a loaded machine cannot:

    for t in /tmp/old_main .; do PYTHONPATH=$t python benchmarks/kernel_cost.py; done

(the jaxfid imported is printed: check it is the tree's).  Ends with one JSON line.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np


def main():
    from jaxfid.runtime import configure

    configure(devices=1)
    import jaxfid
    from jaxfid.config import METRIC_OMEGA, table3_config
    from jaxfid.discrete import prepare
    from jaxfid.kernel import rollout as ro
    from jaxfid.studies import engine as eng

    cfg = table3_config("1")
    prob = prepare([cfg])
    sys_ = jax.tree_util.tree_map(jnp.asarray, prob.system)
    keys = ro.seed_keys(np.arange(64), prob.layout.hold_channels)[None]
    inp = ro.shared_inputs(prob.commands, cfg.dt, prob.layout.period)
    out = {"jaxfid": jaxfid.__file__}
    for w in (False, True):
        st = ro.kernel_static(prob.layout, prob.system, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip,
                              welch=eng.kernel_welch(eng.welch_options(True), cfg) if w else None)
        c = ro.rollout.lower(st, sys_, keys, inp).compile()
        ca = c.cost_analysis()
        ca = ca[0] if isinstance(ca, list) else ca
        m = c.memory_analysis()
        row = {"flops": ca.get("flops"), "bytes_accessed": ca.get("bytes accessed"),
               "temp_bytes": m.temp_size_in_bytes, "argument_bytes": m.argument_size_in_bytes}
        print(f"{'welch' if w else 'plain'}: " + ", ".join(f"{k} {v:.4g}" for k, v in row.items()))
        out["welch" if w else "plain"] = row
    print(json.dumps(out))


if __name__ == "__main__":
    main()
