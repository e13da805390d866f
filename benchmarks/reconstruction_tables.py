"""Reconstruction tables on the built-in test split: main comparison, loss, module and distribution ablations.

    .venv/bin/python benchmarks/reconstruction_tables.py [--root data/synth] [--steps 1500] [--out runs/tables]

Every run trains `dhoi-bench train` with one change against the full model, then scores it with
`dhoi-bench reconstruct` (same simulated `dexycb` estimates, same seed). Finished runs (their metrics.json
exists) are skipped, so the command resumes after an interruption. Writes `leaderboards/reconstruction_synth.md`
and `.csv` with the commit, the schedule and the seed, and the distribution ablation's held-out NLL of each
fitted prior on GT validation actuation.
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
from dataclasses import replace
from pathlib import Path

from dhoi_bench.configs import ReconstructConfig, TrainConfig

COLUMNS = ("mpjpe_mm", "pa_mpjpe_mm", "auc", "accel_mm_f2", "adds_auc10", "add_auc10", "deg5cm5_pct",
           "obj_accel_mm_f2")
# name -> (table, TrainConfig changes against the full model)
RUNS = {
    "full": ("main", {}),
    "L_diff": ("loss", dict(use_dyn=False, use_act=False)),
    "L_diff + L_act": ("loss", dict(use_dyn=False)),
    "L_diff + L_dyn": ("loss", dict(use_act=False)),
    "w/o geometric": ("module", dict(geometric=False)),
    "w/o interaction": ("module", dict(interaction=False)),
    "Gaussian": ("distribution", dict(prior="gaussian")),
    "Laplace": ("distribution", dict(prior="laplace")),
    "Cauchy": ("distribution", dict(prior="cauchy")),
    "fixed nu=10": ("distribution", dict(prior="student_t_fixed_nu", prior_nu=10.0)),
    "fixed nu=5": ("distribution", dict(prior="student_t_fixed_nu", prior_nu=5.0)),
    "fixed nu=2": ("distribution", dict(prior="student_t_fixed_nu", prior_nu=2.0)),
}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _run(name: str, changes: dict, base: TrainConfig, root: Path, out: Path) -> dict:
    from dhoi_bench.commands.reconstruct import run as reconstruct
    from dhoi_bench.commands.train import run as train

    run_dir = out / name.replace(" ", "_").replace("/", "").replace("=", "")
    metrics = run_dir / "rec" / "metrics.json"
    if not metrics.is_file():
        cfg = replace(base, out=run_dir, **changes)
        train(cfg)
        reconstruct(ReconstructConfig(root=root, checkpoint=run_dir / "checkpoint.pt", out=run_dir / "rec"))
    return json.loads(metrics.read_text())


def _prior_nll(root: Path) -> dict[str, float]:
    """Held-out NLL (mean over DoFs and val contact frames) of each prior fitted on GT train actuation."""
    import torch

    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.mano import ManoLayer, load_mano
    from dhoi_bench.core.objects import get_spec
    from dhoi_bench.core.physics_loss import clip_dynamics, make_context
    from dhoi_bench.core.prior import PriorConfig, fit_prior
    from dhoi_bench.core.state import trajectory_to_state

    layers = {s: ManoLayer(load_mano(None, s)) for s in ("right", "left")}

    def actuation(clips) -> torch.Tensor:
        out = []
        for c in clips:
            ctx = make_context(layers[c.trajectory.side], c.trajectory, c.object_mesh(), get_spec(c.object_name).mass_kg)
            with torch.no_grad():
                d = clip_dynamics(trajectory_to_state(c.trajectory, as_tensor=True, dtype=torch.float64), ctx)
            out.append(d["actuation"][d["gate"].sum(-1) >= 2])
        return torch.cat(out)

    train_a = actuation(list(DexYCB(root, "s0", "train"))[::4]).numpy()
    val_a = actuation(list(DexYCB(root, "s0", "val")))
    families = {"Gaussian": PriorConfig("gaussian"), "Laplace": PriorConfig("laplace"),
                "Cauchy": PriorConfig("cauchy"), "fixed nu=10": PriorConfig("student_t_fixed_nu", nu=10.0),
                "fixed nu=5": PriorConfig("student_t_fixed_nu", nu=5.0),
                "fixed nu=2": PriorConfig("student_t_fixed_nu", nu=2.0), "full": PriorConfig("student_t")}
    return {name: float(fit_prior(train_a, pc).nll(val_a).mean()) for name, pc in families.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=Path("data/synth"))
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--out", type=Path, default=Path("runs/tables"))
    ap.add_argument("--runs", nargs="*", default=list(RUNS))
    ap.add_argument("--leaderboard", type=Path, default=Path("leaderboards"))
    args = ap.parse_args()
    base = TrainConfig(dataset=args.root, steps=args.steps, progress=False)
    results = {name: _run(name, RUNS[name][1], base, args.root, args.out) for name in args.runs}
    nll = _prior_nll(args.root)
    rows = []
    first = results[args.runs[0]]["rows"]
    for method in ("input estimates", next(k for k in first if k.startswith("smoothing"))):
        rows.append(("main", method, first[method], ""))
    for name in args.runs:
        table, _ = RUNS[name]
        label = "DynamicHOI" if name == "full" else f"DynamicHOI {name}"
        rows.append((table, label, results[name]["rows"]["DynamicHOI"], f"{nll[name]:.3f}" if name in nll else ""))
        if name == "full":
            for t in ("loss", "module", "distribution"):
                rows.append((t, "DynamicHOI (full)", results[name]["rows"]["DynamicHOI"], f"{nll['full']:.3f}" if t == "distribution" else ""))
    prov = (f"commit {_commit()}, built-in test split of {args.root}, simulated `dexycb` estimates (seed 0), "
            f"training seed {base.seed}, {args.steps} steps (batch {base.batch_size}, window {base.window}), "
            "grounding off (no cached features in training; the module-ablation row `w/o grounding` is therefore "
            "not reported)")
    args.leaderboard.mkdir(parents=True, exist_ok=True)
    lines = ["# Reconstruction on the built-in data (DexYCB layout, s0 test split)", "", prov,
             "`python benchmarks/reconstruction_tables.py` regenerates this table.", ""]
    for table in ("main", "loss", "module", "distribution"):
        lines += [f"## {table}", "", "| method | " + " | ".join(COLUMNS) + (" | held-out NLL |" if table == "distribution" else " |"),
                  "|---" * (len(COLUMNS) + 1 + (table == "distribution")) + "|"]
        for t, label, m, n in rows:
            if t == table:
                cells = [f"{m[c]:.3f}" if c == "auc" else f"{m[c]:.2f}" for c in COLUMNS]
                lines.append(f"| {label} | " + " | ".join(cells) + (f" | {n} |" if table == "distribution" else " |"))
        lines.append("")
    (args.leaderboard / "reconstruction_synth.md").write_text("\n".join(lines))
    with open(args.leaderboard / "reconstruction_synth.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["table", "method", *COLUMNS, "heldout_nll", "provenance"])
        for t, label, m, n in rows:
            w.writerow([t, label, *[f"{m[c]:.4f}" for c in COLUMNS], n, prov])
    print("\n".join(lines))


if __name__ == "__main__":
    main()
