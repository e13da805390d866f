"""Physics-aware refinement of a robot reference: search a small rigid shift of the hand that makes the
reference execute in MuJoCo (a sampling-based stage in the spirit of SPIDER, with a fixed budget per clip).

A kinematic reference can be right to 2 mm and still fail in simulation: a grasp whose fingers land a little
early on one side pushes the object away while it closes (`leaderboards/replay_perturbed_synth.md`: a 2 mm /
1 degree hand error flips the mustard bottle and the clamp between 0 and 100 %). So, per reference:

1. candidates: a constant shift d (3,) [m] of the arm's translation joints (ARTx, ARTy, ARTz), applied to every
   frame (the whole hand trajectory moves rigidly relative to the object; `shifted`), after which the fingers of
   every frame from the closure on are kept out of the object as the retargeting keeps them
   (`retarget.closure.limit_penetration`, fingers only: the shift moves the palm, the fingertips stay on the
   surface); d = 0 is always a candidate, and one that breaks the realizability limits (2 mm penetration, 2
   fingertips touching at the grasp frame) never is;
2. each candidate is rolled out open loop (zero residual, evaluation mode) in the task's env for `seeds` start
   poses drawn from `REFINE_SEED` on (disjoint from the scored evaluation episodes, `dhoi_bench.rl.EVAL_SEED`,
   and the periodic ones, `PERIODIC_EVAL_SEED`), scored by `cost`: the object's final distance to the goal plus
   its mean distance to the reference's object over the episode [m];
3. cross-entropy search: `iterations` rounds of `samples` candidates from N(mean, std) clipped to +-`max_shift`
   per axis, the `elite` best refit the mean and std (std starts at `shift_std`); the best candidate overall
   wins, and only if it beats d = 0.

The budget per clip is `iterations` x `samples` + 1 rollouts of `seeds` episodes each (default 2 x 8 + 1 = 17 x
2 = 34 episodes, 1-8 s on one core). `max_shift` (5 mm) bounds what the stage can hide: it can absorb a few
millimetres of reconstruction error, not the 10-40 mm of the dose-response levels.

Glossary: T frames, J = 30 joints.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from dhoi_bench.core.errors import ValidationError
import dhoi_bench.retarget.constants as C

#: First reset seed of the refinement's rollouts (the scored episodes start at 1_000_000, the periodic
#: evaluations during training at 2_000_000).
REFINE_SEED = 3_000_000
#: The shifted joints: the arm's translations.
SHIFT_JOINTS: tuple[str, ...] = C.ARM_JOINTS[:3]
#: Version of what the refinement computes, in every cached reference's key and every rl config hash (with
#: `RefineConfig`): bump it with any change to its result. 2: the fingers-only penetration limit and the
#: rejection of unrealizable candidates (commit 7a60a50), whose references were cached and trained on under the
#: old key until this version existed.
REFINE_VERSION = 2


@dataclass(frozen=True)
class RefineConfig:
    """Budget and search space of the refinement (module docstring).

    Attributes:
        iterations, samples, elite: of the cross-entropy search; seeds: start poses per rollout.
        shift_std: [m] initial standard deviation of the shift per axis; max_shift: [m] its bound per axis.
        seed: of the sampling.
    """

    iterations: int = 2
    samples: int = 8
    elite: int = 3
    seeds: int = 2
    shift_std: float = 0.003
    max_shift: float = 0.005
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("iterations", "samples", "elite", "seeds"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValidationError(f"RefineConfig.{name}: got {v!r}, expected an integer >= 1")
        if self.elite > self.samples:
            raise ValidationError(f"RefineConfig: elite {self.elite} > samples {self.samples}")
        for name in ("shift_std", "max_shift"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValidationError(f"RefineConfig.{name}: got {v}, expected a finite value >= 0")


@dataclass(frozen=True)
class Refinement:
    """What the refinement did: the chosen shift (3,) [m], its cost and that of d = 0 [m], and the candidates
    rolled out (those pressing deeper than the penetration bound are not)."""

    shift: np.ndarray
    cost: float
    cost_unrefined: float
    rollouts: int


def shifted(ref, shift: np.ndarray):
    """`ref` (a `RobotReference`) with the arm's translation joints moved by `shift` (3,) [m] in every frame,
    within their ranges, and its keypoints recomputed by forward kinematics."""
    from dhoi_bench.retarget.adroit import forward_sites, hand_model, joint_ranges, site_ids

    model, _ = hand_model()
    idx = [C.ADROIT_JOINTS.index(n) for n in SHIFT_JOINTS]
    rng = joint_ranges(model)[idx]
    q = np.array(ref.robot_qpos, dtype=np.float64, copy=True)
    q[:, idx] = np.clip(q[:, idx] + np.asarray(shift, dtype=np.float64), rng[:, 0], rng[:, 1])
    kp = forward_sites(model, q, site_ids(model, C.ROBOT_KEYPOINT_SITES))
    return dataclasses.replace(ref, robot_qpos=q, robot_keypoints=kp)


def cost(env, seeds: int) -> float:
    """Mean over `seeds` zero-residual episodes (reset seeds REFINE_SEED + i) of the object's final distance to
    the goal plus its mean distance to the reference's object [m]."""
    total = 0.0
    for i in range(seeds):
        env.reset(seed=REFINE_SEED + i)
        done, err, n = False, 0.0, 0
        while not done:
            _, _, term, trunc, info = env.step(np.zeros(C.N_JOINTS))
            done = term or trunc
            err, n = err + info["object_error"], n + 1
        total += info["object_to_goal"] + err / max(n, 1)
    return total / seeds


def refine_reference(ref, make_env, parts, config: RefineConfig = RefineConfig()):
    """(refined `RobotReference`, `Refinement`): the reference with the best shift of the search (module
    docstring), or unshifted where no candidate beats d = 0; its `source` records the shift and the costs.

    Args:
        ref: the reference; make_env: reference -> the task's env in residual action mode, evaluation mode
            (`envs.tasks.refine_task_reference` binds it); parts: the object's collision geometry (convex parts,
            in the object frame as the reference's object pose places it).

    A candidate whose shifted reference presses the hand deeper into the object than the realizability bound or
    leaves fewer fingertips touching it at the grasp frame (`retarget.realizability.LIMITS`, on the collision
    geometry) is not rolled out; the
    returned reference's realizability report carries its own penetration and fingertips in contact (the IK's
    fingertip errors are the unshifted reference's).
    """
    from dhoi_bench.retarget.realizability import LIMITS

    depth = _Depth(parts, ref.object_mirrored)
    rollouts = 0

    def candidate(d: np.ndarray):
        return depth.limited(shifted(ref, d)) if d.any() else ref

    def evaluate(d: np.ndarray) -> float:
        nonlocal rollouts
        c = candidate(d)
        if depth.penetration_mm(c) > LIMITS["penetration_max_mm"] or depth.tips_in_contact(c) < LIMITS["tips_in_contact"]:
            return np.inf
        rollouts += 1
        env = make_env(candidate(d))
        if env.config.action_mode != "residual" or env.config.training:
            raise ValidationError("refine_reference: make_env must give a residual-mode env in evaluation mode")
        try:
            return cost(env, config.seeds)
        finally:
            env.close()

    rng = np.random.default_rng([config.seed, 12])
    zero = np.zeros(3)
    c0 = evaluate(zero)
    best_d, best_c = zero, c0
    mean, std = zero, np.full(3, config.shift_std)
    for _ in range(config.iterations):
        ds = np.clip(mean + std * rng.standard_normal((config.samples, 3)), -config.max_shift, config.max_shift)
        cs = np.array([evaluate(d) for d in ds])
        order = np.argsort(cs)
        if cs[order[0]] < best_c:
            best_d, best_c = ds[order[0]], float(cs[order[0]])
        top = order[: config.elite]
        elite = ds[top][np.isfinite(cs[top])]
        if len(elite):
            mean, std = elite.mean(axis=0), elite.std(axis=0) + 1e-4
        else:  # every candidate pressed too deep: search closer to the reference
            std = 0.5 * std
    if best_c >= c0:
        best_d, best_c = zero, c0
    report = Refinement(shift=best_d, cost=best_c, cost_unrefined=c0, rollouts=rollouts)
    shift_mm = " ".join(f"{1e3 * v:+.1f}" for v in best_d)
    out = candidate(best_d)
    if best_d.any() and ref.realizability is not None:
        out = dataclasses.replace(out, realizability=dataclasses.replace(
            ref.realizability, penetration_max_mm=depth.penetration_mm(out), tips_in_contact=depth.tips_in_contact(out)))
    return dataclasses.replace(out, source=f"{ref.source} (refined: shift [{shift_mm}] mm, cost {c0:.3f} -> "
                                          f"{best_c:.3f} m)"), report


class _Depth:
    """Penetration and fingertip contact of a task's references, on the object's collision geometry."""

    def __init__(self, parts, mirrored: bool) -> None:
        from dhoi_bench.retarget.adroit import hand_object_model

        if mirrored:
            parts = [(np.asarray(v) * np.array([-1.0, 1.0, 1.0]), np.asarray(f)[:, ::-1].copy()) for v, f in parts]
        self.ho = hand_object_model(parts)

    def limited(self, ref):
        """`ref` with the fingers of every frame from its closure on kept out of the object as the retargeting
        keeps them (fingers-only `retarget.closure.limit_penetration` at the contact targets' depth)."""
        from dhoi_bench.retarget.closure import Clearances, ClosureConfig, limit_penetration

        if ref.closure_start is None:
            return ref
        cc = ClosureConfig()
        frames = range(ref.closure_start + 1, ref.num_frames)
        q = limit_penetration(Clearances(self.ho), ref.robot_qpos, ref.object_pose, frames,
                              cc.contact_depth - cc.contact_band, cc, base=False)
        return shifted(dataclasses.replace(ref, robot_qpos=q), np.zeros(3))

    def penetration_mm(self, ref) -> float:
        """Deepest penetration of the hand into the object over the reference's frames [mm] (0 if none)."""
        from dhoi_bench.retarget.adroit import hand_object_distance

        return max(0.0, -1e3 * float(hand_object_distance(self.ho, ref.robot_qpos, ref.object_pose).min()))

    def tips_in_contact(self, ref) -> int:
        """Distal phalanges within `realizability.CONTACT_TOLERANCE` of the object at the grasp frame."""
        from dhoi_bench.retarget.closure import DISTAL_GEOMS, Clearances
        from dhoi_bench.retarget.realizability import CONTACT_TOLERANCE

        g = ref.grasp_step if ref.grasp_step is not None else min(ref.pregrasp_step + 1, ref.num_frames - 1)
        c = Clearances(self.ho).at(ref.robot_qpos[g], ref.object_pose[g])[0]
        return int(np.sum(c[: len(DISTAL_GEOMS)] <= CONTACT_TOLERANCE))
