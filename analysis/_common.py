"""Helpers shared by the study scripts: arguments, output folder, machine description, tables."""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
SWEEPS = ROOT / "sweeps"
RESULTS = ROOT / "results"  # sweep folders of the full runs (git-ignored; a re-run resumes)


def parser(doc: str) -> argparse.ArgumentParser:
    """The command line every study takes: ``--quick`` and ``--out``."""
    p = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help="small grid, few rows, short horizon: a smoke test of seconds (numbers mean nothing)",
    )
    p.add_argument("--out", help="folder for the page, tables and figures (default: docs/ of the repository)")
    return p


def out_dir(a) -> Path:
    out = Path(a.out) if a.out else DOCS
    out.mkdir(parents=True, exist_ok=True)
    return out


def work_dir(a, out: Path, name: str) -> Path | None:
    """Where a study keeps its sweep folders: ``results/analysis/NAME`` for the full run (so a
    re-run resumes), a folder under ``--out`` for an explicit ``--out``; ``None`` (in memory)
    with ``--quick`` and no ``--out``."""
    if a.out:
        return out / "_work" / name
    if a.quick:
        return None
    return RESULTS / "analysis" / name


def cpu() -> dict:
    """The machine: CPU model (``lscpu`` Model name), cores, the vector-ISA flags, OS, JAX."""
    model, flags = platform.processor() or "unknown", ""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        m = re.search(r"^Model name:\s*(.+)$", out, re.M)
        model = m.group(1).strip() if m else model
        f = re.search(r"^Flags:\s*(.+)$", out, re.M)
        flags = f.group(1) if f else ""
    except (OSError, subprocess.CalledProcessError):
        pass
    keep = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512dq", "avx512vl", "avx512_bf16", "amx_tile")
    have = [k for k in keep if re.search(rf"\b{k}\b", flags)]
    import jax

    from pmlum_jax import host_settings

    return dict(
        model=model,
        cores=os.cpu_count(),
        isa=" ".join(have) or "unknown",
        system=f"{platform.system()} {platform.release()}",
        python=platform.python_version(),
        jax=jax.__version__,
        devices=len(jax.devices()),
        host_settings=host_settings(),
    )


def machine_line(c: dict | None = None) -> str:
    c = c or cpu()
    return (
        f"{c['model']}, {c['cores']} cores (ISA flags: {c['isa']}), {c['devices']} XLA host device(s), "
        f"JAX {c['jax']}, Python {c['python']}"
    )


def md(df: pd.DataFrame, floatfmt=".3g") -> str:
    """A DataFrame as a Markdown table, NaN shown as n/a, integer columns as integers."""
    df = df.assign(**{c: df[c].astype(str) for c in df.columns if pd.api.types.is_integer_dtype(df[c])})
    return df.to_markdown(index=False, floatfmt=floatfmt).replace(" nan ", " n/a ")


def fmt(x, digits=3) -> str:
    """A number in ``digits`` significant digits ('n/a' for NaN)."""
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return "n/a"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    s = format(float(x), f"#.{digits}g")
    return s.rstrip("0").rstrip(".") if "e" not in s else s


def pct(k, n) -> str:
    return "n/a" if not n else f"{100 * k / n:.1f} %"


class Timer:
    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0


def footer(script: str, quick: bool, seconds: float) -> list[str]:
    return [
        "",
        "---",
        "",
        f"Written by `python -m analysis.{script}{' --quick' if quick else ''}` in {seconds:.0f} s on "
        f"{machine_line()}." + (" **Quick mode: a smoke test; the numbers mean nothing.**" if quick else ""),
        "",
    ]


def save(fig, path: Path, dpi=110):
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def splice(page: str, marks: tuple, section: str, anchor: str | None = None) -> str:
    """``page`` with the ``section`` between ``marks`` (its first and last line) replaced in
    place, else inserted before the line ``anchor`` (when the page has it), else appended."""
    if marks[0] in page:
        head, rest = page.split(marks[0], 1)
        return head + section + rest.split(marks[1], 1)[1]
    if anchor is not None and anchor in page:
        head, rest = page.split(anchor, 1)
        return head + section + "\n\n" + anchor + rest
    return page.rstrip("\n") + "\n\n" + section + "\n"


def time_in_turns(definitions: dict, rows: int, steps: int, rounds: int) -> dict:
    """``{label: (first call s, [rate of each round])}`` for each sweep definition of
    ``definitions`` (label -> anything :func:`pmlum_jax.sweep.load_definition` takes): its first
    ``rows`` rows as one ``rollout_batch`` of ``steps`` steps, called once (compile included),
    then timed in turns over ``rounds`` rounds, so that a change of load hits all alike; rates
    in trajectory-steps per second."""
    import time

    import jax

    from pmlum_jax.simulation import rollout_batch
    from pmlum_jax.sweep import load_definition, rows_scenario

    calls = {}
    for label, raw in definitions.items():
        d = load_definition(raw)
        scn, n = rows_scenario(d, d.rows.iloc[:rows])
        t = time.perf_counter()
        jax.block_until_ready(rollout_batch(scn, steps))
        calls[label] = (scn, n, time.perf_counter() - t)
    rates = {label: [] for label in calls}
    for _ in range(rounds):
        for label, (scn, n, _) in calls.items():
            t = time.perf_counter()
            jax.block_until_ready(rollout_batch(scn, steps))
            rates[label].append(n * steps / (time.perf_counter() - t))
    return {label: (calls[label][2], rates[label]) for label in calls}
