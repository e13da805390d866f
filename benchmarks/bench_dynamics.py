"""Throughput of `HandDynamics.inverse_dynamics` (float32) against a per-frame MuJoCo `mj_inverse` loop.

Usage: python benchmarks/bench_dynamics.py [--threads N] [--no-compile] [--sizes 1000 10000 100000]
Prints a table and writes leaderboards/perf_dynamics.md. All numbers come from one run on one machine.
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

from dhoi_bench.core.physics.dynamics import MANO_PARENTS, HandDynamics

OUT = Path(__file__).resolve().parents[1] / "leaderboards" / "perf_dynamics.md"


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


def best_time(fn, repeats: int, budget_s: float = 3.0) -> float:
    fn()
    times: list[float] = []
    start = time.perf_counter()
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if time.perf_counter() - start > budget_s:
            break
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    hd, model_name = make_model()
    mjm = mujoco.MjModel.from_xml_string(hd.to_mjcf())
    mjd = mujoco.MjData(mjm)
    ids = hd.mjcf_dof_ids(mjm)
    g = torch.Generator().manual_seed(0)
    rows = []
    compile_s = None
    compiled = False
    if not args.no_compile:
        t0 = time.perf_counter()
        hd_c, _ = make_model()
        compiled = hd_c.enable_compile()
        if compiled:  # include the backward graph's compilation
            q = torch.zeros(8, 51, requires_grad=True)
            hd_c.inverse_dynamics(q, q.detach(), q.detach()).sum().backward()
        compile_s = time.perf_counter() - t0
    for n in args.sizes:
        B, T = max(1, n // 100), min(n, 100)
        q, qd, qdd = (torch.randn(B, T, 51, generator=g) * s for s in (1.0, 3.0, 10.0))
        qn, qdn, qddn = (x.reshape(-1, 51).double().numpy()[:, np.argsort(ids)] for x in (q, qd, qdd))

        def mj_loop():
            for i in range(qn.shape[0]):
                mjd.qpos[:], mjd.qvel[:], mjd.qacc[:] = qn[i], qdn[i], qddn[i]
                mujoco.mj_inverse(mjm, mjd)

        t_mj = best_time(mj_loop, 3 if n <= 10000 else 1)
        qg = q.clone().requires_grad_()

        def fwd(model):
            with torch.no_grad():
                model.inverse_dynamics(q, qd, qdd)

        def fwd_bwd(model):
            qg.grad = None
            model.inverse_dynamics(qg, qd, qdd).sum().backward()

        row = {"frames": B * T, "mj": n / t_mj,
               "eager_fwd": n / best_time(lambda: fwd(hd), 10), "eager_fb": n / best_time(lambda: fwd_bwd(hd), 5)}
        if compiled:
            row["comp_fwd"] = n / best_time(lambda: fwd(hd_c), 10)
            row["comp_fb"] = n / best_time(lambda: fwd_bwd(hd_c), 5)
        rows.append(row)
        print({k: (f"{v:,.0f}" if isinstance(v, float) else v) for k, v in row.items()}, flush=True)

    cols = [("eager_fwd", "eager fwd"), ("eager_fb", "eager fwd+bwd")]
    if compiled:
        cols += [("comp_fwd", "compiled fwd"), ("comp_fb", "compiled fwd+bwd")]
    head = "| frames (B*T) | mj_inverse loop [frames/s] | " + " | ".join(
        f"{name} [frames/s] (x mj)" for _, name in cols) + " |"
    lines = [head, "|" + "---|" * (2 + len(cols))]
    for r in rows:
        cells = [f"{r[k]:,.0f} ({r[k] / r['mj']:.1f}x)" for k, _ in cols]
        lines.append(f"| {r['frames']:,} | {r['mj']:,.0f} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    info = [
        f"- machine: {platform.machine()}, {platform.processor() or platform.platform()}, "
        f"{os.cpu_count()} logical CPUs, load average {os.getloadavg()[0]:.2f} at the end of the run",
        f"- torch {torch.__version__}, {torch.get_num_threads()} intra-op threads; mujoco {mujoco.__version__}; "
        f"numpy {np.__version__}; python {platform.python_version()}",
        f"- model: {model_name}; float32 inputs of shape (B, T, 51), T = 100; random q, qd, qdd",
        f"- torch.compile: {'yes' if compiled else 'no'}"
        + (f" (dynamic shapes, forward+backward compile {compile_s:.0f} s, once)" if compiled else
           (" (failed; eager fallback)" if compile_s is not None else " (not requested)")),
        "- mj_inverse loop: one Python call per frame on the MJCF from `HandDynamics.to_mjcf()` (float64)",
        "- fwd = inverse_dynamics under no_grad; fwd+bwd = inverse_dynamics + backward of tau.sum() w.r.t. q",
    ]
    md = "# Hand inverse dynamics throughput\n\nGenerated by `benchmarks/bench_dynamics.py`.\n\n" + table + \
        "\n\n" + "\n".join(info) + "\n"
    print("\n" + table + "\n" + "\n".join(info))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(md)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
