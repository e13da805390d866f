"""`dhoi-bench train` + `dhoi-bench reconstruct` end to end on a tiny generated dataset."""
from __future__ import annotations

import json

import pytest

from dhoi_bench.cli import main


@pytest.fixture(scope="module")
def tiny_split(tmp_path_factory):
    """3 subjects x 5 sequences (s0: 12 train, 2 val, 1 test sequences), one 64x48 camera, not rendered."""
    root = tmp_path_factory.mktemp("split")
    assert main(["data", "synth", "--out", str(root), "--subjects", "3", "--sequences", "5", "--cameras", "1",
                 "--width", "64", "--height", "48", "--no-render", "--seed", "7"]) == 0
    return root


def test_train_then_reconstruct(tiny_split, tmp_path):
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.eval.evaluate import evaluate, object_info_from_meshes
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.trajectory import load_source

    run = tmp_path / "train"
    assert main(["train", "--root", str(tiny_split), "--out", str(run), "--max-clips", "3", "--steps", "3",
                 "--width", "16", "--layers", "1", "--heads", "2", "--batch-size", "2", "--no-progress"]) == 0
    out = tmp_path / "rec"
    assert main(["reconstruct", "--root", str(tiny_split), "--checkpoint", str(run / "checkpoint.pt"),
                 "--out", str(out), "--json", str(tmp_path / "m.json")]) == 0
    result = json.loads((tmp_path / "m.json").read_text())
    assert set(result["rows"]) >= {"input estimates", "DynamicHOI"} and result["inference_fps"] > 0
    gts = [c.trajectory for c in DexYCB(tiny_split, split="s0", subset="test")]
    for name in ("input", "smoothing", "dynamichoi"):
        src = load_source(out / name)
        assert sorted(src.clip_ids) == sorted(g.clip_id for g in gts)
    layers = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
    inputs = load_source(out / "input")
    direct = evaluate([inputs.load(g.clip_id) for g in gts], gts, layers, object_info_from_meshes(tiny_split))
    for key, value in direct.items():
        assert result["rows"]["input estimates"][key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


def _write_feature_cache(root, out, dim=4):
    """Random (F, dim, 3, 4) float16 maps per clip in the `cache_features` file format (the tiny split has no
    renders to encode)."""
    import numpy as np

    from dhoi_bench.core.data.dexycb import DexYCB

    out.mkdir()
    rng = np.random.default_rng(0)
    for clip in DexYCB(root, split="s0", subset="all"):
        np.savez(out / f"{clip.clip_id}__fake_v1__000000000000.npz",
                 features=rng.normal(size=(clip.num_frames, dim, 3, 4)).astype(np.float16),
                 clip_id=np.array(clip.clip_id), encoder_id=np.array("fake_v1"), weights_hash=np.array("0" * 12),
                 image_size=np.array([clip.width, clip.height]), dim=np.array(dim), patch=np.array(16))


def test_grounding_checkpoint_needs_and_reads_features(tiny_split, tmp_path):
    feats = tmp_path / "features"
    _write_feature_cache(tiny_split, feats)
    run = tmp_path / "train"
    assert main(["train", "--root", str(tiny_split), "--out", str(run), "--features", str(feats), "--max-clips", "2",
                 "--steps", "2", "--width", "16", "--layers", "1", "--heads", "2", "--batch-size", "2",
                 "--no-progress"]) == 0
    args = ["reconstruct", "--root", str(tiny_split), "--checkpoint", str(run / "checkpoint.pt"), "--out",
            str(tmp_path / "rec")]
    assert main(args) == 2  # trained with grounding, and ROOT/features does not exist: a clear error
    assert main(args + ["--features", str(feats)]) == 0
    meta = json.loads((tmp_path / "rec" / "metrics.json").read_text())
    assert meta["features"] == str(feats) and meta["sampler"] == "posterior"
    assert main(args + ["--features", str(feats), "--sampler", "mean", "--out", str(tmp_path / "rec_mean")]) == 0
    assert json.loads((tmp_path / "rec_mean" / "metrics.json").read_text())["sampler"] == "mean"


def test_shipped_checkpoint_grounds_on_the_default_encoder():
    """The asset `dhoi-bench reconstruct` loads: inference-only, trained with grounding on the default encoder's
    features (so `make demo` caches those), and its config names no machine-specific path."""
    from dhoi_bench.reconstruct import default_checkpoint
    from dhoi_bench.core.inputs.default_encoder import DefaultEncoder
    from dhoi_bench.core.model.checkpoint import load_checkpoint

    ck = load_checkpoint(default_checkpoint())
    assert "optimizer" not in ck and ck["step"] == ck["config"]["steps"]
    assert ck["model_config"]["grounding"] and ck["model_config"]["feature_dim"] == DefaultEncoder().dim
    assert ck["config"]["features"] and not any(str(v).startswith("/") for v in ck["config"].values())


def test_reconstruct_on_corrupt_estimates_is_one_line(tiny_split, tmp_path, capsys):
    est = tmp_path / "est"
    assert main(["data", "estimates", "--root", str(tiny_split), "--out", str(est)]) == 0
    capsys.readouterr()
    victim = sorted(est.glob("*.npz"))[0]
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    victim.write_bytes(bytes(raw))
    rc = main(["reconstruct", "--root", str(tiny_split), "--estimates", str(est), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and victim.name in err and "corrupt" in err


def test_estimates_with_defaults_cover_what_reconstruct_reads(tiny_split, tmp_path, capsys):
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.trajectory import load_source

    est = tmp_path / "est"
    assert main(["data", "estimates", "--root", str(tiny_split), "--out", str(est)]) == 0
    wanted = {c.clip_id for subset in ("val", "test") for c in DexYCB(tiny_split, split="s0", subset=subset)}
    assert set(load_source(est).clip_ids) == wanted
    (est / f"{sorted(wanted)[0]}.npz").unlink()
    capsys.readouterr()
    rc = main(["reconstruct", "--root", str(tiny_split), "--estimates", str(est), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "--subset eval" in err and "no estimates for 1 of" in err
