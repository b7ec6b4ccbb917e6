"""Command-line entry points: ``python -m experiments.<name> --help``.

Each module parses its options and calls the library. The package's heavy imports (JAX and everything built on
it, open3d, matplotlib, grain, POT / ott-jax in the solver benchmarks) are made inside the functions that use
them: importing JAX alone costs seconds, and ``--help`` or a mistyped option must answer at once (about 0.25 s,
checked by the command tests). Light imports (the standard library, argparse helpers in ``experiments.common``)
stay at the top.
"""
