"""PPO runs: a tiny run writes a valid results row, evaluation is reproducible, resume continues a checkpoint
(exactly as stable-baselines3's `PPO.load` would, without unpickling anything: issue 14), and the results table
survives concurrent writers."""
from __future__ import annotations

import base64
import csv
import io
import json
import multiprocessing as mp
import pathlib
import shutil
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dhoi_bench.configs import RlConfig
from dhoi_bench.core.errors import FormatError, MissingFileError
from dhoi_bench.results import RESULT_COLUMNS, append_result_row, read_results
from dhoi_bench.rl import (EVAL_SEED, PpoSettings, config_hash, evaluate_policy, load_checkpoint, make_env,
                           new_model, resolve_source, run_dir, train_policy)

TINY = PpoSettings(n_envs=2, n_steps=64, batch_size=64, n_epochs=2, eval_every=128, eval_episodes=1,
                   checkpoint_every=128)


def _cfg(tmp_path: Path, **kw) -> RlConfig:
    return RlConfig(**{"task": "relocate_mug", "source": "gt", "timesteps": 256, "seed": 3, "eval_episodes": 2,
                       "out": tmp_path / "runs", "results": tmp_path / "policy.csv", "progress": False, **kw})


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rl")
    cfg = _cfg(tmp)
    return cfg, train_policy(cfg, TINY)


def test_tiny_run_writes_a_valid_results_row(tiny_run):
    cfg, row = tiny_run
    rows = read_results(cfg.results).rows
    assert len(rows) == 1
    got = rows[0]
    assert tuple(got) == RESULT_COLUMNS
    assert (got["task"], got["source"], got["seed"], got["action_mode"], got["timesteps"], got["eval_episodes"]) == (
        "relocate_mug", "gt", 3, "residual", 256, 2)
    assert got["config_hash"] == config_hash(cfg, TINY) and len(got["config_hash"]) == 12
    assert got["commit"] == "unknown" or len(got["commit"]) == 40
    for k in ("sr10", "sr5", "sr3"):
        assert got[k] in (0.0, 0.5, 1.0)  # 2 episodes
    assert got["sr10"] >= got["sr5"] >= got["sr3"] and got["wall_time_s"] > 0
    rdir = run_dir(cfg, TINY)
    assert (rdir / "checkpoint.zip").is_file()
    assert json.loads((rdir / "state.json").read_text())["num_timesteps"] == 256
    assert list((rdir / "logs").glob("*/progress.csv"))
    evals = list(csv.DictReader(open(rdir / "evaluations.csv")))
    assert [int(e["timesteps"]) for e in evals] == [128, 256]
    assert list(evals[0]) == ["timesteps", "sr10", "sr5", "sr3", "episodes"]  # dhoi_bench.results.EVALUATION_COLUMNS
    assert [int(e["episodes"]) for e in evals] == [TINY.eval_episodes] * 2
    # kept beside the results CSV in the run directory's layout, for the budget table once runs/ is gone
    kept = Path(cfg.results).parent / "evaluations" / rdir.relative_to(cfg.out) / "evaluations.csv"
    assert kept.read_bytes() == (rdir / "evaluations.csv").read_bytes()


def test_evaluation_reproduces_the_row_from_the_checkpoint(tiny_run):
    from stable_baselines3 import PPO

    cfg, row = tiny_run
    model = PPO.load(run_dir(cfg, TINY) / "checkpoint.zip", device="cpu")
    runs = [evaluate_policy(lambda o: model.predict(o, deterministic=True)[0], cfg.task, None, cfg.action_mode,
                            cfg.eval_episodes, EVAL_SEED) for _ in range(2)]
    np.testing.assert_array_equal(runs[0]["object_to_goal"], runs[1]["object_to_goal"])
    assert all(r[k] == row[k] for r in runs for k in ("sr10", "sr5", "sr3"))


def test_resume_continues_from_the_checkpoint(tiny_run, tmp_path):
    cfg, _ = tiny_run
    longer = replace(cfg, timesteps=384, results=tmp_path / "policy.csv")
    dst = run_dir(longer, TINY)
    dst.mkdir(parents=True)
    shutil.copy(run_dir(cfg, TINY) / "checkpoint.zip", dst / "checkpoint.zip")  # as if interrupted at 256
    train_policy(longer, TINY)
    state = json.loads((dst / "state.json").read_text())
    assert state["num_timesteps"] == 384
    assert [d.name for d in (dst / "logs").iterdir()] == ["from000000256"]  # the one segment started at 256
    assert [r["timesteps"] for r in read_results(longer.results).rows] == [384]


def _venv(hp: PpoSettings = TINY):
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    return DummyVecEnv([lambda: Monitor(make_env("relocate_mug", None, "residual", training=True))] * hp.n_envs)


def _state(model) -> dict:
    return {"policy": model.policy.state_dict(), "optimizer": model.policy.optimizer.state_dict()}


def test_resume_restores_the_checkpoint_and_continues_as_ppo_load(tiny_run):
    import torch
    from stable_baselines3 import PPO

    cfg, _ = tiny_run
    ckpt = run_dir(cfg, TINY) / "checkpoint.zip"
    with zipfile.ZipFile(ckpt) as z:
        saved = torch.load(io.BytesIO(z.read("policy.pth")), weights_only=True)
        saved_opt = torch.load(io.BytesIO(z.read("policy.optimizer.pth")), weights_only=True)
    torch.set_num_threads(1)
    # each model is built, loaded and trained on before the next is built: both seed the global generators
    runs = []
    for load in ("ours", "sb3"):
        if load == "ours":
            model = new_model(_venv(), cfg, TINY)
            fresh = {k: v.clone() for k, v in model.policy.state_dict().items()}
            load_checkpoint(model, ckpt)
            assert any(not torch.equal(fresh[k], saved[k]) for k in saved)  # the load changed the weights
        else:  # the unpickling loader resume used before, on the genuine file of this test
            model = PPO.load(ckpt, env=_venv(), device="cpu")
        assert model.num_timesteps == 256 and model._n_updates == 4
        torch.testing.assert_close(model.policy.state_dict(), saved, rtol=0, atol=0)
        opt = model.policy.optimizer.state_dict()
        torch.testing.assert_close(opt["state"], saved_opt["state"], rtol=0, atol=0)
        assert opt["state"][0]["step"] > 0
        loaded = _state(model)
        model.learn(TINY.n_envs * TINY.n_steps, reset_num_timesteps=False)  # one more rollout and update
        assert model.num_timesteps == 384 and model._n_updates == 6
        runs.append((loaded, _state(model)))
    # the same state after loading, and the same continuation, bit for bit
    torch.testing.assert_close(runs[0], runs[1], rtol=0, atol=0)


class _Payload:
    """Unpickling this creates `marker`."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return pathlib.Path.touch, (pathlib.Path(self.marker),)


def _tampered(src: Path, dst: Path, member: str, payload: _Payload) -> Path:
    """A copy of checkpoint `src` whose `member` carries `payload` (in `data`: in cloudpickled fields, as SB3
    writes them, replacing genuine ones and adding one)."""
    import cloudpickle
    import torch

    dst.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            raw = zin.read(name)
            if name == member == "data":
                data = json.loads(raw)
                blob = {":type:": "<class 'function'>",
                        ":serialized:": base64.b64encode(cloudpickle.dumps(payload)).decode()}
                data.update(lr_schedule=blob, policy_kwargs=blob, observation_space=blob, extra=blob)
                raw = json.dumps(data).encode()
            elif name == member:
                obj = torch.load(io.BytesIO(raw), weights_only=True)
                obj["evil"] = payload
                buf = io.BytesIO()
                torch.save(obj, buf)
                raw = buf.getvalue()
            zout.writestr(name, raw)
    return dst


@pytest.mark.parametrize("member", ["policy.pth", "policy.optimizer.pth"])
def test_resume_refuses_a_pickle_payload_in_the_weights(tiny_run, tmp_path, member):
    cfg, _ = tiny_run
    marker = tmp_path / "payload_ran"
    longer = replace(cfg, timesteps=384, results=tmp_path / "policy.csv")
    _tampered(run_dir(cfg, TINY) / "checkpoint.zip", run_dir(longer, TINY) / "checkpoint.zip", member,
              _Payload(marker))
    with pytest.raises(FormatError, match=rf"checkpoint.zip: {member} holds a pickled global .*getattr.*; nothing in "
                                          "the checkpoint was run"):
        train_policy(longer, TINY)
    assert not marker.exists(), "the payload ran"
    assert not longer.results.exists()


@pytest.mark.parametrize("member", ["data", "pytorch_variables.pth"])
def test_resume_ignores_a_pickle_payload_elsewhere(tiny_run, tmp_path, member):
    import torch
    from stable_baselines3.common.save_util import json_to_data

    cfg, _ = tiny_run
    marker = tmp_path / "payload_ran"
    ckpt = _tampered(run_dir(cfg, TINY) / "checkpoint.zip", tmp_path / "tampered.zip", member, _Payload(marker))
    model = new_model(_venv(), cfg, TINY)
    load_checkpoint(model, ckpt)
    assert not marker.exists(), "the payload ran"
    assert model.num_timesteps == 256
    with zipfile.ZipFile(ckpt) as z:  # the control: SB3's own decoding of that member would have run it
        raw = z.read(member)
    json_to_data(raw.decode()) if member == "data" else torch.load(io.BytesIO(raw), weights_only=False)
    assert marker.exists()


def test_resume_refuses_a_checkpoint_of_other_settings(tiny_run):
    cfg, _ = tiny_run
    other = replace(TINY, n_steps=128)
    with pytest.raises(FormatError, match=r"other settings \(n_steps 64 != 128\)"):
        load_checkpoint(new_model(_venv(other), cfg, other), run_dir(cfg, TINY) / "checkpoint.zip")


def test_named_source_missing_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(MissingFileError, match="dhoi-bench reconstruct"):
        resolve_source("dynamichoi")
    with pytest.raises(MissingFileError, match="neither"):
        resolve_source(str(tmp_path / "nowhere"))
    assert resolve_source("gt") is None


def _row(i: int, writer: int) -> dict:
    return {"task": "relocate_mug", "source": f"dir,with \"quotes\" {writer}", "seed": i, "action_mode": "residual",
            "timesteps": 1000 + i, "timesteps_run": 2048, "wall_time_s": 1.5 * i, "commit": "x" * 40, "config_hash": f"{writer:02d}{i:010d}",
            "sr10": 0.5, "sr5": 0.25, "sr3": 0.125, "eval_episodes": 8}


def _writer(path: str, writer: int, n: int) -> None:
    for i in range(n):
        append_result_row(Path(path), _row(i, writer))


def test_concurrent_writers_never_corrupt_the_table(tmp_path):
    path = tmp_path / "results" / "policy.csv"
    n, ctx = 300, mp.get_context("fork")
    procs = [ctx.Process(target=_writer, args=(str(path), w, n)) for w in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    lines = path.read_text().splitlines()
    assert len(lines) == 1 + 2 * n and lines[0] == ",".join(RESULT_COLUMNS)
    rows = read_results(path).rows
    assert len(rows) == 2 * n
    for w in range(2):
        mine = [r for r in rows if r["source"] == f"dir,with \"quotes\" {w}"]
        assert [r["seed"] for r in mine] == list(range(n))  # each writer's rows complete and in order
        assert all(r == {**_row(r["seed"], w), "wall_time_s": round(1.5 * r["seed"], 1)} for r in mine)


def test_a_foreign_header_is_refused(tmp_path):
    path = tmp_path / "policy.csv"
    path.write_text("a,b\n1,2\n")
    with pytest.raises(FormatError, match="header"):
        append_result_row(path, _row(0, 0))


def test_video_without_an_encoder_is_skipped_with_a_message(tmp_path, monkeypatch, capsys):
    import imageio.v2

    from dhoi_bench import rl

    def no_encoder(*args, **kwargs):
        raise RuntimeError("no ffmpeg")

    monkeypatch.setattr(imageio.v2, "get_writer", no_encoder)
    assert rl._write_video(tmp_path / "eval.mp4", [np.zeros((8, 8, 3), np.uint8)]) is None
    assert "no mp4 encoder" in capsys.readouterr().out and not (tmp_path / "eval.mp4").exists()
