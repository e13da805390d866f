"""`dhoi-bench viz recon|retarget` (dhoi_bench/viz): video layout, the overlay's geometry, robot replay, errors."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dhoi_bench.cli import main

W, H = 320, 240  # the fixture's image size


@pytest.fixture(scope="session")
def estimates(tiny_synth, tmp_path_factory) -> Path:
    """Simulated framewise estimates of every fixture clip, as a trajectory source."""
    out = tmp_path_factory.mktemp("viz_estimates") / "input"
    assert main(["data", "estimates", "--root", str(tiny_synth), "--subset", "all", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def short_clip(tiny_synth):
    """The fixture's shortest clip (an `HOIClip`)."""
    from dhoi_bench.core.data.dexycb import DexYCB

    return min(DexYCB(tiny_synth, subset="all"), key=lambda c: c.num_frames)


def _read_video(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    return np.asarray(iio.imread(path))  # (N, H, W, 3)


def test_recon_mp4_has_every_frame_and_one_panel_per_source(tiny_synth, estimates, short_clip, tmp_path, capsys):
    out = tmp_path / "recon.mp4"
    assert main(["viz", "recon", "--root", str(tiny_synth), "--clip", short_clip.clip_id, "--sources", "gt", "input",
                 "input2", "--source-dirs", str(estimates), str(estimates), "--out", str(out), "--no-progress"]) == 0
    video = _read_video(out)
    assert video.shape == (short_clip.num_frames, H, 3 * W, 3)
    gt, est, est2 = (video[:, 20:, k * W:(k + 1) * W].astype(float) for k in range(3))  # below the captions
    assert np.abs(est - est2).mean() < 2.0           # the same source twice: the same pixels (up to the codec)
    assert np.abs(gt - est).mean() > 2 * np.abs(est - est2).mean()  # another source: other pixels
    assert "frames/s" in capsys.readouterr().out


def test_recon_png_strip_rows_are_the_chosen_frames(tiny_synth, estimates, short_clip, tmp_path):
    from PIL import Image

    out = tmp_path / "strip.png"
    assert main(["viz", "recon", "--root", str(tiny_synth), "--clip", short_clip.clip_id, "--sources", "gt", "input",
                 "--source-dirs", str(estimates), "--frames", "0", str(short_clip.num_frames // 2),
                 str(short_clip.num_frames - 1), "--out", str(out), "--no-progress"]) == 0
    with Image.open(out) as im:
        assert im.size == (2 * W, 3 * H)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.mark.parametrize("width", [W, W // 2])
def test_gt_overlay_lies_on_the_datasets_hand_mask(short_clip, estimates, width):
    """The GT source's rendered hand covers the hand pixels of the dataset's segmentation (label 255, written by
    core/data/dexycb_writer.py), also at half the image size (scaled intrinsics); the estimate's covers them less."""
    from PIL import Image

    from dhoi_bench.core.trajectory import load_source
    from dhoi_bench.viz.recon import HAND_LABEL, ReconViz

    est = load_source(estimates).load(short_clip.clip_id)
    viz = ReconViz(short_clip, [("gt", short_clip.trajectory), ("input", est)], width=width)
    areas = [(short_clip.seg(f) == 255).sum() for f in range(0, short_clip.num_frames, 10)]
    f = 10 * int(np.argmax(areas))
    mask = short_clip.seg(f) == 255
    if width != W:
        small = Image.fromarray(mask.astype(np.uint8) * 255).resize((width, viz.height), Image.BILINEAR)
        mask = np.asarray(small) > 127
    assert viz.height == width * H // W and mask.sum() > 100
    gt_panel, est_panel = viz.panels(f)
    iou_gt, iou_est = _iou(gt_panel.seg == HAND_LABEL, mask), _iou(est_panel.seg == HAND_LABEL, mask)
    assert iou_gt > 0.9 and iou_est < iou_gt - 0.1, (iou_gt, iou_est)


@pytest.fixture(scope="session")
def viz_cache(tmp_path_factory) -> Path:
    """A cache root (CoACD parts, robot references) shared by the robot tests (set as DHOI_BENCH_CACHE)."""
    return tmp_path_factory.mktemp("viz_cache")


def _task_of(clip) -> str:
    from dhoi_bench.envs.tasks import TASKS

    return next(t for t, name in TASKS.items() if name == clip.object_name)


def _save_untrained_policy(run_dir: Path, task: str, source: Path) -> None:
    """An untrained PPO checkpoint of `rl`'s network shape (tanh MLPs, smaller), as `rl` saves one."""
    import torch
    from stable_baselines3 import PPO

    from dhoi_bench.envs import make_task

    env = make_task(task, source=source)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, device="cpu", seed=0,
                policy_kwargs=dict(net_arch=dict(pi=[32, 16], vf=[32]), activation_fn=torch.nn.Tanh, log_std_init=-1.6))
    run_dir.mkdir(parents=True)
    model.save(run_dir / "checkpoint.zip")
    env.close()


def test_retarget_video_shows_a_moving_robot_and_the_policy(estimates, short_clip, viz_cache, tmp_path, monkeypatch):
    monkeypatch.setenv("DHOI_BENCH_CACHE", str(viz_cache))
    task = _task_of(short_clip)
    run_dir = tmp_path / "rl" / task / "input" / "seed0-test"
    _save_untrained_policy(run_dir, task, estimates)
    out = tmp_path / "retarget.mp4"
    # A process of its own: MuJoCo aborts a process that opens a rendering context after one failed there (as
    # `mujoco.Renderer` does in other tests without a display), see dhoi_bench/viz/robot.py.
    proc = subprocess.run([sys.executable, "-m", "dhoi_bench.cli", "viz", "retarget", "--source", str(estimates),
                           "--task", task, "--clip-id", short_clip.clip_id, "--policy", str(run_dir), "--out", str(out),
                           "--no-progress"], capture_output=True, text=True, timeout=300)
    if proc.returncode == 2 and "no OpenGL context" in proc.stderr:
        pytest.skip(f"no offscreen OpenGL here: {proc.stderr.strip()}")
    assert proc.returncode == 0, proc.stderr
    assert "frames/s" in proc.stdout
    video = _read_video(out)
    n, h, w, _ = video.shape
    assert (h, w) == (H, 3 * W) and n >= short_clip.num_frames
    human, robot, policy = (video[:, 20:, k * W:(k + 1) * W].astype(float) for k in range(3))
    steps = [np.abs(x[1:] - x[:-1]).mean(axis=(1, 2, 3)) for x in (human, robot, policy)]
    assert np.abs(robot[short_clip.num_frames // 2] - robot[0]).mean() > 1.0  # the robot moves
    assert (steps[1] > 0.05).sum() > short_clip.num_frames // 3                # in most frames
    assert (steps[2] > 0.05).sum() > 10 and (steps[0] > 0.05).sum() > 10       # so do the policy and the human


class _Touch:
    """Unpickling this creates `marker` (what a hostile checkpoint entry could do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_policy_checkpoint_with_foreign_pickles_is_refused_unread(estimates, short_clip, viz_cache, tmp_path,
                                                                  monkeypatch):
    import base64
    import json
    import pickle
    import zipfile

    from dhoi_bench.core.errors import FormatError
    from dhoi_bench.envs import make_task
    from dhoi_bench.viz.robot import load_policy

    monkeypatch.setenv("DHOI_BENCH_CACHE", str(viz_cache))
    task = _task_of(short_clip)
    good, bad, marker = tmp_path / "good", tmp_path / "bad", tmp_path / "marker"
    _save_untrained_policy(good, task, estimates)
    env = make_task(task, source=estimates)
    obs, _ = env.reset(seed=0)
    assert load_policy(good, env)(obs).shape == env.action_space.shape
    bad.mkdir()
    with zipfile.ZipFile(good / "checkpoint.zip") as src, zipfile.ZipFile(bad / "checkpoint.zip", "w") as dst:
        for name in src.namelist():
            blob = src.read(name)
            if name == "data":
                data = json.loads(blob)
                data["evil"] = {":type:": "<class 'object'>",
                                ":serialized:": base64.b64encode(pickle.dumps(_Touch(marker))).decode()}
                blob = json.dumps(data).encode()
            dst.writestr(name, blob)
    with pytest.raises(FormatError, match="evil"):
        load_policy(bad, env)
    assert not marker.exists()
    env.close()


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("dhoi-bench: error:") and "\n" not in err, err
    return err


def test_unknown_clip_lists_valid_ones(tiny_synth, short_clip, tmp_path, capsys):
    assert main(["viz", "recon", "--root", str(tiny_synth), "--clip", "nope", "--sources", "gt",
                 "--out", str(tmp_path / "x.mp4")]) == 2
    err = _one_line_error(capsys)
    assert "'nope'" in err and short_clip.clip_id in err


@pytest.mark.parametrize("case", ["missing source", "count mismatch", "clip not in source", "bad suffix",
                                  "out under a file", "out is a directory", "frame out of range"])
def test_bad_recon_input_is_one_line_and_exit_2(case, tiny_synth, estimates, short_clip, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    empty = tmp_path / "empty_source"
    empty.mkdir()
    (empty / "source.json").write_text('{"name": "empty", "method": "none"}')
    args = {"missing source": ["--sources", "gt", "dynamichoi", "--recon-dir", str(tmp_path / "runs")],
            "count mismatch": ["--sources", "gt", "a", "b", "--source-dirs", str(estimates)],
            "clip not in source": ["--sources", "gt", "empty", "--source-dirs", str(empty)],
            "bad suffix": ["--sources", "gt", "--out", str(tmp_path / "x.gif")],
            "out under a file": ["--sources", "gt", "--out", str(tmp_path / "file" / "x.mp4")],
            "out is a directory": ["--sources", "gt", "--out", str(tmp_path / "d.mp4")],
            "frame out of range": ["--sources", "gt", "--frames", "0", str(short_clip.num_frames)]}[case]
    (tmp_path / "d.mp4").mkdir()
    if "--out" not in args:
        args += ["--out", str(tmp_path / "x.png")]
    assert main(["viz", "recon", "--root", str(tiny_synth), "--clip", short_clip.clip_id, *args]) == 2
    err = _one_line_error(capsys)
    expect = {"missing source": "dynamichoi", "count mismatch": "--source-dirs",
              "clip not in source": short_clip.clip_id,
              "bad suffix": "'.gif'", "out under a file": "file", "out is a directory": "directory",
              "frame out of range": "--frames"}[case]
    assert expect in err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("case", ["missing source", "missing policy", "bad suffix", "unknown task"])
def test_bad_retarget_input_is_one_line_and_exit_2(case, tmp_path, capsys):
    args = {"missing source": ["--source", str(tmp_path / "nowhere")],
            "missing policy": ["--policy", str(tmp_path / "no_run")],
            "bad suffix": ["--out", str(tmp_path / "x.png")],
            "unknown task": ["--task", "relocate_banana"]}[case]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "x.mp4")]
    assert main(["viz", "retarget", *args]) == 2
    err = _one_line_error(capsys)
    assert {"missing source": "nowhere", "missing policy": "no_run", "bad suffix": "'.png'",
            "unknown task": "relocate_banana"}[case] in err
