"""Hash of the compiled kernel program (issue 13: "with the Welch spectra off the kernel's
program is unchanged"), without source locations, so that two checkouts can be compared.

    python benchmarks/kernel_program_hash.py
    git archive REV | tar -x -C /tmp/old && PYTHONPATH=/tmp/old python benchmarks/kernel_program_hash.py

Prints one line per path (all seeds at once; tiles of 16) with the SHA-256 of the optimised
HLO text of ``jaxfid.kernel.rollout.rollout`` for configuration 1 (12 s, 64 seeds, one
device), metadata and source-location tables removed.  Equal hashes: the same program.
"""

import hashlib
import re

import numpy as np

from jaxfid.runtime import configure

configure(devices=1)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jaxfid  # noqa: E402
from jaxfid.config import METRIC_OMEGA, table3_config  # noqa: E402
from jaxfid.discrete import prepare  # noqa: E402
from jaxfid.kernel.rollout import kernel_static, rollout, seed_keys, shared_inputs  # noqa: E402


def main():
    prob = prepare((table3_config("1", duration=12.0),))
    sys_ = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64) if np.asarray(a).dtype.kind == "f"
                                  else jnp.asarray(a), prob.system)
    inp = shared_inputs(prob.commands, 0.005, prob.layout.period, jnp.float64)
    keys = seed_keys(np.arange(64), prob.layout.hold_channels)[None]
    for tile in (None, 16):
        st = kernel_static(prob.layout, prob.system, omega=METRIC_OMEGA, dt=0.005, bound=1e4, clip=2.0, tile=tile)
        txt = rollout.lower(st, sys_, keys, inp, jnp.zeros(1, jnp.int32)).compile().as_text()
        txt = re.sub(r", metadata=\{[^}]*\}", "", txt)
        txt = "\n".join(ln for ln in txt.splitlines() if "file_name_id" not in ln and ".py\"" not in ln)
        print(f"tile={tile}: {hashlib.sha256(txt.encode()).hexdigest()}  ({jaxfid.__file__})")


if __name__ == "__main__":
    main()
