"""``vbm-eval``: one command-line entry point for the studies that score the core against the simulator.

The simulator's own commands (``vbm.sim.studies.tables.eval_app``: baselines, oracle) plus one module per study, each
with ``register(app)``. Each keeps its heavy imports inside the command functions so ``vbm-eval --help``
stays fast.
"""

from __future__ import annotations

import importlib

from vbm.sim.studies.tables import eval_app as app

STUDIES = (
    "vbm.sim.studies.mapping",  # vbm-eval mapping
    "vbm.sim.studies.stage1",  # vbm-eval stage1, stage1-samples
    "vbm.sim.studies.plan",  # vbm-eval plan, stage2-curve
    "vbm.sim.studies.faults_cmd",  # vbm-eval faults
    "vbm.sim.studies.live",  # vbm-eval live
    "vbm.sim.studies.nav2",  # vbm-eval nav2
    "vbm.sim.studies.checks",  # vbm-eval checks
    "vbm.sim.studies.corruption",  # vbm-eval corruption
)

for _name in STUDIES:
    importlib.import_module(_name).register(app)


def main() -> None:
    from vbm.common.cli import run_app

    run_app(app, "vbm-eval")


if __name__ == "__main__":
    main()
