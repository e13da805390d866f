"""Reconstruction error against downstream success over the committed variants, with rank correlations.

Variants (one point each):
- every level of every axis of the dose-response benchmark (`leaderboards/dose_response_synth.csv`: the 8 tasks'
  ground-truth clips degraded by one error; metrics of those clips, mean open-loop replay SR@10 over the tasks,
  and PPO SR@10 along the offset axis where `--ppo` ran); level 0 of the axes is one variant (ground truth);
- the three estimate sources (input, smoothing, DynamicHOI), scored on the very clips the tasks build their
  references from (`envs.tasks.source_clip`: each task's held-out sequence, first camera), with the metrics the
  dose-response uses (`bench_dose_response.clip_metrics`: absolute MPJPE and the hand-object offset error against
  the clip's ground truth, means over frames, then over the 8 tasks); their open-loop replay SR@10 from
  `leaderboards/replay_synth.csv` and their PPO SR@10 from the policy results (`--policy`, mean over seeds, then
  over tasks).

Two panels per success measure: against the H-O offset error and against MPJPE, each with Spearman's rho (scipy).
Replay: every variant. PPO: the variants that have it (the ground truth and the sources over the 8 tasks; the
dose levels over the dose benchmark's PPO tasks, named in its table). Each table names its commit: regenerate
the dose-response, replay and policy tables on one pipeline before reading the correlation as its property.

    .venv/bin/python benchmarks/plot_recon_vs_success.py

Writes `leaderboards/recon_vs_success_synth.{md,csv,png}`.
"""
from __future__ import annotations

import argparse
import importlib.util
import io
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.stats import spearmanr

warnings.filterwarnings("ignore", message=".*reward functions were updated.*")

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("input", "smoothing", "dynamichoi")
SUCCESS = {"replay_sr10": "open-loop replay SR@10 [%]", "ppo_sr10": "PPO SR@10 [%]"}


def _dose_module():
    spec = importlib.util.spec_from_file_location("_bench_dose_response", Path(__file__).with_name("bench_dose_response.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def source_metrics(source: Path, data_root: Path, tasks: list[str]) -> dict[str, dict[str, float]]:
    """{task: {"mpjpe_mm", "ho_offset_mm"}} of a trajectory source on each task's own clip (module docstring)."""
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.trajectory import load_source
    from dhoi_bench.envs.tasks import source_clip

    clip_metrics = _dose_module().clip_metrics
    src = load_source(source)
    gt = {c.clip_id: c.trajectory for c in DexYCB(data_root, split="s0", subset="test")}
    layers: dict = {}
    out = {}
    for task in tasks:
        cid = source_clip(task, source)
        pred = src.load(cid)
        if pred.side not in layers:
            layers[pred.side] = ManoLayer(load_mano(None, side=pred.side)).double()
        m = clip_metrics(layers[pred.side], np.zeros((1, 3)), pred, gt[cid])
        out[task] = {"mpjpe_mm": m["mpjpe_mm"], "ho_offset_mm": m["ho_offset_mm"]}
    return out


def policy_means(path: Path, timesteps: int = 200_000) -> dict[str, dict[str, float]]:
    """{source: {task: mean SR@10 [%] over seeds}} of the residual-action runs of `timesteps` in a results CSV."""
    from dhoi_bench.results import read_results

    acc: dict = {}
    for r in read_results(path).rows:
        if r["action_mode"] == "residual" and r["timesteps"] == timesteps:
            acc.setdefault(r["source"], {}).setdefault(r["task"], []).append(100 * r["sr10"])
    return {s: {t: float(np.mean(v)) for t, v in by.items()} for s, by in acc.items()}


def variants(dose: Path, replay: Path, policy: Path, recon: Path, data_root: Path) -> pd.DataFrame:
    """One row per variant: variant, kind, ho_offset_mm, mpjpe_mm, replay_sr10, ppo_sr10 [%] (NaN: not run)."""
    from dhoi_bench.envs.tasks import TASKS

    tasks = list(TASKS)
    d = pd.read_csv(dose)
    ppo = d["ppo_sr10"] if "ppo_sr10" in d else pd.Series(np.nan, index=d.index)
    pol = policy_means(policy)
    gt_ppo = [pol.get("gt", {}).get(t, np.nan) for t in tasks]
    rows = [{"variant": "ground truth", "kind": "ground truth", "ho_offset_mm": 0.0, "mpjpe_mm": 0.0,
             "replay_sr10": float(d.loc[d.level == 0, "replay_sr10"].mean()),
             "ppo_sr10": float(np.mean(gt_ppo)) if np.isfinite(gt_ppo).all() else np.nan}]
    for i, r in d[d.level > 0].iterrows():
        rows.append({"variant": f"{r.axis} {r.level:g}", "kind": f"dose: {r.axis}", "ho_offset_mm": r.ho_offset_mm,
                     "mpjpe_mm": r.mpjpe_mm, "replay_sr10": r.replay_sr10, "ppo_sr10": ppo[i]})
    rp = pd.read_csv(replay)
    for src in SOURCES:
        sr = rp.loc[rp.source == src].set_index("task")["sr10"]
        if sr.empty or not (recon / src).is_dir():
            continue
        m = source_metrics(recon / src, data_root, tasks)
        p = [pol.get(src, {}).get(t, np.nan) for t in tasks]
        rows.append({"variant": src, "kind": "source",
                     "ho_offset_mm": float(np.mean([m[t]["ho_offset_mm"] for t in tasks])),
                     "mpjpe_mm": float(np.mean([m[t]["mpjpe_mm"] for t in tasks])),
                     "replay_sr10": 100 * float(sr.reindex(tasks).mean()),
                     "ppo_sr10": float(np.mean(p)) if np.isfinite(p).all() else np.nan})
    return pd.DataFrame(rows)


def correlations(v: pd.DataFrame) -> dict[tuple[str, str], tuple[float, int]]:
    """{(success column, error column): (Spearman rho, variants)} over the variants that have the success."""
    out = {}
    for s in SUCCESS:
        g = v[np.isfinite(v[s])]
        for e in ("ho_offset_mm", "mpjpe_mm"):
            out[s, e] = (float(spearmanr(g[e], g[s]).statistic) if len(g) >= 3 else float("nan"), len(g))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    lb = ROOT / "leaderboards"
    ap.add_argument("--dose", type=Path, default=lb / "dose_response_synth.csv")
    ap.add_argument("--replay", type=Path, default=lb / "replay_synth.csv")
    ap.add_argument("--policy", type=Path, default=lb / "results" / "policy.csv")
    ap.add_argument("--recon", type=Path, default=Path("runs/reconstruct"),
                    help="the trajectory sources `dhoi-bench reconstruct` wrote (input/, smoothing/, dynamichoi/)")
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "synth", help="the built-in dataset (ground truth)")
    ap.add_argument("--out", type=Path, default=lb)
    a = ap.parse_args()
    v = variants(a.dose, a.replay, a.policy, a.recon, a.data)
    rho = correlations(v)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dhoi_bench.core.files import atomic_write_bytes
    from dhoi_bench.rl import git_commit

    panels = [s for s in SUCCESS if rho[s, "ho_offset_mm"][1] >= 3]
    fig, axes = plt.subplots(len(panels), 2, figsize=(10, 4 * len(panels)), constrained_layout=True, squeeze=False)
    for row, s in zip(axes, panels):
        g = v[np.isfinite(v[s])]
        for ax, col, label in ((row[0], "ho_offset_mm", "hand-object offset error [mm]"), (row[1], "mpjpe_mm", "MPJPE [mm]")):
            for kind, k in g.groupby("kind", sort=False):
                ax.scatter(k[col], k[s], label=kind, s=30)
            for r in g[g.kind == "source"].itertuples():
                ax.annotate(r.variant, (getattr(r, col), getattr(r, s)), textcoords="offset points", xytext=(4, 4), fontsize=8)
            r_, n = rho[s, col]
            ax.set_xlabel(label)
            ax.set_ylabel(SUCCESS[s])
            ax.set_title(f"Spearman rho = {r_:.2f} ({n} variants)")
            ax.set_ylim(-5, 105)
        row[0].legend(fontsize=7)
    a.out.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, metadata={"Software": None})
    plt.close(fig)
    atomic_write_bytes(a.out / "recon_vs_success_synth.png", lambda f: f.write(buf.getvalue()))
    text = v.to_csv(index=False, float_format="%.2f", lineterminator="\n")
    atomic_write_bytes(a.out / "recon_vs_success_synth.csv", lambda f: f.write(text.encode()))
    fmt = lambda x: "-" if not np.isfinite(x) else f"{x:.1f}"  # noqa: E731
    lines = ["# Reconstruction error vs downstream success (generated by `benchmarks/plot_recon_vs_success.py`, "
             "do not edit)", "",
             f"Commit {git_commit()[:7]}. Variants: the dose-response levels (`{a.dose.name}`) and the estimate "
             "sources scored on the tasks' own clips (see the script's docstring); replay SR@10 from "
             f"`{a.replay.name}`, PPO SR@10 from `{a.policy.name}` (mean over seeds, then tasks; the dose levels' PPO "
             "over the dose benchmark's PPO tasks). MPJPE is absolute (not root-relative) for every variant.", ""]
    for s in SUCCESS:
        for e, name in (("ho_offset_mm", "H-O offset"), ("mpjpe_mm", "MPJPE")):
            r_, n = rho[s, e]
            label = SUCCESS[s].split(" [")[0]
            lines.append(f"- Spearman rho, {name} vs {label}: **{r_:.2f}** ({n} variants)" if np.isfinite(r_)
                         else f"- {name} vs {label}: fewer than 3 variants")
    lines += ["", "| variant | kind | H-O offset [mm] | MPJPE [mm] | replay SR@10 [%] | PPO SR@10 [%] |",
              "|---|---|---:|---:|---:|---:|"]
    lines += [f"| {r.variant} | {r.kind} | {r.ho_offset_mm:.1f} | {r.mpjpe_mm:.1f} | {fmt(r.replay_sr10)} | {fmt(r.ppo_sr10)} |"
              for r in v.itertuples()]
    md = "\n".join(lines) + "\n"
    atomic_write_bytes(a.out / "recon_vs_success_synth.md", lambda f: f.write(md.encode()))
    print(md)


if __name__ == "__main__":
    main()
