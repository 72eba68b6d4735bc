"""Reproduce the paper's numerical example (Pauli et al., L4DC 2021, section 4).

Runs Thm 1, Thm 2 (d = 0.345 and optimised d), Thm 3 (paper and sound sectors) on the
shipped default network and the reference-governor scenario (request r = -1), prints the
table and writes ``figure.png`` and ``results.json``. The same as ``nntrack reproduce``.

    python examples/reproduce_paper.py [OUT_DIR] [STEPS]
"""

import sys

from gym_nntrack.paper.reproduce import format_table, reproduce

out = sys.argv[1] if len(sys.argv) > 1 else "out"
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 750
results = reproduce(out, steps=steps)
print(format_table(results["table"]))
print("governor:", {k: results["governor"][k] for k in ("final_reference", "final_offset", "max_level")})
print("no governor diverged:", results["no_governor"].get("diverged"))
print(f"figure and results.json in {out}/")
