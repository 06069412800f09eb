"""The simulated test bench on top of the core: pybullet scenes, the simulated robot and cameras (speaking
the same keys as real ones), IRM computation, oracle, baselines, datagen, and the studies that score the
core against the simulator's truth (``vbm-eval``). Needs the ``sim`` extra (pybullet, CPython <= 3.11)."""

import importlib.util

if importlib.util.find_spec("pybullet") is None:
    raise ModuleNotFoundError(
        "vbm.sim needs pybullet, which is not installed: pip install 'vbm-stack[sim]' (CPython <= 3.11)",
        name="pybullet",
    )
