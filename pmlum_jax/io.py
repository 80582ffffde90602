"""Small file-system helpers shared by the library and the command line."""

from __future__ import annotations

import contextlib
import datetime as _dt
from pathlib import Path

from .errors import UserError


def new_out_dir(prefix: str) -> Path:
    """A fresh output folder name ``results/<prefix>-<timestamp>`` (not created)."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return Path("results") / f"{prefix}-{stamp}"


@contextlib.contextmanager
def folder_lock(out: Path, name: str, what: str):
    """Hold the lock file ``out / name`` while the block runs, or refuse at once (a one-line
    :class:`~pmlum_jax.errors.UserError`): another ``what`` writes to ``out``.

    The lock is the OS's (``fcntl`` on Unix, through ``filelock``), released when its process
    ends however it ends, so the lock file a killed run leaves behind is taken over."""
    from filelock import FileLock, Timeout

    lock = FileLock(str(out / name), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise UserError(
            f"{out} is in use by another {what} (it holds the lock {out / name}); wait for it to finish, "
            f"or use another --out"
        ) from None
    except OSError as e:
        raise UserError(f"'--out' {out}: cannot write its lock file ({e.strerror or e})") from None
    try:
        yield
    finally:
        lock.release()


def lock_held(path: Path) -> bool | None:
    """Whether a process holds the lock file ``path`` of :func:`folder_lock` now: ``False``
    when no such file or nobody holds it (a run killed with SIGKILL holds nothing), ``None``
    when this process cannot tell (it cannot open the file)."""
    from filelock import FileLock, Timeout

    if not Path(path).is_file():
        return False
    lock = FileLock(str(path), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        return True
    except OSError:
        return None
    lock.release()
    return False


def json_safe(obj):
    """``obj`` as plain JSON values: arrays and NumPy scalars to lists and numbers, tuples to
    lists, paths to strings, and NaN / +-inf to ``None`` (JSON has no such numbers)."""
    import math

    import numpy as np

    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        a = np.asarray(obj)
        return json_safe(a.tolist()) if a.ndim else json_safe(a.item())
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (bool, int, str)) or obj is None:
        return obj
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)


def write_json(obj, path) -> None:
    """Write ``obj`` as strict JSON (NaN and inf as ``null``, see :func:`json_safe`)."""
    import json

    Path(path).write_text(json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")


def prepare_out_dir(path, *, flag: str = "--out", overwrite: bool = False, reuse: bool = False) -> Path:
    """Create the output folder ``path`` (and its parents) and check it can be written, before
    any computing.

    A folder that already holds files is refused unless ``overwrite`` (its results are then
    replaced) or ``reuse`` (the caller resumes its own results there). Raises
    :class:`~pmlum_jax.errors.UserError` naming ``flag``.
    """
    import os

    from .errors import UserError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"'{flag}' {path} is a file, not a folder")
    if path.is_dir() and not (overwrite or reuse):
        entries = sorted(p.name for p in path.iterdir())
        if entries:
            shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
            raise UserError(
                f"'{flag}' {path} is not empty (holds {shown}); use --overwrite to replace "
                f"its results, or another {flag}"
            )
    probe = path / f".pmlum-write-test-{os.getpid()}"
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UserError(f"'{flag}' {path}: cannot create or write this folder ({e.strerror or e})") from None
    return path
