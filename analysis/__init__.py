"""The studies of this project, one script each, run from the repository root.

``python -m analysis.NAME [--quick] [--out DIR]`` runs a study through the library's public
functions and writes its Markdown page, tables and figures into ``docs/`` (or ``DIR``):

* :mod:`analysis.paper_cases`: the paper's 12 cases, ``paper`` and ``robust`` profiles
  (``docs/paper_cases.md``);
* :mod:`analysis.monte_carlo`: the Monte Carlo sweeps ``sweeps/mc_aap1.toml`` and
  ``sweeps/mc_aap1_robust.toml`` and their reports (``docs/monte_carlo.md``);
* :mod:`analysis.roa`: where the steering converges, and the one-cycle map (``docs/roa.md``);
* :mod:`analysis.tuning`: the gain tuning against the paper's gains and a grid
  (``docs/tuning.md``);
* :mod:`analysis.bench`: throughput against NumPy and SciPy baselines
  (``docs/performance.md``).

``--quick`` shrinks every grid, row count and horizon to a smoke test of a few seconds
(``tests/test_analysis.py`` runs it); its numbers mean nothing.
"""
