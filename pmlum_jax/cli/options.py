"""Command-line flags of the controller parameters and the uncertainties, derived from their
declarations (:data:`pmlum_jax.params.CONTROL`, :data:`pmlum_jax.loop.HARDWARE`)."""

from __future__ import annotations

import argparse

from ..errors import UserError
from ..loop import HARDWARE
from ..params import CONTROL, PROFILES


def floats(s: str):
    """'0.7 0.6, 0.8' -> [0.7, 0.6, 0.8]; a one-line error naming the text otherwise."""
    try:
        return [float(x) for x in s.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by spaces or commas, got {s!r}") from None


def _fmt(v):
    return ("on" if v else "off") if isinstance(v, bool) else f"{v:g}"


def add_control_options(p: argparse.ArgumentParser, skip=(), hardware=False):
    """``--profile`` and one flag per controller parameter (default: the profile's value),
    and with ``hardware`` one per uncertainty (default: off; docs/options.md).

    Gains take one value or one per active link, per-joint options one or one per joint;
    switches are ``--x`` / ``--no-x``. ``--eta 'eta1 eta2'`` is kept as a shorthand for
    ``--eta1``, ``--eta2``.
    """
    p.add_argument(
        "--profile",
        choices=PROFILES,
        default=None,
        help="paper (the literal method, default) or robust (every remedy on); flags below override its values",
    )
    for prm in CONTROL + (HARDWARE if hardware else ()):
        if prm.name in skip:
            continue
        unit = f" [{prm.unit}]" if prm.unit else ""
        if prm in HARDWARE:
            text = f"{prm.doc}{unit}; default {_fmt(prm.default)}"
        else:
            text = f"{prm.doc}{unit}; paper {_fmt(prm.default)}, robust {_fmt(prm.value('robust'))}"
        if prm.kind == "switch":
            p.add_argument(prm.flag, dest=prm.name, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            p.add_argument(
                prm.flag,
                dest=prm.name,
                type=floats if prm.per_joint else float,
                default=None,
                help=text.replace("%", "%%"),
            )
    if "eta1" not in skip:
        p.add_argument("--eta", type=floats, help="shorthand for '--eta1 X --eta2 Y': 'X Y'")


def control_from_args(a, skip=()) -> dict:
    """The controller parameters and uncertainties given on the command line (``None`` = not given)."""
    given = {prm.name: getattr(a, prm.name, None) for prm in CONTROL + HARDWARE if prm.name not in skip}
    eta = getattr(a, "eta", None) if "eta1" not in skip else None
    if eta is not None:
        if len(eta) != 2:
            raise UserError(f"'--eta' takes two values 'eta1 eta2', got {len(eta)}")
        for name, value in zip(("eta1", "eta2"), eta):
            given[name] = value if given[name] is None else given[name]
    return {k: v for k, v in given.items() if v is not None}


def horizon_steps(t_final, dt, t_flag="--t-final", dt_flag="--dt") -> int:
    """The step count of a horizon given by two flags, checked as a sweep's ``t_final`` and
    ``dt`` are (:func:`~pmlum_jax.sweep.definition.bounded_steps`), the message naming the flags."""
    from ..sweep.definition import bounded_steps

    try:
        return bounded_steps(t_final, dt)
    except UserError as e:
        raise UserError(str(e).replace("'t_final'", f"'{t_flag}'").replace("'dt'", f"'{dt_flag}'")) from None
