"""Physics-aware refinement of robot references (`envs.refine`): the shift, its search, its seeds and its bounds."""
from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", message=".*reward functions were updated.*")

import dhoi_bench.envs as E  # noqa: E402
import dhoi_bench.envs.tasks  # noqa: E402,F401
from dhoi_bench.envs import refine as RF  # noqa: E402
from dhoi_bench.retarget import adroit as A  # noqa: E402
from dhoi_bench.retarget import constants as C  # noqa: E402

SMALL = RF.RefineConfig(iterations=1, samples=4, elite=2, seeds=1)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("dhoi-cache-refine")


@pytest.fixture(scope="module")
def mug(cache_dir):
    return E.load_reference("relocate_mug", cache_dir=cache_dir, refine=None)


def test_shifted_moves_only_the_arm_translations_and_keeps_the_keypoints_consistent(mug):
    d = np.array([0.003, -0.002, 0.001])
    out = RF.shifted(mug, d)
    idx = [C.ADROIT_JOINTS.index(n) for n in RF.SHIFT_JOINTS]
    np.testing.assert_allclose(out.robot_qpos[:, idx] - mug.robot_qpos[:, idx], np.broadcast_to(d, (mug.num_frames, 3)),
                               atol=1e-12)
    rest = [i for i in range(C.N_JOINTS) if i not in idx]
    np.testing.assert_array_equal(out.robot_qpos[:, rest], mug.robot_qpos[:, rest])
    model, _ = A.hand_model()
    np.testing.assert_allclose(out.robot_keypoints, A.forward_sites(model, out.robot_qpos,
                                                                    A.site_ids(model, C.ROBOT_KEYPOINT_SITES)), atol=1e-12)
    # the slides are the arm's translations: every keypoint moves by the same vector, |d| long
    moved = out.robot_keypoints - mug.robot_keypoints
    np.testing.assert_allclose(moved, np.broadcast_to(moved[0, 0], moved.shape), atol=1e-9)
    assert np.linalg.norm(moved[0, 0]) == pytest.approx(np.linalg.norm(d), rel=1e-9)


def test_refinement_never_worsens_its_cost_and_records_what_it_did(mug, cache_dir):
    """A reference pushed 4 mm off its grasp: the search's pick costs no more than no shift (it is kept only
    if it is better), its cost is reproducible from the returned reference, and `source` records the shift."""
    bad = RF.shifted(mug, np.array([0.0, 0.0, 0.004]))
    out, rep = E.tasks.refine_task_reference("relocate_mug", bad, SMALL, cache_dir)
    assert rep.cost <= rep.cost_unrefined
    assert 1 <= rep.rollouts <= 1 + SMALL.iterations * SMALL.samples
    assert np.all(np.abs(rep.shift) <= SMALL.max_shift + 1e-12)
    assert "refined: shift" in out.source and out.source.startswith(bad.source)
    env = E.make_task("relocate_mug", out, config=E.RelocateConfig(action_mode="residual"))
    assert RF.cost(env, SMALL.seeds) == pytest.approx(rep.cost, abs=1e-9)
    assert out.realizability.penetration_max_mm <= 2.0


def test_candidates_deeper_than_the_penetration_bound_are_not_rolled_out(mug, cache_dir, monkeypatch):
    from dhoi_bench.retarget import realizability as RZ

    monkeypatch.setitem(RZ.LIMITS, "penetration_max_mm", -1.0)  # every candidate, d = 0 too, is too deep
    out, rep = E.tasks.refine_task_reference("relocate_mug", mug, SMALL, cache_dir)
    assert rep.rollouts == 0 and not rep.shift.any()
    np.testing.assert_array_equal(out.robot_qpos, mug.robot_qpos)


def test_refinement_seeds_are_disjoint_from_the_scored_and_periodic_episodes():
    from dhoi_bench.rl import EVAL_SEED, PERIODIC_EVAL_SEED

    blocks = sorted([EVAL_SEED, PERIODIC_EVAL_SEED, RF.REFINE_SEED])
    assert all(b - a >= 100_000 for a, b in zip(blocks, blocks[1:]))


def test_default_references_are_refined_and_cached_by_the_refinement_settings(cache_dir):
    ref = E.load_reference("relocate_mug", cache_dir=cache_dir)
    assert "refined: shift" in ref.source
    other = E.load_reference("relocate_mug", cache_dir=cache_dir, refine=dataclasses.replace(SMALL, seed=1))
    files = sorted(p.name for p in (cache_dir / "references").glob("relocate_mug-*.npz"))
    assert len(files) == 3, files  # unrefined (fixture), default refinement, SMALL with seed 1
    assert "refined: shift" in other.source


@pytest.mark.parametrize("bad", [dict(iterations=0), dict(samples=2, elite=3), dict(max_shift=-1.0),
                                 dict(shift_std=float("nan")), dict(seeds=True)])
def test_refine_config_rejects_bad_settings(bad):
    from dhoi_bench.core.errors import ValidationError

    with pytest.raises(ValidationError):
        RF.RefineConfig(**bad)
