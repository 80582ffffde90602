"""Where the time of one step goes: kernels, element-ops and bytes per trajectory-step of the
compiled step (the ``while`` body of :func:`pmlum_jax.rollout_batch`), read from the HLO XLA
compiles for one device's shard, and the fraction of the machine's arithmetic peak a measured
rate achieves. Part of ``python -m analysis.bench``.

A kernel is a fusion or another non-trivial instruction of the body; a ``conditional`` runs one
of its branches, so every count is a range: the cheapest and the dearest branch of each.
Element-ops are the arithmetic, comparison and select instructions inside the kernels, counted
once per element they produce (recomputation by fusion included); bytes are what the kernels
read and write (operands and results), per trajectory.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from pmlum_jax import simulation
from pmlum_jax.simulation import _rollout_batch, rollout

FREE = {  # instructions that move or name data: no element-op
    "parameter", "constant", "broadcast", "bitcast", "tuple", "get-tuple-element", "iota", "reshape", "copy",
    "slice", "concatenate", "transpose", "dynamic-slice", "dynamic-update-slice", "pad", "after-all",
}  # fmt: skip
ARITH = {"add", "subtract", "multiply", "divide", "sqrt", "negate", "abs", "maximum", "minimum", "remainder"}
_BYTES = {"f64": 8, "s64": 8, "u64": 8, "f32": 4, "s32": 4, "u32": 4, "pred": 1, "s8": 1, "u8": 1}
_INSTR = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (\(.*?\)|\S+) ([\w\-]+)\((.*?)\)(.*)$")


FIELDS = ("kernels", "element-ops", "arithmetic element-ops", "bytes")


@dataclass
class Cost:
    """Per trajectory-step: ``lo`` and ``hi`` are :data:`FIELDS` taking the cheapest and the
    dearest branch of every conditional."""

    lo: np.ndarray
    hi: np.ndarray

    def __add__(self, o):
        return Cost(self.lo + o.lo, self.hi + o.hi)

    def row(self) -> dict:
        return {f: (float(a), float(b)) for f, a, b in zip(FIELDS, self.lo, self.hi)}


def _cost(*values) -> Cost:
    v = np.asarray(values, float)
    return Cost(v, v.copy())


def _shape_bytes(shape: str) -> int:
    return sum(
        _BYTES.get(t, 8) * int(np.prod([int(d) for d in dims.split(",") if d] or [1]))
        for t, dims in re.findall(r"(\w+)\[([\d,]*)\]", shape)
    )


class Module:
    """The computations of a compiled HLO module's text, and the shapes of their values."""

    def __init__(self, text: str):
        self.comps, self.shapes, name = {}, {}, None
        for line in text.splitlines():
            head = re.match(r"^(?:ENTRY )?%([\w.\-]+) .*\{$", line)
            if head:
                name = head.group(1)
                self.comps[name] = []
            elif line.startswith("}"):
                name = None
            elif name and (m := _INSTR.match(line)):
                self.comps[name].append(m.groups())
                self.shapes[m.group(1)] = m.group(2)

    def called(self, attrs: str, key: str) -> list[str]:
        m = re.search(key + r"=(\{[^}]*\}|%[\w.\-]+)", attrs)
        return re.findall(r"%([\w.\-]+)", m.group(1)) if m else []

    def element_ops(self, comp: str) -> tuple[int, int]:
        """``(all, arithmetic)`` element-ops of a fused computation."""
        n = a = 0
        for _, _, op, _, attrs in self.comps.get(comp, []):
            if op == "fusion":
                sub = self.element_ops(self.called(attrs, "calls")[0])
                n, a = n + sub[0], a + sub[1]
            elif op not in FREE:
                n, a = n + 1, a + (op in ARITH)
        return n, a

    def cost(self, comp: str, lanes: int) -> Cost:
        """What running ``comp`` once costs, per lane (its arrays have ``lanes`` rows)."""
        total = _cost(0, 0, 0, 0)
        for _, shape, op, operands, attrs in self.comps[comp]:
            if op == "conditional":
                branches = [self.cost(b, lanes) for b in self.called(attrs, "branch_computations")]
                lo = min((c.lo for c in branches), key=lambda v: v[1])
                hi = max((c.hi for c in branches), key=lambda v: v[1])
                total = total + _cost(1, 0, 0, 0) + Cost(lo, hi)
            elif op not in FREE:
                n, a = self.element_ops(self.called(attrs, "calls")[0]) if op == "fusion" else (1, int(op in ARITH))
                elems = _shape_bytes(shape) / _BYTES.get(re.match(r"\(?(\w+)", shape).group(1), 8)
                per_lane = max(elems / lanes, 1 / lanes)  # a scalar kernel runs once for the batch
                moved = _shape_bytes(shape) + sum(
                    _shape_bytes(self.shapes.get(o, "")) for o in re.findall(r"%([\w.\-]+)", operands)
                )
                total = total + _cost(1, n * per_lane, a * per_lane, moved / lanes)
        return total

    def step_body(self) -> str:
        """The body of the module's longest-running loop: the one with the most instructions."""
        bodies = [
            self.called(attrs, "body")[0] for comp in self.comps.values() for *_, op, _, attrs in comp if op == "while"
        ]
        return max(bodies, key=lambda b: len(self.comps[b]))


def step_cost(scn, n_steps: int = 10) -> Cost:
    """Kernels, element-ops and bytes per trajectory-step of ``rollout_batch`` on ``scn``, as
    compiled for one device (a device's shard: the batch ``scn`` has; kernels per step of one
    of its tiles, :func:`pmlum_jax.simulation.tiling`)."""
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("rows",))
    lanes = simulation.tiling(jax.tree.leaves(scn)[0].shape[0], simulation.device_rows(jax.devices()[0].platform))[1]
    text = _rollout_batch.lower(scn, n_steps, False, jnp.ones((), jnp.int32), mesh).compile().as_text()
    m = Module(text)
    return m.cost(m.step_body(), lanes)


def clock_ghz(n: int = 20_000_000) -> float | None:
    """Core clock estimated from a dependent chain of integer operations (one cycle each), in
    Numba; ``None`` without numba."""
    try:
        import numba
    except ImportError:
        return None

    @numba.njit(cache=False)
    def chain(x, n):
        for _ in range(n):  # 6 dependent single-cycle operations per iteration
            x ^= x << np.uint64(13)
            x ^= x >> np.uint64(7)
            x ^= x << np.uint64(17)
        return x

    chain(np.uint64(1), 10)
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        chain(np.uint64(1), n)
        best = min(best, time.perf_counter() - t)
    return 6 * n / best / 1e9


def peak_flops(cores: int, ghz: float, lanes: int = 4, ports: int = 2) -> float:
    """Arithmetic peak without FMA: ``ports`` vector add/multiply units of ``lanes`` float64 each
    (AVX: 4) per core and cycle."""
    return cores * ghz * 1e9 * lanes * ports


def step_cost_single(scn, n_steps: int = 10) -> Cost:
    """:func:`step_cost` of :func:`pmlum_jax.rollout` on one trajectory (no fusion barriers)."""
    m = Module(rollout.lower(scn, n_steps).compile().as_text())
    return m.cost(m.step_body(), 1)
