"""Model cards and hub push, on a checkpoint folder made by a real (tiny) examples/train.py run."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import matplotlib.image
import pytest
from huggingface_hub import HfApi, ModelCard, metadata_load
from huggingface_hub.hf_api import RepoUrl
from huggingface_hub.utils import filter_repo_objects

from hf_s4dm.hub import PUSH_IGNORE_PATTERNS, push_checkpoint, render_model_card, write_model_card
from hf_s4dm.plots import plot_training_curves

ROOT = Path(__file__).resolve().parents[1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """output_dir of a 6-step S4DM training run on 10 random-policy Hopper-v5 episodes, evaluated twice."""
    tmp = tmp_path_factory.mktemp("hub")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(tmp / "minari"))
    from hf_s4dm.data import collect

    collect("Hopper-v5", "random", n_episodes=10, dataset_id="t/hopper/random-v0", progress=False, seed=0)
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        from train import main

        out = tmp / "run"
        main(
            [
                "--dataset", "t/hopper/random-v0", "--output_dir", str(out), "--overwrite_output_dir",
                "--mode", "diag", "--init", "lin", "--hidden_size", "32", "--n_layer", "1", "--d_state", "8",
                "--context_length", "10", "--validation_episodes", "0.2",
                "--max_steps", "6", "--eval_steps", "3", "--save_steps", "3", "--logging_steps", "1",
                "--eval_episodes", "2", "--per_device_train_batch_size", "4",
            ]
        )  # fmt: skip
    finally:
        sys.path.remove(str(ROOT / "examples"))
    yield out
    mp.undo()


def last_evaluation(run: Path) -> dict[float, dict]:
    """target_return -> aggregates of the last record per target at the last step of rollouts.jsonl."""
    records = [json.loads(line) for line in (run / "rollouts.jsonl").read_text().splitlines() if line.strip()]
    last_step = max(r["step"] for r in records)
    return {r["target_return"]: r["aggregates"] for r in records if r["step"] == last_step}


def test_card_metadata_matches_the_last_evaluation(run_dir):
    config = json.loads((run_dir / "config.json").read_text())
    expected = last_evaluation(run_dir)
    assert len(expected) == len(config["target_returns"]) == 2

    path = write_model_card(run_dir, dataset_id="t/hopper/random-v0")
    assert path == run_dir / "README.md"
    meta = metadata_load(path)
    assert meta["library_name"] == "transformers"
    for tag in ("reinforcement-learning", "offline-rl", "hf_s4dm", "s4", config["env_id"]):
        assert tag in meta["tags"], tag
    assert "behavior-cloning" not in meta["tags"]

    (entry,) = meta["model-index"]
    results = entry["results"]
    assert {r["task"]["type"] for r in results} == {"reinforcement-learning"}
    assert {r["dataset"]["name"] for r in results} == {config["env_id"]}
    metrics = [m for r in results for m in r["metrics"]]
    rewards = {m["config"]: m["value"] for m in metrics if m["type"] == "mean_reward"}
    for target, agg in expected.items():
        value = rewards[f"target_return={target:g}"]
        mean, std = (float(x) for x in value.split(" +/- "))
        assert mean == pytest.approx(agg["return_mean"], abs=0.005)
        assert std == pytest.approx(agg["return_std"], abs=0.005)
    scores = [m["value"] for m in metrics if m["type"] == "normalized_score"]
    assert scores == pytest.approx([round(a["normalized_score"], 2) for a in expected.values()], abs=0.01)
    assert not [m for m in metrics if m["type"] == "success_rate"]  # Hopper: no success rate

    # the loaded card carries the same results through huggingface_hub's own parser
    card = ModelCard.load(path)
    assert card.data.model_name == entry["name"]
    assert {r.metric_type for r in card.data.eval_results} == {"mean_reward", "normalized_score"}

    text = card.text
    assert "![Training curves" in text and "(training_curves.png)" in text
    assert "`diag`" in text and "| state size (`d_state`) | 8 |" in text
    assert "Walker2d-v5's foot friction" in text  # D4RL scores appear, so the v5-vs-v2 caveat does
    assert "trust_remote_code=True" in text  # S4DM ships its source files
    assert "(10 episodes" in text  # dataset size read from the local Minari dataset
    for target in expected:
        assert f"| {target:g} |" in text

    png = run_dir / "training_curves.png"
    assert png.read_bytes()[:8] == PNG_SIGNATURE
    height, width, _ = matplotlib.image.imread(png).shape
    assert width > height > 100


def test_push_uploads_the_checkpoint_with_its_card(run_dir, monkeypatch):
    calls = {}

    def create_repo(self, repo_id, **kwargs):
        calls["create_repo"] = {"repo_id": repo_id, **kwargs}
        return RepoUrl(f"https://huggingface.co/{repo_id}")

    def upload_folder(self, *, repo_id, folder_path, ignore_patterns=None, **kwargs):
        # what huggingface_hub's upload_folder would send: the folder's files filtered by the same patterns
        files = sorted(str(p.relative_to(folder_path)) for p in Path(folder_path).rglob("*") if p.is_file())
        uploaded = list(filter_repo_objects(files, ignore_patterns=ignore_patterns))
        calls["upload_folder"] = {"repo_id": repo_id, "files": uploaded, "ignore": ignore_patterns, **kwargs}

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    (run_dir / "README.md").unlink(missing_ok=True)

    url = push_checkpoint(run_dir, "someone/s4dm-hopper", private=True, token="hf_test", dataset_id="t/x")
    assert url == "https://huggingface.co/someone/s4dm-hopper"
    assert calls["create_repo"]["private"] is True and calls["create_repo"]["exist_ok"] is True
    upload = calls["upload_folder"]
    assert upload["repo_id"] == "someone/s4dm-hopper" and upload["token"] == "hf_test"
    files = upload["files"]
    for name in ("README.md", "config.json", "model.safetensors", "modeling_s4dm.py", "training_curves.png"):
        assert name in files, name
    assert any(p.name.startswith("checkpoint-") for p in run_dir.iterdir())  # they exist ...
    assert not [f for f in files if f.startswith("checkpoint-") or f == "training_args.bin"]  # ... but stay
    assert 'AutoModel.from_pretrained("someone/s4dm-hopper")' in (run_dir / "README.md").read_text()
    assert upload["ignore"] == PUSH_IGNORE_PATTERNS


@pytest.mark.parametrize("repo_id", ["not a repo", "a/b/c", "owner/-bad-", ""])
def test_push_rejects_a_bad_repo_id_before_any_request(run_dir, monkeypatch, repo_id):
    def fail(*args, **kwargs):
        raise AssertionError("no hub request may be made for a bad repo_id")

    monkeypatch.setattr(HfApi, "create_repo", fail)
    monkeypatch.setattr(HfApi, "upload_folder", fail)
    with pytest.raises(ValueError, match="repo_id"):
        push_checkpoint(run_dir, repo_id)


def test_missing_files(run_dir, tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="config.json"):
        render_model_card(tmp_path)
    # config and weights only: the card renders, says it was not evaluated, has no model-index or curves
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("config.json", "model.safetensors"):
        shutil.copy(run_dir / name, bare / name)
    card = render_model_card(bare)
    assert card.data.eval_results is None and "model-index" not in str(card)
    assert "Not evaluated in the simulator" in card.text and not (bare / "training_curves.png").exists()
    # final_results.json alone still gives the evaluation (high target under the plain metric names)
    shutil.copy(run_dir / "final_results.json", bare / "final_results.json")
    final = json.loads((run_dir / "final_results.json").read_text())
    card = render_model_card(bare)
    high = [r for r in card.data.eval_results if r.metric_type == "mean_reward"][0]
    assert high.metric_value == f"{final['eval_return_mean']:.2f} +/- {final['eval_return_std']:.2f}"
    # no model.safetensors: nothing to push
    (bare / "model.safetensors").unlink()
    monkeypatch.setattr(HfApi, "create_repo", lambda *a, **k: pytest.fail("must not reach the hub"))
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        push_checkpoint(bare, "someone/model")
    # a config without env_id cannot be evaluated or tagged
    config = json.loads((run_dir / "config.json").read_text())
    del config["env_id"]
    (bare / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="env_id"):
        render_model_card(bare)


def test_plots_several_runs_and_rejects_a_corrupt_log(run_dir, tmp_path):
    other = tmp_path / "other" / "log.jsonl"
    other.parent.mkdir()
    lines = (run_dir / "log.jsonl").read_text().splitlines()
    other.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    out = plot_training_curves([run_dir / "log.jsonl", other], tmp_path / "two.png", labels=["full", "half"])
    assert out.read_bytes()[:8] == PNG_SIGNATURE
    with pytest.raises(ValueError, match="labels"):
        plot_training_curves([other], tmp_path / "x.png", labels=["a", "b"])
    other.write_text(lines[0] + "\n{not json\n")
    with pytest.raises(ValueError, match="line 2"):
        plot_training_curves(other, tmp_path / "x.png")
    with pytest.raises(FileNotFoundError, match="log"):
        plot_training_curves(tmp_path / "missing.jsonl", tmp_path / "x.png")
