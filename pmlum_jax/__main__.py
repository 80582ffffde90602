"""``python -m pmlum_jax``: the same as the ``pmlum`` console script.

An entry point like the console script, not a library module: the one file outside
``pmlum_jax/cli/`` that imports the CLI (``tests/test_imports.py`` allows it).
"""

import sys

from .cli import main

sys.exit(main())
