"""Throughput of `HandDynamics.inverse_dynamics` (float32) against a per-frame MuJoCo `mj_inverse` loop.

Usage: python benchmarks/bench_dynamics.py [--threads N] [--no-compile] [--baseline] [--sizes 1000 10000 100000]
Prints a table and writes leaderboards/perf_dynamics.md. All numbers come from one run in one process on one
machine; every speed is also given as a ratio to the mj_inverse loop timed in the same run, in the same interleaved
rounds (so that a load change during the run favours neither side).

Columns: eager = the per-depth kernel differentiated by autograd; compiled = `HandDynamics.enable_compile()`
(per-link forward and hand-written adjoint kernels, each fused by inductor); with --baseline also the previous
compiled path (`torch.compile` of the per-depth `rnea_kernel`, differentiated by AOTAutograd), for a before/after
in the same run. The issue 15 target: compiled fwd+bwd >= 10x the mj_inverse loop at 1e4 frames, one thread.
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

from dhoi_bench.core.physics.dynamics import MANO_PARENTS, HandDynamics, rnea_kernel

OUT = Path(__file__).resolve().parents[1] / "leaderboards" / "perf_dynamics.md"
TARGET_X, TARGET_FRAMES = 10.0, 10_000


def make_model() -> tuple[HandDynamics, str]:
    try:
        from dhoi_bench.core.hand.mano import ManoLayer, load_mano
        return HandDynamics.from_mano(ManoLayer(load_mano()), torch.zeros(10)), "bundled MANO hand (from_mano)"
    except Exception as exc:  # noqa: BLE001 - fall back to a synthetic model of the same tree
        rng = np.random.default_rng(0)
        J = rng.normal(size=(16, 3)) * 0.03
        mass = rng.uniform(0.005, 0.05, 16)
        inertia = np.stack([np.eye(3) * m * 1e-4 for m in mass])
        return (HandDynamics.from_arrays(MANO_PARENTS, J, mass, J + 0.01, inertia),
                f"synthetic model ({type(exc).__name__})")


def best_times(fns: dict, rounds: int, budget_s: float) -> dict:
    """Best (minimum) time of each function over interleaved rounds (every function once per round, after one
    warm-up call each), so that all of them, the mj_inverse loop included, see the same load changes."""
    for fn in fns.values():
        fn()
    best = {k: float("inf") for k in fns}
    start = time.perf_counter()
    for r in range(rounds):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t0)
        if r >= 2 and time.perf_counter() - start > budget_s:
            break
    return best


def _no_grad(fn, *args):
    with torch.no_grad():
        return fn(*args)


class Baseline:
    """The previous compiled path: `torch.compile(rnea_kernel)` over the per-depth walk, AOTAutograd backward."""

    def __init__(self, hd: HandDynamics) -> None:
        self.hd = hd
        self.kernel = torch.compile(rnea_kernel, dynamic=True)

    def inverse_dynamics(self, q, qd, qdd):
        p, g, o, io = self.hd._params(q.dtype, q.device)
        flat = [x.reshape(-1, 51) for x in (q, qd, qdd)]
        return self.kernel(self.hd._levels, g, *flat, self.hd.gravity.to(q.dtype), o, io, p).reshape(q.shape)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1, the target's)")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--baseline", action="store_true", help="also time the previous compiled path")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--rounds", type=int, default=20, help="interleaved timing rounds per size (at most)")
    ap.add_argument("--budget", type=float, default=30.0, help="seconds of timing per size (at least 3 rounds)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    hd, model_name = make_model()
    mjm = mujoco.MjModel.from_xml_string(hd.to_mjcf())
    mjd = mujoco.MjData(mjm)
    ids = hd.mjcf_dof_ids(mjm)
    g = torch.Generator().manual_seed(0)
    rows = []
    compile_s = base_s = None
    compiled = False
    if not args.no_compile:
        hd_c, _ = make_model()
        compiled = hd_c.enable_compile()  # warms up forward, adjoint and transposes: the whole compile
        compile_s = hd_c.compile_seconds
        print(f"compile: {compiled}, {compile_s or 0:.0f} s", flush=True)
    base = None
    if args.baseline and compiled:
        t0 = time.perf_counter()
        base = Baseline(make_model()[0])
        qw = torch.randn(32, 51, generator=g).requires_grad_()
        with torch.no_grad():
            base.inverse_dynamics(qw, qw.detach() + 1, qw.detach() + 2)
        base.inverse_dynamics(qw, qw.detach() + 1, qw.detach() + 2).sum().backward()
        base_s = time.perf_counter() - t0
        print(f"baseline compile: {base_s:.0f} s", flush=True)
    max_err = 0.0
    for n in args.sizes:
        B, T = max(1, n // 100), min(n, 100)
        q, qd, qdd = (torch.randn(B, T, 51, generator=g) * s for s in (1.0, 3.0, 10.0))
        qn, qdn, qddn = (x.reshape(-1, 51).double().numpy()[:, np.argsort(ids)] for x in (q, qd, qdd))

        def mj_loop():
            for i in range(qn.shape[0]):
                mjd.qpos[:], mjd.qvel[:], mjd.qacc[:] = qn[i], qdn[i], qddn[i]
                mujoco.mj_inverse(mjm, mjd)

        qg = q.clone().requires_grad_()

        def fwd(model):
            return lambda: _no_grad(model.inverse_dynamics, q, qd, qdd)

        def fwd_bwd(model):
            def run():
                qg.grad = None
                model.inverse_dynamics(qg, qd, qdd).sum().backward()
            return run

        fns = {"mj": mj_loop, "eager_fwd": fwd(hd), "eager_fb": fwd_bwd(hd)}
        if compiled:
            with torch.no_grad():
                ref = hd.inverse_dynamics(q.double(), qd.double(), qdd.double())
                max_err = max(max_err, float((hd_c.inverse_dynamics(q, qd, qdd) - ref).abs().max()
                                             / ref.abs().max()))
            fns.update(comp_fwd=fwd(hd_c), comp_fb=fwd_bwd(hd_c))
        if base is not None:
            fns.update(base_fwd=fwd(base), base_fb=fwd_bwd(base))
        best = best_times(fns, rounds=args.rounds, budget_s=args.budget)
        row = {"frames": B * T, **{k: n / t for k, t in best.items()}}
        rows.append(row)
        print({k: (f"{v:,.0f}" if isinstance(v, float) else v) for k, v in row.items()}, flush=True)

    cols = [("eager_fwd", "eager fwd"), ("eager_fb", "eager fwd+bwd")]
    if compiled:
        cols += [("comp_fwd", "compiled fwd"), ("comp_fb", "compiled fwd+bwd")]
    if base is not None:
        cols += [("base_fwd", "previous compiled fwd"), ("base_fb", "previous compiled fwd+bwd")]
    head = "| frames (B*T) | mj_inverse loop [frames/s] | " + " | ".join(
        f"{name} [frames/s] (x mj)" for _, name in cols) + " |"
    lines = [head, "|" + "---|" * (2 + len(cols))]
    for r in rows:
        cells = [f"{r[k]:,.0f} ({r[k] / r['mj']:.1f}x)" for k, _ in cols]
        lines.append(f"| {r['frames']:,} | {r['mj']:,.0f} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    at = [r for r in rows if r["frames"] == TARGET_FRAMES]
    verdict = ""
    if compiled and at:
        x = at[0]["comp_fb"] / at[0]["mj"]
        verdict = (f"- target (issue 15, item 4): compiled fwd+bwd >= {TARGET_X:.0f}x the mj_inverse loop at "
                   f"{TARGET_FRAMES:,} frames, one thread: {x:.1f}x, {'met' if x >= TARGET_X else 'missed'}")
    info = [
        f"- machine: {platform.machine()}, {platform.processor() or platform.platform()}, "
        f"{os.cpu_count()} logical CPUs, load average {os.getloadavg()[0]:.2f} at the end of the run "
        "(the machine is shared: the ratios, taken in the same run, are the numbers to compare)",
        f"- torch {torch.__version__}, {torch.get_num_threads()} intra-op threads; mujoco {mujoco.__version__}; "
        f"numpy {np.__version__}; python {platform.python_version()}",
        f"- model: {model_name}; float32 inputs of shape (B, T, 51), T = 100; random q, qd, qdd",
        "- eager: per-depth kernel (root, then 5 fingers x 3 depths batched), backward by autograd",
        f"- compiled: `enable_compile()`, per-link forward and hand-written adjoint (`core/physics/rnea.py`) fused "
        f"by inductor into one vectorised loop each, dynamic frame count; "
        + (f"compile and warm-up {compile_s:.0f} s, once (inductor's on-disk cache "
           f"{'warm' if compile_s < 120 else 'cold'}; cold: 390-470 s measured on this machine)" if compiled else
           ("failed; eager fallback" if compile_s is None and not args.no_compile else "not requested"))
        + (f"; max |tau - tau_float64 eager| / max |tau| = {max_err:.1e}" if compiled else ""),
        *([f"- previous compiled: `torch.compile(rnea_kernel, dynamic=True)` (per-depth kernel, AOTAutograd "
           f"backward), compile {base_s:.0f} s"] if base is not None else []),
        "- mj_inverse loop: one Python call per frame on the MJCF from `HandDynamics.to_mjcf()` (float64)",
        "- fwd = inverse_dynamics under no_grad; fwd+bwd = inverse_dynamics + backward of tau.sum() w.r.t. q; "
        f"each the best of up to {args.rounds} interleaved rounds ({args.budget:.0f} s per size), the mj_inverse "
        "loop among them",
        *([verdict] if verdict else []),
    ]
    md = "# Hand inverse dynamics throughput\n\nGenerated by `benchmarks/bench_dynamics.py" + \
        (" --baseline" if base is not None else "") + "`.\n\n" + table + "\n\n" + "\n".join(info) + "\n"
    print("\n" + table + "\n" + "\n".join(info))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(md)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
