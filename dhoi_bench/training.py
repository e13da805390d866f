"""Training of the DynamicHOI refinement network on a DexYCB-layout dataset (`dhoi-bench train`).

Data: the train subset of `cfg.split` (GT camera-frame trajectories), estimates y from
`SimulatedEstimator(cfg.estimator_profile)`, windows of `cfg.window` frames every `cfg.stride`. Physics losses
(L_dyn, L_act) are built from `dhoi_bench.core.physics.physics_loss` when enabled with a positive weight. Works under
`torchrun --nproc_per_node K -m dhoi_bench.cli train ...` without changes (see `dhoi_bench.core.model.train`).
"""
from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from dhoi_bench.configs import TrainConfig

BUILTIN_DATA = Path(__file__).resolve().parents[1] / "data" / "synth"


def build_pairs(cfg: TrainConfig):
    """(pairs, clips): ClipPair per train clip (GT, estimate, object keypoints, image size, the cached
    features when `cfg.features` is set, and the cached hand keypoints with `cfg.hand_keypoints`)."""
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.inputs.estimators import SimulatedEstimator
    from dhoi_bench.core.errors import ValidationError
    from dhoi_bench.core.inputs.features import find_features, load_features
    from dhoi_bench.core.inputs.hand_keypoints import find_hand_keypoints, load_hand_keypoints
    from dhoi_bench.core.world.objects import keypoints
    from dhoi_bench.core.model.train import ClipPair

    if cfg.hand_keypoints and cfg.features is None:
        raise ValidationError("train --hand-keypoints reads FEATURES/hand_keypoints: give --features DIR (cached by "
                              "`dhoi-bench data features`)")

    root = Path(cfg.root) if cfg.root is not None else BUILTIN_DATA
    data = DexYCB(root, split=cfg.split, subset="train")
    # Several independent estimate realisations per clip: one fixed noise draw per clip is memorised.
    estimators = [SimulatedEstimator(cfg.estimator_profile, seed=cfg.seed + 1000 * k) for k in range(cfg.estimate_seeds)]
    n = len(data) if cfg.max_clips is None else min(cfg.max_clips, len(data))
    pairs, clips, kp_cache = [], [], {}
    for i in tqdm(range(n), desc="estimates", unit="clip", disable=not cfg.progress):
        clip = data[i]
        if clip.object_name not in kp_cache:
            kp_cache[clip.object_name] = keypoints(clip.object_mesh())
        hand_occ, obj_occ = estimators[0].occlusion(clip)
        feats = None if cfg.features is None else load_features(find_features(cfg.features, clip.clip_id))[0]
        hkp = None if not cfg.hand_keypoints else load_hand_keypoints(find_hand_keypoints(cfg.features, clip.clip_id))[0]
        for est in estimators:
            pairs.append(ClipPair(clip.trajectory, est.estimate(clip, hand_occlusion=hand_occ, object_occlusion=obj_occ),
                                  kp_cache[clip.object_name], (clip.width, clip.height), feats, hkp))
            clips.append(clip)
    return pairs, clips


STATS_FIELDS = ("prior", "prior_nu", "act_forces", "act_prior_split")
"""The TrainConfig fields the physics statistics depend on besides the pairs: runs on the same pairs that are
equal in them fit equal statistics (`build_physics`'s cache)."""


def build_physics(cfg: TrainConfig, pairs, clips, cache: dict | None = None):
    """(PhysicsFn or None, pairs): the physics terms over `pairs` (contexts per clip, statistics fitted on the
    GT clips and their estimates: L_dyn scales from the estimates' errors, the residual actuation prior; None when
    both terms are off or weighted 0), and the pairs with GT contact flags filled from geometry
    (`physics_loss.geometric_contact`) where the dataset has none.

    `cache`: a dict owned by the caller for runs on the very same `pairs` and `clips` (e.g. ablation variants of
    one seed): the contexts and GT contact are computed once into it, and the statistics once per value of
    `STATS_FIELDS` (each run still saves its own physics_stats.npz)."""
    use_dyn = cfg.use_dyn and cfg.lambda_dyn > 0
    use_act = cfg.use_act and cfg.lambda_act > 0
    if not (use_dyn or use_act):
        return None, pairs
    import torch

    from dhoi_bench.core.model.train import make_physics_fn
    from dhoi_bench.core.physics.physics_stats import fit_physics_stats
    from dhoi_bench.core.physics.prior import PriorConfig
    from dhoi_bench.core.state import trajectory_to_state

    cache = {} if cache is None else cache
    if "inputs" not in cache:
        cache["inputs"] = _physics_inputs(pairs, clips)
    contexts, states, contacts, pairs_c = cache["inputs"]
    key = tuple(getattr(cfg, f) for f in STATS_FIELDS)
    if key not in cache:
        # L_dyn scales and the residual actuation prior come from the input estimates' errors (one entry per pair).
        estimates = [trajectory_to_state(p.est, as_tensor=True, dtype=torch.float64) for p in pairs_c]
        cache[key] = fit_physics_stats([states[c.clip_id] for c in clips], contexts, [contacts[c.clip_id] for c in clips],
                                       PriorConfig(family=cfg.prior, nu=cfg.prior_nu), estimates=estimates,
                                       act_forces=cfg.act_forces, split_loaded=cfg.act_prior_split)
    stats = cache[key]
    stats.save(Path(cfg.out) / "physics_stats.npz")
    return make_physics_fn(contexts, stats, use_dyn=use_dyn, use_act=use_act, dyn_penalty=cfg.dyn_penalty), pairs_c


def _physics_inputs(pairs, clips):
    """(contexts per pair, GT state per clip id, GT contact per clip id, pairs with GT contact filled): the
    configuration-independent part of `build_physics`."""
    from dataclasses import replace

    import torch

    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.physics.physics_loss import geometric_contact, make_context
    from dhoi_bench.core.state import trajectory_to_state
    from dhoi_bench.core.world.objects import get_spec

    layers = {side: ManoLayer(load_mano(None, side)) for side in ("right", "left")}
    by_clip: dict = {}
    for p, c in zip(pairs, clips):
        if c.clip_id not in by_clip:
            by_clip[c.clip_id] = make_context(layers[p.gt.side], p.gt, c.object_mesh(), get_spec(c.object_name).mass_kg)
    contexts = [by_clip[c.clip_id] for c in clips]
    # GT-only quantities once per clip (a clip appears once per estimate draw).
    first = {}
    for k, c in enumerate(clips):
        first.setdefault(c.clip_id, k)
    states, contacts = {}, {}
    for cid, k in first.items():
        states[cid] = trajectory_to_state(pairs[k].gt, as_tensor=True, dtype=torch.float64)
        gt_contact = pairs[k].gt.contact
        contacts[cid] = (geometric_contact(states[cid], by_clip[cid]) if gt_contact is None
                         else torch.as_tensor(gt_contact))
    pairs = [replace(p, gt=p.gt.replace(contact=contacts[c.clip_id].numpy())) for p, c in zip(pairs, clips)]
    return contexts, states, contacts, pairs


def run_training(cfg: TrainConfig) -> dict:
    """Build the clip pairs and physics terms of `cfg`, train, and return `train`'s result with 'clips' and
    'windows' added (checkpoint and logs under `cfg.out`)."""
    from dhoi_bench.core.model.train import WindowDataset, train

    pairs, clips = build_pairs(cfg)
    physics, pairs = build_physics(cfg, pairs, clips)
    dataset = WindowDataset(pairs, cfg.window, cfg.stride)
    return {**train(cfg, dataset, physics=physics), "clips": len(pairs), "windows": len(dataset)}
