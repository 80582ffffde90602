"""The keys of a sweep file that both its checks (:mod:`.definition`) and its rows
(:mod:`.rows`) need. They live here because definition.py imports rows.py: the sweep
package's imports run one way (``run`` -> ``definition`` -> ``rows`` -> ``keys``)."""

from ..model import PRESETS
from ..params import CONTROL, PROFILES

PARAM_KEYS = ("profile",) + tuple(p.name for p in CONTROL)  # the keys of a parameter file's [base]
CATEGORICAL = {"preset": tuple(PRESETS), "case": ("A", "B", "C"), "profile": PROFILES}
ARM_FIELDS = ("m", "L", "l", "J")
SWITCH_NAMES = tuple(p.name for p in CONTROL if p.kind == "switch")
