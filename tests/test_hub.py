"""Model cards and hub push, on a checkpoint folder made by a real (tiny) examples/train.py run."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import Future
from pathlib import Path

import matplotlib.image
import pytest
from huggingface_hub import CommitInfo, HfApi, ModelCard, metadata_load
from huggingface_hub.hf_api import RepoUrl
from huggingface_hub.utils import filter_repo_objects
from huggingface_hub.utils._paths import DEFAULT_IGNORE_PATTERNS

from hf_s4dm.evaluation.plots import plot_training_curves
from hf_s4dm.hub import PUSH_IGNORE_PATTERNS, push_checkpoint, render_model_card, write_model_card
from hf_s4dm.training.train import main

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
    high, low = config["target_returns"]

    path = write_model_card(run_dir, dataset_id="t/hopper/random-v0")
    assert path == run_dir / "README.md"
    meta = metadata_load(path)
    assert meta["library_name"] == "transformers"
    for tag in ("reinforcement-learning", "deep-reinforcement-learning", "offline-rl", "hf_s4dm", "s4",
                config["env_id"]):  # fmt: skip
        assert tag in meta["tags"], tag
    assert "behavior-cloning" not in meta["tags"]

    # the RL convention (huggingface_sb3, sample-factory, cleanrl): one mean_reward per environment, at the
    # primary (high) target
    (entry,) = meta["model-index"]
    (result,) = entry["results"]
    assert result["task"]["type"] == "reinforcement-learning"
    assert result["dataset"] == {"name": config["env_id"], "type": config["env_id"]}
    (metric,) = result["metrics"]
    assert metric["type"] == "mean_reward" and metric["name"] == "mean_reward"
    mean, std = (float(x) for x in metric["value"].split(" +/- "))
    assert mean == pytest.approx(expected[high]["return_mean"], abs=0.005)
    assert std == pytest.approx(expected[high]["return_std"], abs=0.005)

    # the loaded card carries the same result through huggingface_hub's own parser
    card = ModelCard.load(path)
    assert card.data.model_name == entry["name"]
    assert [r.metric_type for r in card.data.eval_results] == ["mean_reward"]

    # the low target and the normalised scores are in the body
    text = card.text
    for target, agg in expected.items():
        row = next(line for line in text.splitlines() if line.startswith(f"| {target:g} |"))
        assert f"{agg['return_mean']:.2f} ± {agg['return_std']:.2f}" in row
        assert f"| {agg['normalized_score']:.1f} |" in row
    assert f"at\nthe primary target return {high:g}" in text or f"primary target return {high:g}" in text
    assert "![Training curves" in text and "(training_curves.png)" in text
    assert "`diag`" in text and "| state size (`d_state`) | 8 |" in text
    assert "Walker2d-v5's foot friction" in text  # D4RL scores appear, so the v5-vs-v2 caveat does
    assert "trust_remote_code=True" in text  # S4DM ships its source files
    assert "(10 episodes" in text  # dataset size read from the local Minari dataset
    assert low != high

    png = run_dir / "training_curves.png"
    assert png.read_bytes()[:8] == PNG_SIGNATURE
    height, width, _ = matplotlib.image.imread(png).shape
    assert width > height > 100


@pytest.fixture
def hub(monkeypatch):
    """The hub's HTTP layer replaced: `HfApi.whoami`, `create_repo`, `upload_folder` and `create_commit` record
    what they are asked (the files an upload_folder would send, with their bytes) and succeed. The tests stay
    in offline mode unless they leave it, so nothing else can reach a network."""
    calls: dict[str, list] = {"whoami": [], "repos": [], "uploads": [], "commits": []}

    def whoami(self, token=None, **kwargs):
        calls["whoami"].append(token)
        return {"name": "someone", "auth": {"accessToken": {"role": calls.get("role", "write")}}}

    def create_repo(self, repo_id, *, token=None, private=None, exist_ok=False, **kwargs):
        full = repo_id if "/" in repo_id else f"someone/{repo_id}"
        calls["repos"].append({"repo_id": full, "private": private, "exist_ok": exist_ok, "token": token})
        return RepoUrl(f"https://huggingface.co/{full}")

    def commit_info(repo_id, message):
        return CommitInfo(commit_url=f"https://huggingface.co/{repo_id}/commit/{'0' * 40}",
                          commit_message=message, commit_description="", oid="0" * 40)  # fmt: skip

    def upload_folder(self, *, repo_id, folder_path, path_in_repo=None, commit_message=None, revision=None,
                      allow_patterns=None, ignore_patterns=None, run_as_future=False, **kwargs):  # fmt: skip
        root = Path(folder_path)
        files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
        ignore = [*(ignore_patterns or []), *DEFAULT_IGNORE_PATTERNS]
        prefix = f"{path_in_repo.strip('/')}/" if path_in_repo else ""
        sent = {prefix + f: (root / f).read_bytes() for f in filter_repo_objects(files, allow_patterns=allow_patterns, ignore_patterns=ignore)}
        calls["uploads"].append(
            {"repo_id": repo_id, "message": commit_message, "revision": revision, "files": sent, **kwargs}
        )
        if not run_as_future:
            return commit_info(repo_id, commit_message)
        future = Future()
        future.set_result(commit_info(repo_id, commit_message))
        return future

    def create_commit(self, repo_id, operations, *, commit_message, revision=None, **kwargs):
        files = {}
        for op in operations:
            source = op.path_or_fileobj
            files[op.path_in_repo] = Path(source).read_bytes() if isinstance(source, (str, Path)) else source
        calls["commits"].append({"repo_id": repo_id, "message": commit_message, "revision": revision,
                                 "files": files})  # fmt: skip
        return commit_info(repo_id, commit_message)

    for name, fn in (("whoami", whoami), ("create_repo", create_repo), ("upload_folder", upload_folder),
                     ("create_commit", create_commit)):  # fmt: skip
        monkeypatch.setattr(HfApi, name, fn)
    return calls


def go_online(monkeypatch, tmp_path, token: str | None = "hf_test") -> None:
    """Leave the tests' offline mode, with `token` as the only hub token there is (None: no token at all)."""
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(huggingface_hub.constants, "HF_TOKEN_PATH", str(tmp_path / "no-token"))
    monkeypatch.setattr(huggingface_hub.constants, "HF_STORED_TOKENS_PATH", str(tmp_path / "no-tokens"))
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.delenv("HUGGING_FACE_HUB_TOKEN", raising=False)
    if token is not None:
        monkeypatch.setenv("HF_TOKEN", token)


def trainer_on(folder: Path, **args):
    """A DecisionTrainer over the checkpoint saved in `folder`, as one builds to push a finished run."""
    from transformers import AutoModel, TrainingArguments

    from hf_s4dm.training import DecisionTrainer

    model = AutoModel.from_pretrained(folder)
    return DecisionTrainer(
        model=model,
        args=TrainingArguments(output_dir=str(folder), report_to="none", use_cpu=True, **args),
        dataset_name="t/hopper/random-v0",
    )


def test_trainer_create_model_card_is_the_rl_card(run_dir, tmp_path):
    folder = tmp_path / "run"
    shutil.copytree(run_dir, folder)
    (folder / "README.md").unlink(missing_ok=True)
    trainer_on(folder).create_model_card()
    meta = metadata_load(folder / "README.md")
    assert {"reinforcement-learning", "deep-reinforcement-learning", "s4dm", "Hopper-v5"} <= set(meta["tags"])
    (metric,) = meta["model-index"][0]["results"][0]["metrics"]
    high = json.loads((folder / "config.json").read_text())["target_returns"][0]
    assert metric["value"] == f"{last_evaluation(folder)[high]['return_mean']:.2f} +/- " + metric["value"].split(" +/- ")[1]
    text = (folder / "README.md").read_text()
    assert "`t/hopper/random-v0`" in text and "Trained for:** 6 optimiser steps" in text


def test_trainer_push_to_hub_uploads_the_rl_card_and_the_weights(run_dir, tmp_path, hub):
    folder = tmp_path / "run"
    shutil.copytree(run_dir, folder)
    assert any(p.name.startswith("checkpoint-") for p in folder.iterdir())
    trainer = trainer_on(folder, hub_model_id="someone/s4dm-hopper", hub_private_repo=True)
    trainer.push_to_hub()
    assert hub["repos"] == [{"repo_id": "someone/s4dm-hopper", "private": True, "exist_ok": True, "token": None}]
    (upload,) = hub["uploads"]
    assert upload["repo_id"] == "someone/s4dm-hopper"
    files = upload["files"]
    for name in ("README.md", "config.json", "model.safetensors", "modeling_s4dm.py", "training_curves.png"):
        assert name in files, name
    assert not [f for f in files if f.startswith("checkpoint-")]
    card = files["README.md"].decode()
    assert "mean_reward" in card and "deep-reinforcement-learning" in card
    assert 'AutoModel.from_pretrained("someone/s4dm-hopper")' in card
    assert files["model.safetensors"] == (folder / "model.safetensors").read_bytes()


def test_model_push_to_hub_carries_the_tags(run_dir, tmp_path, hub):
    folder = tmp_path / "run"
    shutil.copytree(run_dir, folder)
    model = trainer_on(folder).model  # the Trainer tags the model it trains
    model.push_to_hub("someone/s4dm-hopper")
    (commit,) = hub["commits"]
    assert "model.safetensors" in commit["files"] and "config.json" in commit["files"]
    tags = ModelCard(commit["files"]["README.md"].decode()).data.tags
    assert {"reinforcement-learning", "deep-reinforcement-learning", "offline-rl", "s4dm", "Hopper-v5"} <= set(tags)


def train_args(out: Path, steps: int) -> list[str]:
    return [
        "--dataset", "t/hopper/random-v0", "--output_dir", str(out), "--mode", "diag", "--init", "lin",
        "--hidden_size", "16", "--n_layer", "1", "--d_state", "8", "--context_length", "10",
        "--validation_episodes", "0", "--max_steps", str(steps), "--eval_steps", "3", "--save_steps", "3",
        "--logging_steps", "1", "--eval_episodes", "2", "--per_device_train_batch_size", "4",
        "--disable_tqdm", "true",
    ]  # fmt: skip


def test_train_push_to_hub_takes_the_trainer_path(run_dir, tmp_path, monkeypatch, hub):
    """--push_to_hub with the Trainer's own flags: the repo is made private, every save pushes (with
    --hub_strategy checkpoint, the checkpoint too, as last-checkpoint/), all to --hub_revision, and the last
    push carries the RL card and the weights without checkpoint folders."""
    go_online(monkeypatch, tmp_path)
    out = tmp_path / "push"
    main(train_args(out, 6) + ["--push_to_hub", "true", "--hub_model_id", "someone/s4dm-hopper",
                               "--hub_strategy", "checkpoint", "--hub_private_repo", "true",
                               "--hub_revision", "dev"])  # fmt: skip
    assert hub["whoami"] == ["hf_test"]  # the token was checked before training
    assert {r["repo_id"] for r in hub["repos"]} == {"someone/s4dm-hopper"}
    assert all(r["private"] is True for r in hub["repos"])
    uploads = hub["uploads"]
    assert {u["revision"] for u in uploads} == {"dev"}
    messages = [u["message"] for u in uploads]
    assert messages.count("Training in progress, step 3") == 1 and messages[-1] == "End of training"
    assert any(f.startswith("last-checkpoint/") for u in uploads for f in u["files"])  # --hub_strategy checkpoint
    final = uploads[-1]["files"]
    assert not [f for f in final if f.startswith(("checkpoint-", "last-checkpoint/"))]
    assert final["model.safetensors"] == (out / "model.safetensors").read_bytes()
    meta = metadata_load(out / "README.md")
    assert final["README.md"] == (out / "README.md").read_bytes()
    assert meta["model-index"][0]["results"][0]["metrics"][0]["type"] == "mean_reward"
    assert 'AutoModel.from_pretrained("someone/s4dm-hopper")' in final["README.md"].decode()


def test_a_push_that_cannot_work_stops_before_training(run_dir, tmp_path, monkeypatch, hub):
    out = tmp_path / "nopush"
    push = ["--push_to_hub", "true", "--hub_model_id", "someone/s4dm-hopper"]

    def refused(match, extra=push):
        with pytest.raises(ValueError, match=match):
            main(train_args(out, 3) + extra)
        assert not out.exists() and not hub["repos"] and not hub["uploads"]

    refused("offline mode")  # the tests' own HF_HUB_OFFLINE=1
    go_online(monkeypatch, tmp_path, token=None)
    refused("no hub token.*hf auth login")
    refused("not a valid hub repo id", ["--push_to_hub", "true", "--hub_model_id", "some one/x"])
    refused("'owner/name'", ["--push_to_hub", "true", "--hub_model_id", "a/b/c"])
    go_online(monkeypatch, tmp_path)
    hub["role"] = "read"
    refused("read-only")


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
