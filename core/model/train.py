"""Training of the refinement network (paper Eq. total_loss) and windowed inference over whole clips.

Glossary: B batch, T window length (frames), D = 108 state dims, N diffusion steps.

Loss: L = L_diff + lambda_d L_dyn + lambda_a L_act. L_diff (Eq. ldiff) is `diffusion_loss`: the squared error of
x0_hat against x0 in units of `state_scale` (rot6d entries as they are, translations in units of
`DiffusionConfig.trans_scale` [m]), averaged within each of the four groups (hand rot6d, hand translation, object
rot6d, object translation) over valid frames, and summed over the groups. The physics terms come from a
pluggable `PhysicsFn(x_pred, x_gt, batch) -> {"l_dyn", "l_act"}` (see `make_physics_fn`); without one, training
uses L_diff only.

Determinism and resume: every step draws its diffusion steps and noise from a generator seeded by (seed, step,
rank), and batches come from a `DistributedSampler` (seeded, `set_epoch`) cut into consecutive batches, so step k
sees the same data and noise whether or not the run was interrupted. Checkpoints (`core.model.checkpoint`;
atomic: written to a temporary file, then renamed) hold model, optimizer, scheduler, step, the torch / numpy /
python RNG states and the configs.

DDP: when the environment has WORLD_SIZE > 1 (torchrun, or a launcher that sets RANK / WORLD_SIZE /
MASTER_ADDR / MASTER_PORT), `train` initialises the process group (nccl on CUDA, gloo on CPU), shards the data with
the `DistributedSampler` and wraps the model in DDP; rank 0 writes checkpoints and logs.
"""
from __future__ import annotations

import csv
import math
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

from dhoi_bench.core.model.checkpoint import load_checkpoint, restore_rng, save_checkpoint
from dhoi_bench.core.model.diffusion import Diffusion, DiffusionConfig, Sampler
from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.model.network import ModelConfig, RefineCond, RefinementNet
from dhoi_bench.core.state import (HAND_ROT6D, HAND_TRANS, OBJ_ROT6D, OBJ_TRANS, state_scale, state_to_trajectory,
                                   trajectory_to_state)
from dhoi_bench.core.trajectory import HOITrajectory

__all__ = ["ClipPair", "WindowDataset", "ClipCond", "PhysicsFn", "diffusion_loss", "make_physics_fn",
           "model_config_from", "diffusion_config_from", "train", "refine_clip", "window_starts", "LOG_NAME",
           "CKPT_NAME"]

LOG_NAME = "train_log.csv"
CKPT_NAME = "checkpoint.pt"
NONFINITE_NAME = "nonfinite_steps.csv"  # steps skipped for a non-finite loss or gradient (`_log_nonfinite`)
LOG_FIELDS = ("step", "epoch", "lr", "loss", "l_diff", "l_dyn", "l_act", "grad_norm", "seconds")
# PhysicsFn(x_pred (B, T, D), x_gt (B, T, D), batch) -> {"l_dyn": scalar, "l_act": scalar}
PhysicsFn = Callable[[torch.Tensor, torch.Tensor, Mapping[str, torch.Tensor]], Mapping[str, torch.Tensor]]


# ------------------------------------------------------------------------------------------------ data
@dataclass(frozen=True)
class ClipPair:
    """One training clip: GT `gt` and framewise estimate `est` (same frames), canonical object keypoints (9, 3)
    [m], the image size (width, height) [px] or None, the cached visual features (T, C, h, w) float16 of
    its frames or None (visual grounding off), and the detected 2D hand keypoints (T, 21, 2) [px] or None."""

    gt: HOITrajectory
    est: HOITrajectory
    keypoints: np.ndarray
    image_size: tuple[int, int] | None = None
    features: np.ndarray | None = None
    hand_keypoints: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.gt.num_frames != self.est.num_frames:
            raise ShapeError(f"ClipPair {self.gt.clip_id}: GT has {self.gt.num_frames} frames, the estimate "
                             f"{self.est.num_frames}")
        if self.features is not None and (self.features.ndim != 4 or len(self.features) != self.gt.num_frames):
            raise ShapeError(f"ClipPair {self.gt.clip_id}: features {self.features.shape}, expected "
                             f"({self.gt.num_frames}, C, h, w)")
        if self.hand_keypoints is not None and self.hand_keypoints.shape != (self.gt.num_frames, 21, 2):
            raise ShapeError(f"ClipPair {self.gt.clip_id}: hand_keypoints {self.hand_keypoints.shape}, expected "
                             f"({self.gt.num_frames}, 21, 2)")


def window_starts(T: int, window: int, stride: int) -> list[int]:
    """Start frames of windows of `window` frames every `stride` covering [0, T) (the last one ends at T);
    [0] when T <= window (the clip is then padded)."""
    if window < 1 or stride < 1:
        raise ValidationError(f"window {window} and stride {stride} must be >= 1")
    if T <= window:
        return [0]
    starts = list(range(0, T - window + 1, stride))
    if starts[-1] != T - window:
        starts.append(T - window)
    return starts


def _pad_edge(x: torch.Tensor, length: int) -> torch.Tensor:
    """Repeat the last frame (dim 0) up to `length` frames."""
    if x.shape[0] >= length:
        return x
    return torch.cat([x, x[-1:].expand((length - x.shape[0],) + x.shape[1:])], dim=0)


class WindowDataset(Dataset):
    """Fixed-length windows over clips. Items are dicts of tensors: x0 (T, D), y (T, D), valid (T,) bool (GT
    valid, False on padding), contact (T,) bool, betas (10,) (of the estimate), keypoints (9, 3), K (3, 3),
    image_size (2,), is_left () bool, clip () long (index into `pairs`), start () long, features
    (T, C, h, w) float32 and hand_keypoints (T, 21, 2) when the pairs carry them (all or none must)."""

    def __init__(self, pairs: Sequence[ClipPair], window: int = 32, stride: int = 16) -> None:
        if not pairs:
            raise ValidationError("WindowDataset: no clips")
        self.pairs, self.window, self.stride = list(pairs), window, stride
        self._x0 = [trajectory_to_state(p.gt, as_tensor=True) for p in self.pairs]
        self._y = [trajectory_to_state(p.est, as_tensor=True) for p in self.pairs]
        self.index = [(c, s) for c, p in enumerate(self.pairs) for s in window_starts(p.gt.num_frames, window, stride)]
        dims = {None if p.features is None else p.features.shape[1:] for p in self.pairs}
        if len(dims) > 1:
            raise ValidationError(f"WindowDataset: the clips' features differ in presence or shape ({dims}); give "
                                  "every clip features from one encoder, or none")
        self.feature_dim = None if None in dims else int(next(iter(dims))[0])
        if len({p.hand_keypoints is None for p in self.pairs}) > 1:
            raise ValidationError("WindowDataset: some clips carry hand keypoints and some do not; give them to "
                                  "every clip or to none")

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        c, s = self.index[i]
        p, W = self.pairs[c], self.window
        T = p.gt.num_frames
        e = min(s + W, T)
        valid = torch.ones(T, dtype=torch.bool) if p.gt.valid is None else torch.as_tensor(p.gt.valid)
        contact = torch.zeros(T, dtype=torch.bool) if p.gt.contact is None else torch.as_tensor(p.gt.contact)
        pad = torch.zeros(W, dtype=torch.bool)
        pad[: e - s] = True
        K = torch.eye(3) if p.est.K is None else torch.as_tensor(p.est.K, dtype=torch.float32)
        size = torch.zeros(2) if p.image_size is None else torch.as_tensor(p.image_size, dtype=torch.float32)
        item = {
            "x0": _pad_edge(self._x0[c][s:e], W), "y": _pad_edge(self._y[c][s:e], W),
            "valid": _pad_edge(valid[s:e], W) & pad, "contact": _pad_edge(contact[s:e], W) & pad,
            "betas": torch.as_tensor(p.est.betas, dtype=torch.float32),
            "keypoints": torch.as_tensor(p.keypoints, dtype=torch.float32), "K": K, "image_size": size,
            "is_left": torch.tensor(p.est.side == "left"), "clip": torch.tensor(c), "start": torch.tensor(s),
        }
        if p.features is not None:
            item["features"] = _pad_edge(torch.from_numpy(p.features[s:e]).float(), W)
        if p.hand_keypoints is not None:
            item["hand_keypoints"] = _pad_edge(torch.from_numpy(p.hand_keypoints[s:e]).float(), W)
        return item


def collate(items: Sequence[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def batch_cond(batch: Mapping[str, torch.Tensor]) -> RefineCond:
    return RefineCond(batch["betas"], batch["keypoints"], batch["is_left"], batch["K"], batch.get("features"),
                      batch["image_size"], batch.get("hand_keypoints"))


# ------------------------------------------------------------------------------------------------ loss
def diffusion_loss(x_pred: torch.Tensor, x_gt: torch.Tensor, scale: torch.Tensor,
                   valid: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """L_diff (Eq. ldiff, d_x in rotation and translation spaces). x_pred, x_gt (B, T, D); scale (D,);
    valid (B, T) bool. Returns {"l_diff", "hand_rot", "hand_trans", "obj_rot", "obj_trans"}."""
    err = ((x_pred - x_gt) / scale.to(x_pred)) ** 2  # (B, T, D)
    w = torch.ones(err.shape[:2], dtype=err.dtype, device=err.device) if valid is None else valid.to(err.dtype)
    denom = w.sum().clamp(min=1.0)
    out = {}
    for name, sl in (("hand_rot", HAND_ROT6D), ("hand_trans", HAND_TRANS), ("obj_rot", OBJ_ROT6D),
                     ("obj_trans", OBJ_TRANS)):
        out[name] = (err[..., sl].mean(-1) * w).sum() / denom
    out["l_diff"] = out["hand_rot"] + out["hand_trans"] + out["obj_rot"] + out["obj_trans"]
    return out


def make_physics_fn(contexts: Sequence[Any], stats: Any, use_dyn: bool = True, use_act: bool = True,
                    terms: Callable | None = None, dyn_penalty: str = "charbonnier") -> PhysicsFn:
    """Adapter from `dhoi_bench.core.physics.physics_loss.physics_terms(x_pred, x_gt, contexts, contact_gt, stats,
    use_dyn, use_act, dyn_penalty=)` to a `PhysicsFn`: `contexts[i]` is the PhysicsContext of `WindowDataset.pairs[i]`.
    Physics is evaluated in float64 (the dynamics' precision) and returned in the prediction's dtype. The GT
    dynamics of each window (clip, start) are computed once and kept (a window's GT never changes): about a
    fifth of a physics step saved."""
    if terms is None:
        from dhoi_bench.core.physics.physics_loss import clip_dynamics, physics_terms as terms
    else:
        clip_dynamics = None
    cache: dict[tuple[int, int], dict[str, torch.Tensor]] = {}

    def gt_of(x_gt, c: int, s: int, ctx):
        if (c, s) not in cache:
            with torch.no_grad():
                cache[(c, s)] = {k: v.detach() for k, v in clip_dynamics(x_gt, ctx).items()}
        return cache[(c, s)]

    def fn(x_pred, x_gt, batch):
        ids = [int(c) for c in batch["clip"]]
        ctx = [contexts[c] for c in ids]
        kw = {}
        if clip_dynamics is not None:
            starts = [int(s) for s in batch["start"]]
            kw["gt_dynamics"] = [gt_of(x_gt[b].double(), c, s, ctx[b]) for b, (c, s) in enumerate(zip(ids, starts))]
        out = terms(x_pred.double(), x_gt.double(), ctx, batch["contact"], stats, use_dyn=use_dyn, use_act=use_act,
                    dyn_penalty=dyn_penalty, **kw)
        return {k: v.to(x_pred.dtype) for k, v in out.items()}
    return fn


# ------------------------------------------------------------------------------------------------ configs
def model_config_from(cfg: Any, feature_dim: int | None = None) -> ModelConfig:
    """ModelConfig from a TrainConfig (fields geometric, grounding, grounding_tokens, interaction, width, layers,
    heads, smooth_window, hand_keypoints); `feature_dim` = C of the training features (None: no features,
    ModelConfig's default)."""
    extra = {} if feature_dim is None else {"feature_dim": feature_dim}
    return ModelConfig(geometric=cfg.geometric, grounding=cfg.grounding, interaction=cfg.interaction,
                       grounding_tokens=cfg.grounding_tokens,
                       hand_keypoint_tokens=bool(getattr(cfg, "hand_keypoints", False)),
                       width=cfg.width, layers=cfg.layers, heads=cfg.heads,
                       smooth_window=cfg.smooth_window, **extra)


def diffusion_config_from(cfg: Any) -> DiffusionConfig:
    return DiffusionConfig(steps=cfg.diffusion_steps, kappa=cfg.kappa)


# ------------------------------------------------------------------------------------------------ training
def _dist_env() -> tuple[int, int, bool]:
    """(rank, world_size, initialised_here) from WORLD_SIZE / RANK; inits the process group when needed."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, False
    import torch.distributed as dist
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), False
    backend = "nccl" if torch.cuda.is_available() and os.environ.get("DHOI_DIST_BACKEND") != "gloo" else "gloo"
    dist.init_process_group(backend=backend, init_method="env://")
    return dist.get_rank(), dist.get_world_size(), True


def _lr_lambda(warmup: int, total: int, floor: float = 0.05) -> Callable[[int], float]:
    def f(s: int) -> float:
        if s < warmup:
            return (s + 1) / warmup
        frac = min(1.0, (s - warmup) / max(1, total - warmup))
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * frac))
    return f


def _step_generator(seed: int, step: int, rank: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + step * 7919 + rank * 104_729) % (2 ** 63))


def _log_nonfinite(path: Path, step: int, batch: dict, n: torch.Tensor, losses: dict) -> None:
    """Append the windows (clip index into the dataset's pairs, start frame), diffusion steps and loss values
    of a skipped non-finite step to `path` (CSV), then warn."""
    import warnings
    new = not path.is_file()
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(["step", "clips", "starts", "diffusion_steps", *losses])
        w.writerow([step, " ".join(map(str, batch["clip"].tolist())), " ".join(map(str, batch["start"].tolist())),
                    " ".join(map(str, n.tolist())), *(f"{float(v.detach()):.6g}" for v in losses.values())])
    warnings.warn(f"training step {step}: non-finite loss or gradient, update skipped (windows in {path})",
                  RuntimeWarning, stacklevel=2)


def _truncate_log(path: Path, step: int) -> None:
    """Keep the rows of an existing log up to `step` (a resumed run re-logs the steps after its checkpoint)."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, LOG_FIELDS)
        w.writeheader()
        w.writerows(rows)


def train(cfg: Any, dataset: WindowDataset, physics: PhysicsFn | None = None, stop_after: int | None = None,
          device: str | None = None) -> dict[str, Any]:
    """Train f_theta on `dataset` as `cfg` (a `dhoi_bench.configs.TrainConfig`) says; writes cfg.out /
    {checkpoint.pt, train_log.csv}. Resumes from cfg.out / checkpoint.pt when cfg.resume and it exists.
    `stop_after`: stop (after checkpointing) once this many steps are done, as an interruption would.
    Returns {"model": the (unwrapped) model, "diffusion", "history": [per-step dicts of floats, this rank],
    "step": last step, "rank", "world_size"}."""
    rank, world, own_pg = _dist_env()
    dev = torch.device(device or cfg.device)
    if dev.type == "cuda" and world > 1:
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", rank)))
        torch.cuda.set_device(dev)
    out = Path(cfg.out)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    mcfg, dcfg = model_config_from(cfg, dataset.feature_dim), diffusion_config_from(cfg)
    model = RefinementNet(mcfg).to(dev)
    diffusion = Diffusion(dcfg)
    scale = state_scale(dcfg.trans_scale).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg.warmup, cfg.steps))
    step = 0
    ckpt = out / CKPT_NAME
    if cfg.resume and ckpt.is_file():
        ck = load_checkpoint(ckpt, map_location=dev)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        step = int(ck["step"])
        restore_rng(ck["rng"])
    net: torch.nn.Module = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP
        net = DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None, find_unused_parameters=True)
    sampler = DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=True, seed=cfg.seed, drop_last=False)
    per_rank = len(sampler)
    bs = min(cfg.batch_size, per_rank)
    spe = max(1, per_rank // bs)
    log_path = out / LOG_NAME
    writer = tb = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        _truncate_log(log_path, step)
        new = not log_path.is_file()
        log_file = open(log_path, "a", newline="")
        writer = csv.DictWriter(log_file, LOG_FIELDS)
        if new:
            writer.writeheader()
        try:
            from torch.utils.tensorboard import SummaryWriter
            tb = SummaryWriter(str(out / "tb"))
        except ImportError:  # TensorBoard is optional
            tb = None
    from tqdm import tqdm
    bar = tqdm(total=cfg.steps, initial=step, disable=rank != 0 or not cfg.progress, desc="train", leave=False)
    history: list[dict[str, float]] = []
    epoch_cached, order = -1, []
    use_phys = physics is not None and (cfg.use_dyn or cfg.use_act)
    t0 = time.time()
    net.train()
    try:
        while step < cfg.steps and (stop_after is None or step < stop_after):
            epoch, k = divmod(step, spe)
            if epoch != epoch_cached:
                sampler.set_epoch(epoch)
                order, epoch_cached = list(sampler), epoch
            batch = collate([dataset[i] for i in order[k * bs:(k + 1) * bs]])
            batch = {key: v.to(dev) for key, v in batch.items()}
            g = _step_generator(cfg.seed, step, rank)
            B = batch["x0"].shape[0]
            n = diffusion.draw_steps(B, g, cfg.step_sampling).to(dev)
            z = diffusion.q_sample(batch["x0"], batch["y"], n, generator=g)
            x_pred = net(z, batch["y"], n, batch_cond(batch))
            terms = diffusion_loss(x_pred, batch["x0"], scale, batch["valid"])
            loss = terms["l_diff"]
            l_dyn = l_act = torch.zeros((), device=dev)
            if use_phys:
                phys = physics(x_pred, batch["x0"], batch)
                l_dyn, l_act = phys.get("l_dyn", l_dyn), phys.get("l_act", l_act)
                if cfg.use_dyn:
                    loss = loss + cfg.lambda_dyn * l_dyn
                if cfg.use_act:
                    loss = loss + cfg.lambda_act * l_act
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            if bool(torch.isfinite(gn)) and bool(torch.isfinite(loss.detach())):
                opt.step()
            else:  # one non-finite batch must not poison the weights: skip it and say which windows it held
                opt.zero_grad(set_to_none=True)
                if rank == 0:
                    _log_nonfinite(out / NONFINITE_NAME, step + 1, batch, n,
                                   {"l_diff": terms["l_diff"], "l_dyn": l_dyn, "l_act": l_act})
                    # the prediction alone reproduces the physics terms' gradient offline (`physics(x_pred, ...)`)
                    torch.save({"x_pred": x_pred.detach().cpu(), "clip": batch["clip"].cpu(),
                                "start": batch["start"].cpu()}, out / f"nonfinite_step{step + 1}.pt")
            sched.step()
            step += 1
            rec = {"step": step, "epoch": epoch, "lr": opt.param_groups[0]["lr"], "loss": float(loss.detach()),
                   "l_diff": float(terms["l_diff"].detach()), "l_dyn": float(l_dyn.detach()),
                   "l_act": float(l_act.detach()),
                   "grad_norm": float(gn), "seconds": round(time.time() - t0, 3)}
            history.append(rec)
            bar.update(1)
            if rank == 0:
                if step % cfg.log_every == 0 or step == cfg.steps:
                    writer.writerow(rec)
                    log_file.flush()
                    if tb is not None:
                        for key in ("loss", "l_diff", "l_dyn", "l_act", "lr"):
                            tb.add_scalar(key, rec[key], step)
                    bar.set_postfix(loss=f"{rec['loss']:.4f}")
            if step % cfg.ckpt_every == 0 or step == cfg.steps or step == stop_after:
                if rank == 0:
                    save_checkpoint(ckpt, model, opt, sched, step, cfg, mcfg, dcfg)
                if world > 1:
                    import torch.distributed as dist
                    dist.barrier()
    finally:
        bar.close()
        if rank == 0:
            log_file.close()
            if tb is not None:
                tb.close()
        if own_pg:
            import torch.distributed as dist
            dist.destroy_process_group()
    return {"model": model, "diffusion": diffusion, "history": history, "step": step, "rank": rank,
            "world_size": world}


# ------------------------------------------------------------------------------------------------ inference
@dataclass(frozen=True)
class ClipCond:
    """Conditioning of one whole clip for `refine_clip`: canonical object keypoints (9, 3) [m]; optional
    per-frame features (T, C, h, w) and the image size (width, height) [px] they cover; optional detected 2D
    hand keypoints (T, 21, 2) [px]."""

    keypoints: np.ndarray
    features: torch.Tensor | None = None
    image_size: tuple[int, int] | None = None
    hand_keypoints: torch.Tensor | None = None


@torch.no_grad()
def refine_clip(model: RefinementNet, y_traj: HOITrajectory, cond: ClipCond | None, diffusion: Diffusion,
                window: int = 32, stride: int = 16, sampler: Sampler = "posterior", seed: int = 0,
                batch_size: int = 16) -> HOITrajectory:
    """Refine a whole clip: windows of `window` frames every `stride` (the last one ending at the clip's end;
    a clip shorter than a window is edge-padded), each sampled with `diffusion.sample`, overlapping frames
    averaged with a Hann taper over each window (frames near a window's edge, where it sees one-sided context,
    count less), rot6d re-orthonormalised. Deterministic for a given `seed`. Returns y_traj with refined poses."""
    if cond is None:
        from dhoi_bench.core.world.objects import keypoints, load_object
        cond = ClipCond(keypoints(load_object(y_traj.object_name)))
    dev = next(model.parameters()).device
    was_training = model.training
    model.eval()
    T = y_traj.num_frames
    y = trajectory_to_state(y_traj, as_tensor=True).to(dev)
    starts = window_starts(T, window, stride)
    acc = torch.zeros_like(y)
    cnt = torch.zeros(T, 1, device=dev)
    pos = torch.arange(window, dtype=y.dtype, device=dev)
    taper = (0.5 - 0.5 * torch.cos(2 * math.pi * (pos + 0.5) / window)).clamp(min=1e-3)[:, None]  # (window, 1)
    g = torch.Generator().manual_seed(seed)
    K = torch.eye(3) if y_traj.K is None else torch.as_tensor(y_traj.K, dtype=torch.float32)
    size = torch.zeros(2) if cond.image_size is None else torch.as_tensor(cond.image_size, dtype=torch.float32)
    for b0 in range(0, len(starts), batch_size):
        chunk = starts[b0:b0 + batch_size]
        ys = torch.stack([_pad_edge(y[s:s + window], window) for s in chunk])
        feats = None
        if cond.features is not None:
            feats = torch.stack([_pad_edge(cond.features[s:s + window], window) for s in chunk]).to(dev, torch.float32)
        hkp = None
        if cond.hand_keypoints is not None:
            hkp = torch.stack([_pad_edge(torch.as_tensor(cond.hand_keypoints[s:s + window]), window)
                               for s in chunk]).to(dev, torch.float32)
        B = len(chunk)
        rc = RefineCond(torch.as_tensor(y_traj.betas, dtype=torch.float32).expand(B, 10).to(dev),
                        torch.as_tensor(cond.keypoints, dtype=torch.float32).expand(B, -1, 3).to(dev),
                        torch.full((B,), y_traj.side == "left", device=dev), K.expand(B, 3, 3).to(dev), feats,
                        size.expand(B, 2).to(dev), hkp)
        x = diffusion.sample(lambda z, yy, n: model(z, yy, n, rc), ys, sampler=sampler, generator=g)
        for i, s in enumerate(chunk):
            e = min(s + window, T)
            acc[s:e] += taper[: e - s] * x[i, : e - s]
            cnt[s:e] += taper[: e - s]
    model.train(was_training)
    return state_to_trajectory((acc / cnt).cpu().double(), y_traj)
