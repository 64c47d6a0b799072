"""How much of each hold the paper's table ignores: its settling start, in seconds.

A module of its own, without numpy, so the command line (`ground-station`, whose `cmd` starts many
times per demo) can print the default it does not otherwise need metrics.py for."""

DEFAULT_WINDOW_S = 1.0
