"""The studies that score the core against the simulator's truth: every one a ``vbm-eval`` subcommand."""
