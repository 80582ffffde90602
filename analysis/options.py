"""docs/options.md: every option's declaration as a table (``python -m analysis.options``)."""

from __future__ import annotations

from pathlib import Path

from pmlum_jax.loop import option_tables

PAGE_HEAD = """# Options

Every option of `pmlum_jax`, as declared once in the code (`pmlum_jax/params.py` for the
controller, the stage modules `plant.py`, `actuator.py`, `sensor.py`, `estimator.py`,
`perturbation.py` and `loop.py` for the uncertainties): its key in a sweep file's `[base]`
and its axes, its flag on `pmlum simulate`, its keyword of `make_scenario`, its unit, default
and accepted values. This page is written by `python -m analysis.options`; a test checks it.

The loop runs sensor -> estimator -> controller -> actuator -> plant. Every uncertainty is
off by default, and with every one off a run is today's ideal continuous loop, bit for bit.
With `control_period > 0` the controller runs every control period on the measured state and
its torque is held between updates (zero-order hold); the sensor's and estimator's options,
the lag and the torque noise act at updates and need it. A per-joint option takes one value or
one per joint (`_i`: joint i, from 1; the passive joint is the last); `tau_max` one per active
joint. Noise and pulses are drawn from each row's own key and the step count: a row replays
bit for bit alone, in any batch or chunking.

"""


def page() -> str:
    return PAGE_HEAD + option_tables() + "\n"


if __name__ == "__main__":
    path = Path(__file__).resolve().parent.parent / "docs" / "options.md"
    path.write_text(page())
    print(f"wrote {path}")
