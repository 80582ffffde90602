"""``python -m pmlum_jax.cli``: the same as the ``pmlum`` console script."""

import sys

from . import main

sys.exit(main())
