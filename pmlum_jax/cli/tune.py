"""``pmlum tune``: gradient-tune the stage-1 gains and compare them on held-out conditions."""

from __future__ import annotations

import time

from ..errors import UserError
from ..io import new_out_dir, prepare_out_dir
from ..tuning import LossConfig, Sampling, compare, comparison_markdown, tune


def _check_flags(a):
    """Every flag of ``pmlum tune`` in range, before anything is computed (one line, naming the flag)."""
    import math

    from ..cases import PAPER
    from ..simulation import n_steps_for

    if a.preset.upper() not in PAPER:
        raise UserError(f"'--preset' must be one of {', '.join(PAPER)}, got {a.preset!r}")
    if a.case.upper() not in ("A", "B", "C"):
        raise UserError(f"'--case' must be A, B or C, got {a.case!r}")
    if a.dist_joints not in ("all", "active", "passive"):
        raise UserError(f"'--dist-joints' must be all, active or passive, got {a.dist_joints!r}")
    ints = (
        ("--iters", a.iters, 1),
        ("--batch", a.batch, 1),
        ("--eval-batch", a.eval_batch, 1),
        ("--grid", a.grid, 1),
        ("--cycles", a.cycles, 1),
        ("--substeps", a.substeps, 2),
        ("--seed", a.seed, 0),
    )
    for flag, v, lo in ints:
        if v < lo:
            raise UserError(f"'{flag}' must be an integer >= {lo}, got {v}")
    if a.substeps % 2:
        raise UserError(f"'--substeps' must be even (the input jumps at T/2), got {a.substeps}")
    floats = (
        ("--lr", a.lr, "> 0"),
        ("--lr-eta", a.lr_eta, "> 0"),
        ("--horizon", a.horizon, "> 0"),
        ("--train-dt", a.train_dt, "> 0"),
        ("--t-final", a.t_final, "> 0"),
        ("--eval-dt", a.eval_dt, "> 0"),
        ("--w-tau", a.w_tau, ">= 0"),
        ("--w-pl", a.w_pl, ">= 0"),
        ("--q0-std", a.q0_std, ">= 0"),
        ("--pl-vel", a.pl_vel, ">= 0"),
        ("--dist-max", a.dist_max, ">= 0"),
    )
    for flag, v, rule in floats:
        if v is None:
            continue
        if not math.isfinite(v) or (v <= 0 if rule == "> 0" else v < 0):
            raise UserError(f"'{flag}' must be a finite number {rule}, got {v:g}")
    if not 0 <= a.model_error < 1:
        raise UserError(f"'--model-error' must be in [0, 1) (a relative error), got {a.model_error:g}")
    for t_flag, t, dt_flag, dt in (
        ("--horizon", a.horizon, "--train-dt", a.train_dt),
        ("--t-final", a.t_final, "--eval-dt", a.eval_dt),
    ):
        try:
            n_steps_for(t, dt)
        except UserError as e:
            raise UserError(str(e).replace("'t_final'", f"'{t_flag}'").replace("'dt'", f"'{dt_flag}'")) from None


def cmd_tune(a):
    _check_flags(a)
    out = prepare_out_dir(
        a.out if a.out else new_out_dir(f"tune-{a.preset.upper()}-{a.case.upper()}"), reuse=True
    )  # writable before the tuning runs
    cfg = LossConfig(horizon=a.horizon, dt=a.train_dt, K=a.cycles, n_sub=a.substeps, w_tau=a.w_tau, w_pl=a.w_pl)
    sampling = Sampling(
        q0_std=a.q0_std, pl_vel=a.pl_vel, dist_max=a.dist_max, dist_joints=a.dist_joints, model_error=a.model_error
    )
    t0 = time.perf_counter()
    res = tune(
        a.preset,
        a.case,
        iters=a.iters,
        batch=a.batch,
        seed=a.seed,
        shared=a.shared,
        tune_eta=a.tune_eta,
        lr=a.lr,
        lr_eta=a.lr_eta,
        cfg=cfg,
        sampling=sampling,
    )
    print(f"tuning (compile + {a.iters} Adam steps): {time.perf_counter() - t0:.1f} s")
    print(f"loss {res.history[0]:.5g} -> {res.final_loss:.5g} in {a.iters} iterations (the last: tuned.toml)")
    for k in res.params:
        print(f"  {k:5s} {res.initial[k]} -> {res.params[k]}")
    t0 = time.perf_counter()
    compare(res, n_eval=a.eval_batch, t_final=a.t_final, dt=a.eval_dt, grid_n=a.grid)
    print(f"comparison with the hybrid rollout: {time.perf_counter() - t0:.1f} s")
    print(comparison_markdown(res))
    files = res.write(out)
    print("wrote " + ", ".join(str(f) for f in files))


def register(sub):
    """Add ``pmlum tune`` to the ``pmlum`` subparsers."""
    d, ds = LossConfig(), Sampling()
    s = sub.add_parser(
        "tune",
        help="gradient-tune the stage-1 gains (optax) and compare them "
        "with the paper's and a grid's on held-out conditions",
    )
    s.add_argument("--preset", default="AAP1")
    s.add_argument("--case", default="A")
    s.add_argument("--iters", type=int, default=150, help="Adam iterations (default 150)")
    s.add_argument("--batch", type=int, default=16, help="training conditions (default 16)")
    s.add_argument("--seed", type=int, default=0)
    g = s.add_mutually_exclusive_group()
    g.add_argument(
        "--shared",
        dest="shared",
        action="store_true",
        default=True,
        help="one P and one D for all active links (default, as in the paper)",
    )
    g.add_argument("--per-joint", dest="shared", action="store_false", help="P_i, D_i per active link")
    s.add_argument("--tune-eta", action="store_true", help="also tune eta1, eta2 (default: fixed 0.5)")
    s.add_argument("--lr", type=float, default=0.5, help="Adam step size on the raw gains")
    s.add_argument("--lr-eta", type=float, default=0.05, help="Adam step size on the raw eta")
    s.add_argument("--horizon", type=float, default=d.horizon, help="stage-1 horizon H1 of the loss [s]")
    s.add_argument("--train-dt", type=float, default=d.dt, help="RK4 step of the loss's stage 1 [s]")
    s.add_argument("--cycles", type=int, default=d.K, help="steering cycles K in the loss")
    s.add_argument("--substeps", type=int, default=d.n_sub, help="RK4 substeps per cycle (even)")
    s.add_argument("--w-tau", type=float, default=d.w_tau, help="weight of the torque effort")
    s.add_argument("--w-pl", type=float, default=d.w_pl, help="weight of the stage-2 PL error")
    s.add_argument("--q0-std", type=float, default=ds.q0_std, help="std of the initial angles [rad]")
    s.add_argument("--pl-vel", type=float, default=ds.pl_vel, help="PL initial velocity range [rad/s]")
    s.add_argument("--dist-max", type=float, help="disturbance level range [0, X] N m (default: the case's)")
    s.add_argument("--dist-joints", default="all", help="all, active or passive")
    s.add_argument("--model-error", type=float, default=ds.model_error, help="+- relative error of the plant's m, J, l")
    s.add_argument("--eval-batch", type=int, default=64, help="held-out conditions (default 64)")
    s.add_argument("--grid", type=int, default=4, help="grid size n (n x n shared P, D)")
    s.add_argument("--t-final", type=float, default=300.0, help="horizon of the comparison [s]")
    s.add_argument("--eval-dt", type=float, default=0.01, help="step of the comparison rollouts [s]")
    s.add_argument("--out", help="output folder (default: a new folder under results/)")
    s.set_defaults(func=cmd_tune)
