import os
import tempfile
from pathlib import Path

import jax
import pytest

# the sweeps of the tests record their timings apart from the user's (pmlum_jax/sweep/timing.py)
os.environ.setdefault(
    "PMLUM_JAX_TIMINGS", str(Path(tempfile.gettempdir()) / f"pmlum_jax-test-timings-{os.getuid()}.json")
)

jax.config.update("jax_enable_x64", True)

import pmlum_jax as pj  # noqa: E402


@pytest.fixture(scope="session")
def aap1():
    return pj.preset("AAP1")


def random_arm(rng, n):
    m = rng.uniform(0.3, 3.0, n)
    L = rng.uniform(0.2, 1.0, n)
    l = L * rng.uniform(0.1, 0.9, n)
    J = m * L**2 / 12 * rng.uniform(0.5, 1.5, n)
    return pj.Arm(m=m, L=L, l=l, J=J)
