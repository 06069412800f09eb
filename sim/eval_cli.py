"""``vbm-eval``: one command-line entry point for the studies that score the core against the simulator.

The simulator's own commands (``vbm.sim.cli.eval_app``: baselines, oracle) plus one module per study, each
with ``register(app)``. Each keeps its heavy imports inside the command functions so ``vbm-eval --help``
stays fast.
"""

from __future__ import annotations

import importlib

from vbm.sim.cli import eval_app as app

STUDIES = (
    "vbm.sim.study_mapping",  # vbm-eval mapping
    "vbm.sim.study_stage1",  # vbm-eval stage1, stage1-samples
    "vbm.sim.study_plan",  # vbm-eval plan, stage2-curve
    "vbm.sim.study_faults",  # vbm-eval faults
    "vbm.sim.study_live",  # vbm-eval live
)

for _name in STUDIES:
    importlib.import_module(_name).register(app)


def main() -> None:
    from vbm.mapping.cli_common import run_app

    run_app(app, "vbm-eval")


if __name__ == "__main__":
    main()
