"""examples/train.py end to end: the three models on a real Hopper-v5 dataset, resume, two processes, bad args."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from transformers import AutoModel, DecisionTransformerModel

import hf_s4dm
from hf_s4dm.data import collect
from hf_s4dm.evaluation import evaluate

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))
from train import main  # noqa: E402

DATASET = "test/hopper/linear-v0"


class LinearPolicy:
    """A fixed deterministic policy a = tanh(W s): its actions are learnable from the state, so the loss of a
    model that learns anything must fall."""

    name = "linear"

    def __init__(self) -> None:
        self.W = np.random.default_rng(0).normal(size=(3, 11)) * 0.5

    def reset(self, seed=None) -> None:
        pass

    def __call__(self, observation):
        return np.tanh(self.W @ observation).astype(np.float32)


@pytest.fixture(scope="module")
def minari_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    collect("Hopper-v5", LinearPolicy(), n_episodes=12, dataset_id=DATASET, seed=0, progress=False)
    yield path
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


def base_args(out: Path, model_type: str, steps: int) -> list[str]:
    return [
        "--dataset", DATASET, "--model_type", model_type, "--output_dir", str(out), "--max_steps", str(steps),
        "--per_device_train_batch_size", "16", "--learning_rate", "1e-3", "--warmup_steps", "0",
        "--logging_steps", "5", "--hidden_size", "32", "--n_layer", "2", "--d_state", "16",
        "--context_length", "10", "--eval_episodes", "2", "--disable_tqdm", "true", "--seed", "3",
    ]  # fmt: skip


def losses(out: Path) -> list[float]:
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    return [r["loss"] for r in rows if "loss" in r]


@pytest.mark.parametrize("model_type", ["s4dm", "dt", "bc"])
def test_each_model_trains_saves_and_acts(minari_dir, tmp_path, model_type):
    out = tmp_path / model_type
    final = main(base_args(out, model_type, 40) + ["--eval_strategy", "no", "--save_strategy", "no"])
    curve = losses(out)
    assert len(curve) >= 4 and curve[-1] < 0.7 * curve[0], curve
    model = AutoModel.from_pretrained(out).eval()
    expected = {
        "s4dm": hf_s4dm.S4DecisionModel,
        "dt": DecisionTransformerModel,
        "bc": hf_s4dm.BehaviorCloningModel,
    }
    assert type(model) is expected[model_type]
    cfg = model.config
    assert cfg.env_id == "Hopper-v5" and len(cfg.state_mean) == 11 and cfg.return_scale == 1000.0
    assert cfg.target_returns == [3600.0, 1800.0]
    # env, statistics and target from the checkpoint alone; the seeds of train.py's final evaluation
    result = evaluate(model, n_episodes=2, seed=10_000, progress=False)
    for rec in result.episodes:
        assert rec.length > 0 and np.isfinite(rec.episode_return) and rec.fault is None
    assert final["return_mean"] == pytest.approx(result.aggregates()["return_mean"], rel=0, abs=1e-6)


def test_resume_continues_exactly(minari_dir, tmp_path):
    """2N steps in one go == N steps, resume from the checkpoint, N more steps (same data, optimizer, RNG)."""
    args = ["--eval_strategy", "no", "--save_strategy", "steps", "--save_steps", "4", "--eval_episodes", "0"]
    main(base_args(tmp_path / "a", "s4dm", 8) + args)
    main(
        base_args(tmp_path / "b", "s4dm", 8)
        + args[:-2]
        + ["--eval_episodes", "0", "--resume_from_checkpoint", str(tmp_path / "a" / "checkpoint-4")]
    )
    a = load_file(tmp_path / "a" / "model.safetensors")
    b = load_file(tmp_path / "b" / "model.safetensors")
    c = load_file(tmp_path / "a" / "checkpoint-4" / "model.safetensors")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)  # the last N steps did change the parameters


def test_two_process_data_parallel_on_cpu(minari_dir, tmp_path):
    trace = tmp_path / "segments.jsonl"
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
           str(ROOT / "examples" / "train.py")] + base_args(tmp_path / "ddp", "s4dm", 3) + [
        "--eval_strategy", "no", "--save_strategy", "no", "--eval_episodes", "0", "--trace_segments", str(trace)]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    rows = [json.loads(line) for line in trace.read_text().splitlines()]
    seen = {r: {(x["episode"], x["start"]) for x in rows if x["rank"] == r} for r in (0, 1)}
    assert len([x for x in rows if x["rank"] == 0]) == len([x for x in rows if x["rank"] == 1]) == 3 * 16
    assert seen[0] != seen[1]
    assert (tmp_path / "ddp" / "model.safetensors").exists()


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--model_type", "gpt5"], "model_type"),
        (["--env_id", "FetchPush-v4"], "state_dim"),
        (["--env_id", "Nowhere-v0"], "unknown environment"),
        (["--context_length", "0", "--model_type", "dt"], "whole episodes"),
        (["--dataset", "no/such/dataset-v0"], "no/such/dataset-v0"),
    ],
)
def test_bad_arguments_stop_before_training(minari_dir, tmp_path, extra, message):
    out = tmp_path / "bad"
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        main(base_args(out, "s4dm", 5) + extra)
    assert not (out / "log.jsonl").exists() and not (out / "model.safetensors").exists()


def test_push_to_hub_uploads_the_checkpoint_with_its_card(minari_dir, tmp_path, monkeypatch):
    """`--push_to_hub --hub_model_id` uploads once, at the end, with the rendered card; only HTTP is mocked."""
    from huggingface_hub import HfApi, RepoUrl

    calls = {}

    def create_repo(self, repo_id, **kw):
        calls["repo"] = repo_id
        return RepoUrl(f"https://huggingface.co/{repo_id}")

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", lambda self, **kw: calls.setdefault("upload", kw))
    out = tmp_path / "push"
    main(base_args(out, "bc", 6) + ["--eval_strategy", "no", "--save_strategy", "no", "--push_to_hub", "true",
                                    "--hub_model_id", "someone/bc-hopper"])  # fmt: skip
    assert calls["repo"] == "someone/bc-hopper"
    assert Path(calls["upload"]["folder_path"]) == out and calls["upload"]["repo_id"] == "someone/bc-hopper"
    card = (out / "README.md").read_text()
    assert "reinforcement-learning" in card and "Hopper-v5" in card


def test_bad_hub_id_stops_before_training(minari_dir, tmp_path):
    out = tmp_path / "badhub"
    with pytest.raises(ValueError):
        main(base_args(out, "bc", 5) + ["--push_to_hub", "true", "--hub_model_id", "not a repo id!"])
    assert not (out / "log.jsonl").exists()
