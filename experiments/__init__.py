"""Command-line entry points: ``python -m experiments.<name> --help``.

Each module parses its options and calls the library. Importing JAX alone takes seconds, and ``--help`` or a
mistyped option must answer at once, so every module here (``common.py`` included) follows one import rule:

* ``import`` at the top only the standard library, other modules of ``experiments``, and the light modules of
  the package that the parsers need: ``gmonet_jax.config``, ``.errors``, ``.paths``, ``.pretrained``,
  ``.arguments``, ``.common`` and ``gmonet_jax.data.synthetic.config`` (the standard library only, at most);
* bind every other module (numpy, JAX and all that is built on it, open3d, matplotlib, ...) at the top with
  :func:`experiments.common.lazy` - ``np = lazy("numpy")`` - and use it as ``np.asarray(...)``: it is imported
  when the command first reads one of its attributes, after the options are parsed;
* an ``import`` inside a function is an optional dependency probed in a ``try`` (POT, ott-jax): there, the
  import failing is the answer.

``tests/experiments/test_imports.py`` checks the rule: importing a command, or asking for its ``--help``,
loads none of the heavy modules.
"""
