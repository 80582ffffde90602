"""What sweeps cost on this machine, kept for ``pmlum sweep --dry-run``.

Every local sweep records, per compiled shape (link count, padded chunk size, steps, dt,
precision, model error, profiles, devices), the seconds it spent compiling (tracing, lowering
and XLA's compile or its load from the compilation cache, from JAX's monitoring events) and
the seconds per step of one chunk, host work included. A dry run reads the record of each of
its shapes and needs no compile; a shape without one is calibrated (and recorded) instead.

The records are one JSON file beside the compilation cache of :mod:`pmlum_jax.host`:
``$XDG_CACHE_HOME/pmlum_jax/sweep_timings.json`` (default ``~/.cache``);
``PMLUM_JAX_TIMINGS`` names another file, ``0`` turns the records off.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

ENV = "PMLUM_JAX_TIMINGS"
COMPILE_EVENTS = "/jax/core/compile/"  # JAX's trace, lowering and backend-compile durations


def path() -> Path | None:
    """The records' file, or ``None`` when ``PMLUM_JAX_TIMINGS=0``."""
    where = os.environ.get(ENV, "")
    if where == "0":
        return None
    if where:
        return Path(where)
    home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(home) / "pmlum_jax" / "sweep_timings.json"


def shape_key(d, links: int, size: int) -> str:
    """The record key of a sweep's compiled shape: what its compile and step time depend on."""
    import jax

    devices = jax.devices()
    profiles = sorted(set(d.axes["profile"].values)) if "profile" in d.axes else [d.base.get("profile", "paper")]
    model_error = any(k.startswith("model_error") for k in d.axes)
    return (
        f"{devices[0].platform}x{len(devices)}|links {links}|rows {size}|steps {d.run.n_steps}|dt {d.run.dt:g}"
        f"|{'float32' if d.run.float32 else 'float64'}|model_error {model_error}|{'+'.join(profiles)}"
    )


def read(key: str) -> dict | None:
    """The record of ``key``, or ``None``."""
    p = path()
    try:
        return json.loads(p.read_text()).get(key) if p is not None else None
    except (OSError, ValueError, AttributeError):
        return None


def write(records: dict) -> None:
    """Add or replace records (``{key: record}``); a file that cannot be written is skipped."""
    p = path()
    if p is None or not records:
        return
    try:
        try:
            old = json.loads(p.read_text())
            old = old if isinstance(old, dict) else {}
        except (OSError, ValueError):
            old = {}
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
        tmp.write_text(json.dumps(old | {k: dict(v, when=stamp) for k, v in records.items()}, indent=1))
        os.replace(tmp, p)
    except OSError:
        pass


class CompileClock:
    """Seconds JAX spends compiling while this context is open (``.seconds``)."""

    def __init__(self):
        self.seconds = 0.0

    def _listen(self, event, duration, **_):
        if event.startswith(COMPILE_EVENTS):
            self.seconds += duration

    def __enter__(self):
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc):
        import jax.monitoring

        jax.monitoring.unregister_event_duration_listener(self._listen)
        return False
