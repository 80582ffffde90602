"""pmlum_jax: JAX batch simulation of the two-stage control of planar AmP arms.

Importing it enables float64 (``jax_enable_x64``), caps XLA's CPU instruction set at AVX and
splits the host CPU into one device per core, for bitwise-reproducible rows and sharded
batches: see :mod:`pmlum_jax.host` for why, :func:`host_settings` for what was applied and
the environment variables that opt out. Pass ``dtype=jnp.float32`` to :func:`make_scenario`
for single precision.
"""

from .host import apply_on_import as _apply_on_import
from .host import host_settings as host_settings

_apply_on_import()  # the ISA cap, one device per core, x64: see pmlum_jax/host.py (opt-outs there)

from .cases import paper_case as paper_case
from .controllers import s_a as s_a
from .controllers import s_b as s_b
from .controllers import steering_amplitude as steering_amplitude
from .controllers import steering_period as steering_period
from .ik import solve_ik as solve_ik
from .model import Arm as Arm
from .model import bias_forces as bias_forces
from .model import endpoint as endpoint
from .model import forward_dynamics as forward_dynamics
from .model import kinetic_energy as kinetic_energy
from .model import mass_matrix as mass_matrix
from .model import preset as preset
from .model import pvp_params as pvp_params
from .params import ControlParams as ControlParams
from .simulation import Scenario as Scenario
from .simulation import make_scenario as make_scenario
from .simulation import rollout as rollout
from .simulation import rollout_batch as rollout_batch
from .simulation import simulate as simulate

__version__ = "0.1.0"
