"""pmlum_jax: JAX batch simulation of the two-stage control of planar AmP arms.

Float64 is enabled on import (``jax_enable_x64``); pass ``dtype=jnp.float32`` to
:func:`make_scenario` for single precision.
"""

import os as _os
import platform as _platform

# Vector and scalar CPU code must round alike, so that a row gives the same bits whatever
# the batch size, device count or executor it runs in. XLA's AVX2 code contracts a*b+c into
# FMAs differently in vector loops and their scalar remainders; capping the ISA at AVX (no
# FMA) makes them agree and measured faster here. Both flags take effect only if JAX has not
# yet initialised its CPU backend when pmlum_jax is imported.
# The host CPU is also split into one XLA device per core, so that sweeps shard their chunks
# across the cores (XLA runs one device's elementwise loops on one thread).
_flags = _os.environ.get("XLA_FLAGS", "")
if _platform.machine().lower() in ("x86_64", "amd64") and "xla_cpu_max_isa" not in _flags:
    _flags += " --xla_cpu_max_isa=AVX"
if "xla_force_host_platform_device_count" not in _flags:
    _flags += f" --xla_force_host_platform_device_count={_os.cpu_count() or 1}"
_os.environ["XLA_FLAGS"] = _flags.strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from .cases import paper_case as paper_case  # noqa: E402
from .params import ControlParams as ControlParams  # noqa: E402
from .controllers import s_a as s_a  # noqa: E402
from .controllers import s_b as s_b  # noqa: E402
from .controllers import steering_amplitude as steering_amplitude  # noqa: E402
from .controllers import steering_period as steering_period  # noqa: E402
from .ik import solve_ik as solve_ik  # noqa: E402
from .model import Arm as Arm  # noqa: E402
from .model import bias_forces as bias_forces  # noqa: E402
from .model import endpoint as endpoint  # noqa: E402
from .model import forward_dynamics as forward_dynamics  # noqa: E402
from .model import kinetic_energy as kinetic_energy  # noqa: E402
from .model import mass_matrix as mass_matrix  # noqa: E402
from .model import preset as preset  # noqa: E402
from .model import pvp_params as pvp_params  # noqa: E402
from .simulation import Scenario as Scenario  # noqa: E402
from .simulation import make_scenario as make_scenario  # noqa: E402
from .simulation import rollout as rollout  # noqa: E402
from .simulation import rollout_batch as rollout_batch  # noqa: E402
from .simulation import simulate as simulate  # noqa: E402

__version__ = "0.1.0"

