"""Command line of pmlum_jax: simulate, sweep, report, map and tune the two-stage control of AmP arms.

Every user error is reported as one line ``pmlum: error: ...`` with exit code 2; Ctrl-C and
SIGTERM stop a command cleanly (one line, exit 130 or 143).

One module per command group holds its argparse code and its ``cmd_*`` function:
:mod:`.simulate` (``simulate``, ``paper``), :mod:`.sweep`, :mod:`.report`,
:mod:`.roa` and :mod:`.tune`. Each has ``register(subparsers)``, which adds its subcommands;
a subcommand's ``func(args)`` raises ``ValueError``/``UserError`` for bad input (one line,
exit 2). The library modules never import this package.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from ..errors import Terminated
from . import report, roa, simulate, sweep, tune

_GROUPS = (simulate, sweep, report, roa, tune)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pmlum", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    for group in _GROUPS:
        group.register(sub)
    return p


def _terminate(signum, frame):
    """SIGTERM raises where the command is, so it stops as on Ctrl-C (a command that re-raises
    its own ``KeyboardInterrupt`` keeps the ``Terminated`` as its context); a second SIGTERM
    does not cut short the clean-up of the first."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated()


def main(argv=None):
    """Run one command; returns the exit status: 0, 2 (a user error, one line on stderr),
    130 (interrupted by Ctrl-C, one line), 143 (SIGTERM, handled as Ctrl-C) or 141 (stdout
    closed early, e.g. piped into ``head``)."""
    parser = build_parser()
    a = parser.parse_args(argv)
    main_thread = threading.current_thread() is threading.main_thread()  # signals are the main thread's
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        a.func(a)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
    except BrokenPipeError:
        # The reader (e.g. `head`) has gone: stop quietly. Point stdout at devnull so that
        # the interpreter's final flush does not complain again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except KeyboardInterrupt as e:
        msg = str(e)
        how = "terminated" if isinstance(e, Terminated) or isinstance(e.__context__, Terminated) else "interrupted"
        print(f"pmlum: {how}{': ' + msg if msg else ''}", file=sys.stderr)
        return 143 if how == "terminated" else 130
    except (ValueError, OSError) as e:
        print(f"pmlum: error: {e}", file=sys.stderr)
        return 2
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    return 0
