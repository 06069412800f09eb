"""``vbm-eval``: one command-line entry point for every evaluation.

Subcommands come from the packages that own them: the simulator's (``sim.cli.eval_app``: baselines,
oracle) plus, where present, ``mapping.cli.register(app)`` and ``policy.cli.register(app)``. Each of those
modules keeps its heavy imports inside the command functions so ``vbm-eval --help`` stays fast.
"""

from __future__ import annotations

import importlib

from vbm.sim.cli import eval_app as app

PLUGINS = ("vbm.mapping.cli", "vbm.policy.cli", "vbm.policy.stage2_cli")


def _register() -> None:
    for name in PLUGINS:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # that stage has not landed (yet)
                continue
            raise
        mod.register(app)


_register()


def main() -> None:
    app(prog_name="vbm-eval")
