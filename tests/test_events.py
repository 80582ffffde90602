"""The batch-level step: a row's bits do not depend on what else is in its batch.

The step skips work no row of the batch needs (`simulation.Flags`) and computes the mode
update only on the rows with an event (`simulation._on_event_lanes`, capacity
`EVENT_LANES`); both must leave every row exactly as it would be alone.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pmlum_jax as pj
from pmlum_jax import simulation as S

QD = [1.4290, -1.0792, -1.8458]
N_STEPS = 1500  # 30 s at dt = 0.02: stage 1, switches and cycles happen in it


def _mixed_rows():
    """Paper and robust rows, a disturbed one, one with a model error and a PVP start."""
    arm = pj.preset("AAP1")
    rng = np.random.default_rng(3)
    rows = []
    for i in range(8):
        q0 = np.asarray(QD) + rng.normal(0, 0.25, 3)
        kw = dict(dt=0.02, sb_margin=0.3, link_m_feedback=True)
        if i % 2:
            kw = dict(dt=0.02, profile="robust")
        if i == 3:
            kw["dist"] = [2e-4, -1e-4, 0.0]
        if i == 5:
            kw["arm_plant"] = pj.Arm(*(np.asarray(a) * 1.02 for a in arm))
        rows.append(pj.make_scenario(arm, q0, QD, **kw))
    exact = [r for r in rows if r.arm_ctrl is None]
    modelled = [r for r in rows if r.arm_ctrl is not None]
    return exact, modelled


def _run(scns, lanes, flags, monkeypatch):
    """The batched rollout with an event capacity of ``lanes`` and ``BATCH_FLAGS = flags`` (a fresh trace)."""
    monkeypatch.setattr(S, "EVENT_LANES", lanes)
    monkeypatch.setattr(S, "BATCH_FLAGS", flags)
    run = jax.jit(partial(S._run, n_steps=N_STEPS, record=False, token=None))
    return jax.tree.map(np.asarray, run(S.stack(scns))[0])


SLOW = pytest.mark.slow  # the default set keeps one of each kind of check; CI runs all


@pytest.mark.parametrize(
    "lanes, flags", [pytest.param(0, False, marks=SLOW), pytest.param(1, True, marks=SLOW), (16, True)]
)
def test_rows_in_a_mixed_batch_equal_their_single_runs(lanes, flags, monkeypatch):
    """Capacity 0 and no flags: every row does all the work (the reference); capacity 1: most
    event steps take the every-row branch; 16: the compacted one. The single runs skip what
    their own row does not need."""
    for scns in _mixed_rows():
        singles = [jax.tree.map(np.asarray, S.rollout(scn, N_STEPS)[0]) for scn in scns]  # default settings
        batch = _run(scns, lanes, flags, monkeypatch)
        assert batch["n_cycles"].max() > 0  # the batch steers: events happened
        for i, single in enumerate(singles):
            for k, v in single.items():
                np.testing.assert_array_equal(batch[k][i], v, err_msg=f"row {i} {k}")


@pytest.mark.parametrize(
    "approach_lanes, barriers",
    [
        pytest.param(16, True, marks=SLOW),
        pytest.param(0, True, marks=SLOW),
        pytest.param(2, False, marks=SLOW),
    ],
)
def test_rows_of_rollout_batch_equal_their_single_runs(approach_lanes, barriers, monkeypatch):
    """rollout_batch, fusion barriers on: the approach test on the rows that ask for it only
    (APPROACH_LANES 16, or 2: often more rows ask than that) or on every row (0), the event lanes
    with their barriers (LANE_BARRIERS) or without; every row has its single run's bits, and
    the robust rows run approach cycles."""
    monkeypatch.setattr(S, "APPROACH_LANES", approach_lanes)
    monkeypatch.setattr(S, "LANE_BARRIERS", barriers)
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("rows",))
    fresh = jax.jit(lambda *a: S._rollout_batch.__wrapped__(*a), static_argnums=(1, 2, 4))  # a new trace
    for scns in _mixed_rows():
        singles = [jax.tree.map(np.asarray, S.rollout(scn, N_STEPS)[0]) for scn in scns]
        batch = jax.tree.map(np.asarray, fresh(S.stack(scns), N_STEPS, False, jnp.ones((), jnp.int32), mesh))
        assert batch["n_approach"].max() > 0 and batch["n_cycles"].max() > 0
        for i, single in enumerate(singles):
            for k, v in single.items():
                np.testing.assert_array_equal(batch[k][i], v, err_msg=f"row {i} {k}")


def test_hoisted_coefficients_give_the_model_bits():
    """model.mass_bias_terms from coefficients computed apart (as the rollout does, once before
    its loop) gives the bits of computing them inside, compiled, at random states of every preset."""
    from pmlum_jax.model import PRESETS, coefficient_terms, mass_bias_terms, relative_trig

    inside = jax.jit(lambda arm, q, qd: mass_bias_terms(arm, q, qd, relative_trig(q)))
    apart = jax.jit(lambda arm, c, q, qd: mass_bias_terms(arm, q, qd, relative_trig(q), c))
    rng = np.random.default_rng(5)
    for name in PRESETS:
        arm = pj.preset(name)
        n = arm.m.shape[0]
        q, qd = jnp.asarray(rng.normal(0, 3, (2, n, 256)))  # joints first: 256 states per entry
        for got, want in zip(
            jax.tree.leaves(apart(arm, jax.jit(coefficient_terms)(arm), q, qd)),
            jax.tree.leaves(inside(arm, q, qd)),
            strict=True,
        ):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want), err_msg=name)


@pytest.mark.parametrize("capacity", [2, 10, 16])
def test_event_lanes_branches(monkeypatch, capacity):
    """None, few and more lanes than the capacity with an event (and a batch no larger than the
    capacity, computed whole): the values of updating every lane."""
    monkeypatch.setattr(S, "EVENT_LANES", capacity)
    keep = jnp.arange(10.0)
    for lanes in ([], [3, 7], [0, 9], range(10)):
        mask = jnp.zeros(10, bool).at[jnp.asarray(list(lanes), int)].set(True)
        got = S._on_event_lanes(lambda x, flag: jnp.where(flag, -x, x), mask, keep, keep, mask)
        np.testing.assert_array_equal(got, np.where(mask, -keep, keep))


def test_vmap_of_rollout_equals_rollout_batch():
    """Under vmap the batch-level branches become selects: still every row's bits."""
    scns = _mixed_rows()[0]
    batch = S.stack(scns)
    by_vmap = jax.vmap(lambda s: S.rollout(s, 600)[0])(batch)
    direct = S.rollout_batch(batch, 600)
    for k, v in direct.items():
        np.testing.assert_array_equal(np.asarray(by_vmap[k]), np.asarray(v), err_msg=k)


@pytest.mark.skipif(jax.devices()[0].platform != "cpu", reason="only CPU devices run their share in tiles")
def test_tiles_give_every_row_its_bits(monkeypatch):
    """The batched rollout with a device's share in tiles (7 rows per device in tiles of 3, the
    last one filled with 2 copies) gives the metrics and trajectories of one pass over it."""
    rows = _mixed_rows()[0] * len(jax.devices())  # the 7 mixed rows on every device
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("rows",))
    seen, tiling = [], S.tiling
    monkeypatch.setattr(S, "tiling", lambda b, r: seen.append((b, r)) or tiling(b, r))

    def run(tile_rows):  # under DEVICE_ROWS = tile_rows: a new function, so a new trace
        monkeypatch.setattr(S, "DEVICE_ROWS", tile_rows)
        fresh = jax.jit(lambda *a: S._rollout_batch.__wrapped__(*a), static_argnums=(1, 2, 4))
        return fresh(S.stack(rows), N_STEPS, True, jnp.ones((), jnp.int32), mesh)

    whole, tiled = run(0), run(3)
    assert seen == [(7, 0), (7, 3)] and tiling(7, 3) == (3, 3)
    assert whole[0]["n_cycles"].max() > 0 and whole[1][0].shape == (len(rows), N_STEPS, 3)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(tiled), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@SLOW
def test_metrics_bits_do_not_depend_on_the_batch():
    """Every metric of a row is the same in a batch of 4096 and alone; the endpoint error was
    not (XLA's dot, sin and norm round differently in large batches; the unrolled form does not)."""
    rng = np.random.default_rng(0)
    base = pj.make_scenario(pj.preset("AAP1"), QD, QD, dt=0.02)
    scn = jax.tree.map(lambda x: jnp.broadcast_to(x, (4096,) + x.shape) + 0, base)
    scn = scn._replace(q0=scn.q0 + jnp.asarray(rng.normal(0, 0.3, (4096, 3))))
    batch = jax.tree.map(np.asarray, S.rollout_batch(scn, 20))
    for i in (0, 1, 4095):
        single = S.rollout(jax.tree.map(lambda x, i=i: x[i], scn), 20)[0]
        for k, v in single.items():
            np.testing.assert_array_equal(batch[k][i], np.asarray(v), err_msg=f"row {i} {k}")


# XLA compiles a rollout's loop as one function (``pmlum_jax.host``) only while its body holds no
# scatter, sort or custom call; a change that adds one makes every kernel of the step a separate
# dispatch again (a single run about 20 times slower).


def _compiled_whole(text):
    return 'xla_cpu_small_call="true"' in text and " while(" not in text.split("ENTRY")[1]


def test_a_single_rollout_loop_is_compiled_whole():
    assert "xla_cpu_small_while_loop_byte_threshold" in __import__("os").environ.get("XLA_FLAGS", "")
    assert _compiled_whole(S.rollout.lower(_mixed_rows()[0][0], 4).compile().as_text())


@SLOW
def test_batched_rollout_loops_are_compiled_whole():
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("rows",))
    for scns in _mixed_rows():
        lowered = S._rollout_batch.lower(S.stack(scns * len(jax.devices())), 4, False, jnp.ones((), jnp.int32), mesh)
        assert _compiled_whole(lowered.compile().as_text())


def test_fusion_barriers_hand_values_through_without_copies():
    """The barriers of ``simulation.materialize`` (conditionals whose taken branch hands its
    operands through, the other doubles them) copy almost nothing of what they hand through,
    with pmlum_jax's XLA flags (``pmlum_jax.host``; 4 of 109 values): XLA's default copy
    insertion copies every value in the taken branch."""
    from analysis import hlo

    assert "xla_cpu_copy_insertion_use_region_analysis=true" in __import__("os").environ.get("XLA_FLAGS", "")
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("rows",))
    scn = S.stack(_mixed_rows()[0])
    m = hlo.Module(S._rollout_batch.lower(scn, 4, False, jnp.ones((), jnp.int32), mesh).compile().as_text())
    moves = {"parameter", "get-tuple-element", "tuple", "constant"}

    def ops(comp):  # opcodes of a computation, fused ones included
        out = []
        for *_, op, _, attrs in m.comps[comp]:
            out += ops(m.called(attrs, "calls")[0]) if op == "fusion" else [op]
        return out

    barriers = [  # (doubling branch, taken branch)
        (ops(branches[0]), ops(branches[1]))
        for comp in m.comps.values()
        for *_, op, _, attrs in comp
        if op == "conditional" and len(branches := m.called(attrs, "branch_computations")) == 2
        if set(ops(branches[0])) <= moves | {"add"} and set(ops(branches[1])) <= moves | {"copy"}
    ]
    values, copies = (sum(b.count(op) for b in side) for side, op in zip(zip(*barriers), ("add", "copy")))
    assert len(barriers) >= 10 and values >= 50  # the step's barriers: trig, M and H, qdd, ...
    assert copies <= values // 10
