"""Every controller parameter is declared once (params.CONTROL) and accepted, validated and
rejected alike by the Python API, a sweep file and the command line."""

import math

import numpy as np
import pytest

from pmlum_jax.cli import main
from pmlum_jax.errors import UserError
from pmlum_jax.params import CONTROL, option_table
from pmlum_jax.simulation import control_params
from pmlum_jax.sweep import load_definition


def _good(p):
    if p.kind == "switch":
        return not p.default
    if p.lo is not None and p.hi is not None:
        return (p.lo + p.hi) / 2
    return (p.lo if p.lo is not None else 0.0) + 0.5


def _bad(p):
    """A value outside the declared range (None for switches, which take any truth value)."""
    if p.kind == "switch":
        return None
    if p.hi is not None:
        return p.hi + 1.0
    return p.lo - 1.0 if p.lo is not None else math.nan


def _sweep(tmp_path, key, value, as_axis=False):
    f = tmp_path / "s.toml"
    v = str(value).lower() if isinstance(value, bool) else repr(float(value))
    table = f"[axes.{key}]\nvalues = [{v}]\n" if as_axis else f"[base]\n{key} = {v}\n"
    f.write_text(f'preset = "AAP1"\n[run]\nt_final = 1.0\n{table}')
    return load_definition(f)


def _cli(capsys, p, value):
    flag = p.flag if p.kind != "switch" else (p.flag if value else "--no-" + p.flag[2:])
    argv = ["simulate", "--t-final", "0.01", "--dt", "0.01", "--out", "/proc/forbidden"]
    argv += [flag] if p.kind == "switch" else [flag, repr(float(value))]
    rc = main(argv)
    return rc, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize("p", CONTROL, ids=[p.name for p in CONTROL])
def test_each_declaration_is_accepted_and_rejected_alike(p, tmp_path, capsys):
    good, bad = _good(p), _bad(p)
    cp = control_params(2, **{p.name: good})  # Python API
    assert np.allclose(np.asarray(getattr(cp, p.name)), float(good))
    assert float(
        np.ravel(_sweep(tmp_path, p.name, good).base_scenario("AAP1", "A", "paper")[0].ctrl._asdict()[p.name])[0]
    ) == pytest.approx(float(good))  # sweep [base]
    if p.kind != "gains":
        assert len(_sweep(tmp_path, p.name, good, as_axis=True).rows) == 1  # sweep axis
    rc, err = _cli(capsys, p, good)  # CLI: accepted, then stopped by the unwritable --out only
    assert rc == 2 and "'--out'" in err[0], err
    if bad is None:
        return
    with pytest.raises(UserError) as api:
        control_params(2, **{p.name: bad})
    msg = str(api.value)
    assert msg.startswith(f"'{p.name}' must be {p.accepted()}")
    with pytest.raises(UserError) as base:
        _sweep(tmp_path, p.name, bad)
    assert msg in str(base.value)
    if p.kind != "gains":
        with pytest.raises(UserError) as axis:
            _sweep(tmp_path, p.name, bad, as_axis=True)
        assert f"'axes.{p.name}' must be {p.accepted()}" in str(axis.value)
    rc, err = _cli(capsys, p, bad)
    assert rc == 2 and len(err) == 1 and msg in err[0], err


def test_the_option_table_lists_every_declaration():
    table = option_table()
    assert all(f"| `{p.name}` |" in table for p in CONTROL)
