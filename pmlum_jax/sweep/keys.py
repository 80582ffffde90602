"""The keys of a sweep file that both its checks (:mod:`.definition`) and its rows
(:mod:`.rows`) need. They live here because definition.py imports rows.py: the sweep
package's imports run one way (``run`` -> ``definition`` -> ``rows`` -> ``keys``)."""

from ..loop import HARDWARE
from ..model import PRESETS
from ..params import CONTROL, PROFILES

PARAM_KEYS = ("profile",) + tuple(p.name for p in CONTROL)  # the keys of a parameter file's [base]
CATEGORICAL = {"preset": tuple(PRESETS), "case": ("A", "B", "C"), "profile": PROFILES}
ARM_FIELDS = ("m", "L", "l", "J")
SWITCH_NAMES = tuple(p.name for p in CONTROL if p.kind == "switch")
HW_KEYS = tuple(p.name for p in HARDWARE)  # the uncertainties (pmlum_jax.loop)


def hw_option(axis: str):
    """The uncertainty an axis sets (``viscous_3`` -> ``viscous``), or None."""
    name, _, idx = axis.rpartition("_")
    if axis in HW_KEYS:
        return axis
    return name if name in HW_KEYS and idx.isdigit() and HARDWARE[HW_KEYS.index(name)].per_joint else None
