"""Reconstruction tables on the built-in test split: main comparison, loss, module and distribution ablations.

    .venv/bin/python benchmarks/reconstruction_tables.py [--root data/synth] [--steps 500] [--out runs/tables]

Main table: the input estimates, the Savitzky-Golay smoothing baseline and the shipped checkpoint
(`core/assets/dynamichoi_default.pt`, trained by `scripts/train_default_model.py` with the `TrainConfig`
schedule). Ablations: every run trains with one change against the full model on the shorter `--steps` schedule
(the full model is retrained on that schedule too, so each ablation table compares like with like), then is
scored like `dhoi-bench reconstruct`. All runs share one set of training estimates and one set of simulated
`dexycb` test / val estimates (seed 0, written once to OUT/estimates). Finished runs (their metrics.json exists)
are skipped, so the command resumes after an interruption. Writes `leaderboards/reconstruction_ablations_synth.md` and
`.csv` with the commit, the schedules and the seed, and the distribution ablation's held-out NLL of each fitted
prior on GT validation actuation.
"""
from __future__ import annotations

import argparse
import csv
import json
from dataclasses import replace
from pathlib import Path

from dhoi_bench.configs import ReconstructConfig, TrainConfig
from dhoi_bench.rl import git_commit

COLUMNS = ("mpjpe_mm", "pa_mpjpe_mm", "auc", "accel_mm_f2", "adds_auc10", "add_auc10", "deg5cm5_pct",
           "obj_accel_mm_f2")
# name -> (table, TrainConfig changes against the ablation base, schedule: "full" or "short").
# The ablation base is the shipped recipe without visual grounding (no feature cache: grounding costs ~2.5x per
# step); the module ablation keeps its full schedule: those runs are cheap. Every run with a physics term costs
# ~15x more per step (the dynamics per window), so the loss and distribution ablations use the short schedule,
# and each compares against its own L_diff / full-loss run.
PHYS = dict(use_dyn=True, use_act=True)
RUNS = {
    "w/o grounding": ("module", dict(), "full"),
    "w/o geometric": ("module", dict(geometric=False), "full"),
    "w/o interaction": ("module", dict(interaction=False), "full"),
    "w/o output filter": ("module", dict(smooth_window=0), "full"),
    "L_diff": ("loss", dict(use_dyn=False, use_act=False), "short"),
    "L_diff + L_act": ("loss", dict(use_dyn=False, use_act=True), "short"),
    "L_diff + L_dyn": ("loss", dict(use_dyn=True, use_act=False), "short"),
    "L_diff + L_dyn + L_act": ("loss", PHYS, "short"),
    "Gaussian": ("distribution", dict(PHYS, prior="gaussian"), "short"),
    "Laplace": ("distribution", dict(PHYS, prior="laplace"), "short"),
    "Cauchy": ("distribution", dict(PHYS, prior="cauchy"), "short"),
    "fixed nu=10": ("distribution", dict(PHYS, prior="student_t_fixed_nu", prior_nu=10.0), "short"),
    "fixed nu=5": ("distribution", dict(PHYS, prior="student_t_fixed_nu", prior_nu=5.0), "short"),
    "fixed nu=2": ("distribution", dict(PHYS, prior="student_t_fixed_nu", prior_nu=2.0), "short"),
}
NLL_NAME = {"L_diff + L_dyn + L_act": "full"}  # the fitted-nu Student-t run of the distribution table
# Module runs other than "w/o grounding" lack grounding too (the base has none): their labels say so.
LABEL = {n: f"w/o grounding, {n}" for n, (t, _, _) in RUNS.items() if t == "module" and n != "w/o grounding"}


class _Shared:
    """Training pairs (built once, on first use) and the test / val estimate source shared by every run."""

    def __init__(self, base: TrainConfig, root: Path, out: Path) -> None:
        self.base, self.root, self.out = base, root, out
        self._pairs = None

    def pairs(self):
        if self._pairs is None:
            from dhoi_bench.training import build_pairs
            self._pairs = build_pairs(self.base)
        return self._pairs

    def estimates(self) -> Path:
        from dhoi_bench.core.data.dexycb import DexYCB
        from dhoi_bench.core.inputs.estimators import write_estimates

        path = self.out / "estimates"
        if not (path / "source.json").is_file():
            clips = [c for sub in ("val", "test") for c in DexYCB(self.root, split="s0", subset=sub)]
            write_estimates(clips, "dexycb", path, seed=0)
        return path


def _reconstruct(shared: _Shared, checkpoint: Path | None, run_dir: Path) -> dict:
    from dhoi_bench.reconstruct import reconstruct

    metrics = run_dir / "rec" / "metrics.json"
    if not metrics.is_file():
        reconstruct(ReconstructConfig(root=shared.root, estimates=shared.estimates(), checkpoint=checkpoint,
                                      out=run_dir / "rec"))
    return json.loads(metrics.read_text())


def _run(name: str, changes: dict, steps: int, shared: _Shared) -> dict:
    from dhoi_bench.training import build_physics
    from dhoi_bench.core.model.train import WindowDataset, train

    run_dir = shared.out / name.replace(" ", "_").replace("/", "").replace("=", "")
    if not (run_dir / "rec" / "metrics.json").is_file():
        cfg = replace(shared.base, out=run_dir, steps=steps, **changes)
        pairs, clips = shared.pairs()
        physics, pairs = build_physics(cfg, pairs, clips)
        train(cfg, WindowDataset(pairs, cfg.window, cfg.stride), physics=physics)
    return _reconstruct(shared, run_dir / "checkpoint.pt", run_dir)


def _prior_nll(root: Path) -> dict[str, float]:
    """Held-out NLL (mean over DoFs and val contact frames) of each prior fitted on GT train actuation."""
    import torch

    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.world.objects import get_spec
    from dhoi_bench.core.physics.physics_loss import clip_dynamics, make_context
    from dhoi_bench.core.physics.prior import PriorConfig, fit_prior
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
    ap.add_argument("--steps", type=int, default=500, help="schedule of the ablation runs")
    ap.add_argument("--out", type=Path, default=Path("runs/tables"))
    ap.add_argument("--runs", nargs="*", default=list(RUNS))
    ap.add_argument("--leaderboard", type=Path, default=Path("leaderboards"))
    args = ap.parse_args()
    # The shipped recipe (scripts/train_default_model.py: TrainConfig defaults with L_diff only) without
    # grounding (no features).
    base = TrainConfig(dataset=args.root, progress=False, use_dyn=False, use_act=False)
    shared = _Shared(base, args.root, args.out)
    shipped = _reconstruct(shared, None, args.out / "shipped")
    steps = {"full": base.steps, "short": args.steps}
    results = {name: _run(name, RUNS[name][1], steps[RUNS[name][2]], shared) for name in args.runs}
    nll = _prior_nll(args.root)
    rows = [("main", method, m, "") for method, m in shipped["rows"].items()]
    rows.append(("module", "DynamicHOI (shipped, all modules)", shipped["rows"]["DynamicHOI"], ""))
    for name in args.runs:
        table, _, sched = RUNS[name]
        m = results[name]["rows"]["DynamicHOI"]
        label = f"DynamicHOI {LABEL.get(name, name)} ({steps[sched]} steps)"
        if name in NLL_NAME:
            rows.append(("distribution", f"DynamicHOI Student-t, fitted nu ({steps[sched]} steps)", m,
                         f"{nll[NLL_NAME[name]]:.3f}"))
        rows.append((table, label, m, f"{nll[name]:.3f}" if name in nll else ""))
    prov = (f"commit {git_commit()[:7]}, built-in test split of {args.root} ({shipped['clips']} clips), simulated `dexycb` "
            f"estimates (seed 0), training seed {base.seed}, batch {base.batch_size}, window {base.window}; main "
            f"table: the shipped checkpoint ({base.steps} steps, L_diff only, visual grounding on the default "
            f"encoder's cached features); every ablation run trains without grounding (`w/o grounding` is their "
            f"common base); module ablation: {base.steps} steps; loss and distribution ablations: {args.steps} "
            "steps each (physics terms cost ~15x per step).")
    args.leaderboard.mkdir(parents=True, exist_ok=True)
    lines = ["# Reconstruction on the built-in data (DexYCB layout, s0 test split)", "", prov, "",
             "`.venv/bin/python benchmarks/reconstruction_tables.py` regenerates these tables.", ""]
    for table in ("main", "loss", "module", "distribution"):
        nll_col = table == "distribution"
        lines += [f"## {table}", "", "| method | " + " | ".join(COLUMNS) + (" | held-out NLL |" if nll_col else " |"),
                  "|---" * (len(COLUMNS) + 1 + nll_col) + "|"]
        for t, label, m, n in rows:
            if t == table:
                cells = [f"{m[c]:.3f}" if c == "auc" else f"{m[c]:.2f}" for c in COLUMNS]
                lines.append(f"| {label} | " + " | ".join(cells) + (f" | {n} |" if nll_col else " |"))
        lines.append("")
    if "inference_fps" in shipped:
        lines += [f"Inference of the shipped model: {shipped['inference_fps']:.0f} refined frames/s on this machine "
                  "(features excluded).", ""]
    (args.leaderboard / "reconstruction_ablations_synth.md").write_text("\n".join(lines))
    with open(args.leaderboard / "reconstruction_ablations_synth.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["table", "method", *COLUMNS, "heldout_nll", "provenance"])
        for t, label, m, n in rows:
            w.writerow([t, label, *[f"{m[c]:.4f}" for c in COLUMNS], n, prov])
    print("\n".join(lines))


if __name__ == "__main__":
    main()
