"""The process-wide settings ``import pmlum_jax`` applies, in one visible place, with opt-outs.

- ``XLA_FLAGS += --xla_cpu_max_isa=AVX`` (x86 only): vector and scalar CPU code then round
  alike (XLA's AVX2 code contracts ``a*b+c`` into FMAs differently in vector loops and their
  scalar remainders), so a row gives the same bits whatever the batch size, device count or
  executor; the steering cycles amplify last-bit differences into different trajectories.
- ``XLA_FLAGS += --xla_cpu_copy_insertion_use_region_analysis=true``: XLA on CPU then leaves
  out the copies it otherwise puts into every branch that hands a value through a
  conditional, as the fusion barriers of :func:`pmlum_jax.simulation.materialize` do (the
  batched step's copies went from 184 to 48, and it ran 1.07-1.10 x, the same bits;
  docs/performance.md; GPUs do this by default).
- ``XLA_FLAGS += --xla_force_host_platform_device_count=<cores>``: one XLA CPU device per core,
  so batches shard across the cores (XLA runs one device's elementwise loops on one thread).
- ``XLA_FLAGS += --xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=10^15``:
  XLA on CPU then compiles a whole ``while`` loop (a rollout's ``scan``) as one function
  instead of dispatching each kernel of its body on its own (about 60 ns each, a hundred or
  more per step). One 150 s run at dt 1 ms took 0.06 s instead of 1.4 s, with the same bits;
  at batch 4096 alternating runs gave +25 %, the full bench runs anywhere from -8 % to +25 %
  (docs/performance.md). Loops holding a scatter, sort or custom call are not
  eligible, so the engine uses none. Other backends ignore the option
  (XLA passes options named ``xla_*`` to no LLVM).
- ``jax_enable_x64 = True``: float64 by default, for the physics.
- ``jax_compilation_cache_dir = ~/.cache/pmlum_jax/xla`` (``$XDG_CACHE_HOME`` if set), unless
  a cache is configured already: XLA's compiled rollouts are kept on disk, so the next process
  that runs the same shapes loads one (about 0.3 s) instead of compiling it (about 4 s).
  ``jax_compilation_cache_max_size = 1 GiB`` (:data:`CACHE_MAX_BYTES`) unless set already
  (e.g. ``JAX_COMPILATION_CACHE_MAX_SIZE``): JAX then evicts the least recently used entries
  (a rollout's is 0.3-3 MB). JAX's eviction needs the ``filelock`` package, a dependency;
  without it the cache is left unbounded, as JAX would refuse to use it at all. Entries an
  unbounded cache wrote get the access-time files the eviction reads.

The flags take effect only if JAX's CPU backend is not yet initialised when pmlum_jax is
imported, and never override a flag already in ``XLA_FLAGS``. Opt out before the import with
``PMLUM_JAX_XLA_FLAGS=0`` (leave XLA_FLAGS alone), ``PMLUM_JAX_X64=0`` (leave x64 alone) and
``PMLUM_JAX_CACHE=0`` (no compilation cache; any other value: the cache folder).
:func:`host_settings` says what was applied.
"""

from __future__ import annotations

import importlib.util
import os
import platform
from pathlib import Path

_APPLIED: dict = {}
SMALL_LOOP_BYTES = 10**15  # no rollout is that large: every eligible loop is compiled whole
CACHE_MAX_BYTES = 2**30


def apply_on_import() -> None:
    """Apply the settings above (called once, by ``pmlum_jax/__init__.py``)."""
    added = []
    if os.environ.get("PMLUM_JAX_XLA_FLAGS", "1") != "0":
        flags = os.environ.get("XLA_FLAGS", "")
        if platform.machine().lower() in ("x86_64", "amd64") and "xla_cpu_max_isa" not in flags:
            added.append("--xla_cpu_max_isa=AVX")
        if "xla_cpu_copy_insertion_use_region_analysis" not in flags:
            added.append("--xla_cpu_copy_insertion_use_region_analysis=true")
        if "xla_backend_extra_options" not in flags:
            added.append(f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}")
        if "xla_force_host_platform_device_count" not in flags:
            added.append(f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")
        os.environ["XLA_FLAGS"] = " ".join([flags.strip()] + added).strip()
    import jax

    x64 = os.environ.get("PMLUM_JAX_X64", "1") != "0"
    if x64:
        jax.config.update("jax_enable_x64", True)
    cache = os.environ.get("PMLUM_JAX_CACHE", "1")
    if cache != "0" and not jax.config.jax_compilation_cache_dir:
        home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        folder = os.path.join(home, "pmlum_jax", "xla") if cache == "1" else cache
        jax.config.update("jax_compilation_cache_dir", folder)
        unset = jax.config.jax_compilation_cache_max_size == -1 and "JAX_COMPILATION_CACHE_MAX_SIZE" not in os.environ
        if unset and importlib.util.find_spec("filelock"):
            _stamp_entries(folder)
            jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    else:
        cache = "0"
    _APPLIED.update(xla_flags_added=added, x64_enabled_by_pmlum_jax=x64, cache_set_by_pmlum_jax=cache != "0")


def _stamp_entries(folder: str) -> None:
    """Give every entry of an unbounded cache (pmlum_jax before the bound) the access-time file
    that JAX's eviction reads: without one, JAX fails to write any new entry to the folder."""
    try:
        for entry in Path(folder).glob("*-cache"):
            stamp = entry.with_name(entry.name.removesuffix("-cache") + "-atime")
            if not stamp.exists():
                stamp.write_bytes(entry.stat().st_mtime_ns.to_bytes(8, "little"))
    except OSError:
        pass  # an unreadable folder: JAX reports it when it uses the cache


def host_settings() -> dict:
    """What ``import pmlum_jax`` changed, and what is in effect now.

    ``xla_flags_added``: the flags it appended to ``XLA_FLAGS`` (in effect only if JAX was not
    initialised before); ``x64_enabled_by_pmlum_jax``; ``cache_set_by_pmlum_jax``;
    ``jax_enable_x64``, ``compilation_cache_dir``, ``compilation_cache_max_size`` (bytes, -1:
    unbounded) and ``devices``: the state now (reading
    ``devices`` initialises JAX's backend).
    """
    import jax

    return dict(
        _APPLIED,
        jax_enable_x64=bool(jax.config.jax_enable_x64),
        compilation_cache_dir=jax.config.jax_compilation_cache_dir,
        compilation_cache_max_size=jax.config.jax_compilation_cache_max_size,
        devices=len(jax.devices()),
    )
