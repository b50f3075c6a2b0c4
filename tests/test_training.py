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
import transformers
from safetensors.torch import load_file
from transformers import AutoModel, DecisionTransformerModel

import hf_s4dm
from hf_s4dm.data import DecisionTrajectoryCollator, collect, from_minari
from hf_s4dm.envs.make import make_env
from hf_s4dm.evaluation import evaluate
from hf_s4dm.training.arguments import build_model, parse_args
from hf_s4dm.training.train import main

ROOT = Path(__file__).resolve().parents[1]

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
        "--logging_steps", "5", "--hidden_size", "32", "--n_layer", "2",
        "--context_length", "10", "--eval_episodes", "2", "--disable_tqdm", "true", "--seed", "3",
    ] + (["--d_state", "16"] if model_type == "s4dm" else [])  # fmt: skip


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


def test_evaluations_do_not_change_what_is_trained(minari_dir, tmp_path):
    """The same seed gives the same weights whether the run is evaluated (held-out loss and rollouts at step 4)
    or not: an evaluation does not move the random stream that dropout draws from afterwards."""
    quiet = ["--save_strategy", "no", "--dropout", "0.2", "--validation_episodes", "0.2"]
    main(base_args(tmp_path / "a", "s4dm", 8) + quiet + ["--eval_strategy", "no"])
    main(base_args(tmp_path / "b", "s4dm", 8) + quiet + ["--eval_steps", "4"])
    assert [r["step"] for r in jsonl(tmp_path / "b" / "log.jsonl") if "eval_loss" in r][:1] == [4]
    a = load_file(tmp_path / "a" / "model.safetensors")
    b = load_file(tmp_path / "b" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


def jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_rerun_with_overwrite_output_dir_reports_only_itself(minari_dir, tmp_path):
    """A 6-step run, then a 4-step rerun in the same output_dir: rollouts.jsonl, log.jsonl, the card and its
    model-index hold the rerun's evaluations only."""
    from huggingface_hub import metadata_load

    out = tmp_path / "run"
    main(base_args(out, "bc", 6) + ["--eval_steps", "3", "--save_strategy", "no", "--validation_episodes", "0"])
    assert sorted({r["step"] for r in jsonl(out / "rollouts.jsonl")}) == [3, 6]
    main(base_args(out, "bc", 4) + ["--eval_steps", "2", "--save_strategy", "no", "--validation_episodes", "0",
                                    "--overwrite_output_dir", "true", "--eval_seed", "500"])  # fmt: skip
    rollouts = jsonl(out / "rollouts.jsonl")
    assert sorted(r["step"] for r in rollouts) == [2, 2, 4, 4]
    assert {e["seed"] for r in rollouts for e in r["episodes"]} == {500, 501}
    assert max(r["step"] for r in jsonl(out / "log.jsonl")) == 4
    card = (out / "README.md").read_text()
    assert "Trained for:** 4 optimiser steps" in card
    high = next(r for r in rollouts if r["step"] == 4 and r["target_return"] == 3600.0)["aggregates"]
    (metric,) = metadata_load(out / "README.md")["model-index"][0]["results"][0]["metrics"]
    assert metric["value"] == f"{high['return_mean']:.2f} +/- {high['return_std']:.2f}"


def test_resume_keeps_no_rows_past_its_checkpoint(minari_dir, tmp_path):
    """7 steps (evaluations at 2, 4, 6 and the final one at 7; checkpoints at 3 and 6), then a 6-step run resumed
    from checkpoint-3: the first run's rows after step 3 are gone (4 and 6 are evaluated again, once; 7 is not
    reached again), its rows up to step 3 stay."""
    out = tmp_path / "run"
    args = ["--save_steps", "3", "--save_total_limit", "5", "--eval_steps", "2", "--validation_episodes", "0",
            "--logging_steps", "1"]
    main(base_args(out, "bc", 7) + args)
    first = jsonl(out / "rollouts.jsonl")
    assert sorted({r["step"] for r in first}) == [2, 4, 6, 7]
    main(base_args(out, "bc", 6) + args + ["--resume_from_checkpoint", str(out / "checkpoint-3")])
    rollouts = jsonl(out / "rollouts.jsonl")
    keys = [(r["step"], r["target_return"]) for r in rollouts]
    assert sorted(keys) == sorted((s, t) for s in (2, 4, 6) for t in (3600.0, 1800.0))  # no duplicate, no orphan
    assert [r for r in rollouts if r["step"] == 2] == [r for r in first if r["step"] == 2]
    assert [r["step"] for r in jsonl(out / "log.jsonl") if "loss" in r] == [1, 2, 3, 4, 5, 6]


def test_rollouts_every_eval_steps_without_a_held_out_set(minari_dir, tmp_path):
    out = tmp_path / "run"
    main(base_args(out, "bc", 4) + ["--validation_episodes", "0", "--eval_steps", "2", "--save_strategy", "no"])
    log = jsonl(out / "log.jsonl")
    assert [r["step"] for r in log if "eval_return_mean" in r] == [2, 4]
    assert not [r for r in log if "eval_loss" in r]
    assert sorted({r["step"] for r in jsonl(out / "rollouts.jsonl")}) == [2, 4]


def test_log_levels_as_transformers_examples(minari_dir, tmp_path, caplog):
    """INFO from this script and transformers on the main process by default; --log_level warning silences
    both (and no set_verbosity_warning() overrides --log_level info)."""
    import logging

    caplog.set_level(logging.DEBUG)
    args = ["--eval_strategy", "no", "--save_strategy", "no", "--eval_episodes", "0"]
    main(base_args(tmp_path / "a", "bc", 2) + args)
    assert any(r.name == "hf_s4dm.train" and r.levelno == logging.INFO for r in caplog.records)
    assert transformers.utils.logging.get_verbosity() == logging.INFO
    caplog.clear()
    main(base_args(tmp_path / "b", "bc", 2) + args + ["--log_level", "warning"])
    assert not [r for r in caplog.records if r.name.startswith("hf_s4dm") and r.levelno < logging.WARNING]
    assert transformers.utils.logging.get_verbosity() == logging.WARNING


def test_two_process_data_parallel_on_cpu(minari_dir, tmp_path):
    """Two gloo processes: different segments per rank; the 3 evaluation episodes split 1 + 2 over the ranks and
    gathered into one record per target; --log_level / --log_level_replica honoured per rank."""
    trace = tmp_path / "segments.jsonl"
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
           str(ROOT / "examples" / "train.py")] + base_args(tmp_path / "ddp", "s4dm", 3) + [
        "--eval_strategy", "steps", "--eval_steps", "3", "--save_strategy", "no", "--eval_episodes", "3",
        "--log_level", "warning", "--log_level_replica", "info", "--trace_segments", str(trace)]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    logs = proc.stdout + proc.stderr
    assert "process 1 of 2: rollouts of 2 of the 3 episodes (seeds 10001-10002)" in logs  # replica at INFO
    assert "process 0 of 2" not in logs  # the main process at WARNING
    rollouts = [json.loads(line) for line in (tmp_path / "ddp" / "rollouts.jsonl").read_text().splitlines()]
    assert [(r["step"], r["target_return"]) for r in rollouts] == [(3, 3600.0), (3, 1800.0)]
    for r in rollouts:
        assert [e["seed"] for e in r["episodes"]] == [10000, 10001, 10002] and r["aggregates"]["episodes"] == 3
    rows = [json.loads(line) for line in trace.read_text().splitlines()]
    seen = {r: {(x["episode"], x["start"]) for x in rows if x["rank"] == r} for r in (0, 1)}
    assert len([x for x in rows if x["rank"] == 0]) == len([x for x in rows if x["rank"] == 1]) == 3 * 16
    assert seen[0] != seen[1]
    assert (tmp_path / "ddp" / "model.safetensors").exists()


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--model_type", "gpt5"], "model_type"),
        (["--env_id", "FetchPush-v4"], "recorded in Hopper-v5.*--allow_env_mismatch"),
        (["--env_id", "FetchPush-v4", "--allow_env_mismatch"], "state_dim"),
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


def test_bad_hub_id_stops_before_training(minari_dir, tmp_path):
    out = tmp_path / "badhub"
    with pytest.raises(ValueError):
        main(base_args(out, "bc", 5) + ["--push_to_hub", "true", "--hub_model_id", "not a repo id!"])
    assert not (out / "log.jsonl").exists()


# ---------------------------------------------------------------- warm start (--init_from)


def delayed_credit_args(out: Path, dataset: str, steps: int, lr: str = "1e-3") -> list[str]:
    return [
        "--dataset", dataset, "--model_type", "s4dm", "--output_dir", str(out), "--max_steps", str(steps),
        "--per_device_train_batch_size", "4", "--learning_rate", lr, "--warmup_steps", "0", "--logging_steps", "1",
        "--hidden_size", "16", "--n_layer", "1", "--d_state", "8", "--mode", "diag", "--init", "inv",
        "--token_layout", "fused", "--context_length", "0", "--validation_episodes", "0", "--eval_episodes", "0",
        "--eval_strategy", "no", "--save_strategy", "no", "--disable_tqdm", "true", "--seed", "1",
        "--weight_decay", "0",
    ]  # fmt: skip


@pytest.fixture(scope="module")
def short_run(minari_dir, tmp_path_factory):
    """An S4DM checkpoint trained on 100-step delayed-credit episodes, and a 1000-step dataset to go on with."""
    from hf_s4dm.envs.delayed_credit import delayed_credit_id

    for T, n in ((100, 8), (1000, 4)):
        env_id = delayed_credit_id(T)
        collect(env_id, "behavior", n_episodes=n, dataset_id=f"test/dc{T}/behavior-v0", seed=0, progress=False)
    out = tmp_path_factory.mktemp("warm") / "t100"
    main(delayed_credit_args(out, "test/dc100/behavior-v0", 6))
    return out


def test_init_from_grows_the_horizon_and_keeps_weights_and_normalisation(short_run, tmp_path):
    """T = 100 -> T = 1000, one step at lr 1e-12: every weight is the checkpoint's (to 1e-9), the timestep
    embedding grows by mean rows,
    and the inputs stay normalised with the checkpoint's statistics (not the new dataset's)."""
    out = tmp_path / "t1000"
    main(delayed_credit_args(out, "test/dc1000/behavior-v0", 1, lr="1e-12") + ["--init_from", str(short_run)])
    src, dst = load_file(short_run / "model.safetensors"), load_file(out / "model.safetensors")
    assert src.keys() == dst.keys()
    for k in src:
        if k == "embed_timestep.weight":
            assert src[k].shape == (100, 16) and dst[k].shape == (1000, 16)
            assert torch.allclose(dst[k][:100], src[k], rtol=0, atol=1e-9)
            assert torch.allclose(dst[k][100:], src[k].mean(0).expand(900, -1), rtol=0, atol=1e-9)
        else:
            assert torch.allclose(src[k], dst[k], rtol=0, atol=1e-9), k
    a, b = (json.loads((p / "config.json").read_text()) for p in (short_run, out))
    assert b["env_id"] == "DelayedCredit-T1000-v0" and b["max_ep_len"] == 1000 and b["max_length"] == 1000
    assert b["state_mean"] == a["state_mean"] and b["state_std"] == a["state_std"]
    fresh = DecisionTrajectoryCollator(from_minari("test/dc1000/behavior-v0"), context_length=None)
    assert not np.allclose(fresh.state_std, a["state_std"])  # the new data's own statistics would differ
    # the warm-started checkpoint acts over a whole 1000-step episode
    model = AutoModel.from_pretrained(out).eval()
    rec = evaluate(model, n_episodes=1, seed=0, context="recurrent", progress=False).episodes[0]
    assert rec.length == 1000 and rec.fault is None


def test_init_time_scale_divides_the_step_sizes(short_run, tmp_path):
    """--init_time_scale 10: every S4 layer's Δ is the checkpoint's / 10 (log Δ - ln 10); nothing else moves."""
    out = tmp_path / "t1000-stretched"
    main(
        delayed_credit_args(out, "test/dc1000/behavior-v0", 1, lr="1e-12")
        + ["--init_from", str(short_run), "--init_time_scale", "10"]
    )
    src, dst = load_file(short_run / "model.safetensors"), load_file(out / "model.safetensors")
    log_dt = [k for k in src if k.endswith("log_dt")]
    assert log_dt
    for k in log_dt:
        assert torch.allclose(dst[k], src[k] - np.log(10.0), rtol=0, atol=1e-6), k
    assert torch.allclose(dst["embed_state.weight"], src["embed_state.weight"], rtol=0, atol=1e-9)
    a, b = (json.loads((p / "config.json").read_text()) for p in (short_run, out))
    assert b["dt_min"] == pytest.approx(a["dt_min"] / 10) and b["dt_max"] == pytest.approx(a["dt_max"] / 10)


def test_init_from_goes_on_learning(short_run, tmp_path):
    out = tmp_path / "t1000-trained"
    main(delayed_credit_args(out, "test/dc1000/behavior-v0", 2) + ["--init_from", str(short_run)])
    src, dst = load_file(short_run / "model.safetensors"), load_file(out / "model.safetensors")
    assert not torch.equal(src["embed_state.weight"], dst["embed_state.weight"])


def test_init_from_bad_checkpoints_stop_before_training(short_run, tmp_path):
    import shutil

    def run(init_from, *extra, dataset="test/dc1000/behavior-v0", drop=()):
        out = tmp_path / "bad-warm"
        args = delayed_credit_args(out, dataset, 1)
        for flag in drop:  # flags of another model type are an error of their own
            del args[args.index(flag) : args.index(flag) + 2]
        try:
            main(args + ["--init_from", str(init_from), *extra])
        finally:
            assert not (out / "model.safetensors").exists() and not (out / "log.jsonl").exists()

    with pytest.raises(FileNotFoundError, match="no such folder"):
        run(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="pass --model_type s4dm"):
        run(short_run, "--model_type", "bc", "--context_length", "10",
            drop=("--d_state", "--mode", "--init", "--token_layout"))  # fmt: skip
    with pytest.raises(ValueError, match="hidden_size=16"):
        run(short_run, "--hidden_size", "32")
    with pytest.raises(ValueError, match="init_time_scale must be a positive"):
        run(short_run, "--init_time_scale", "0")
    with pytest.raises(ValueError, match="needs --init_from"):
        main(delayed_credit_args(tmp_path / "bad-warm", "test/dc1000/behavior-v0", 1) + ["--init_time_scale", "2"])
    with pytest.raises(ValueError, match="state_dim=9"):
        run(short_run, "--context_length", "10", dataset=DATASET)  # Hopper: 11-dimensional states
    no_weights = tmp_path / "no-weights"
    shutil.copytree(short_run, no_weights)
    (no_weights / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="no model.safetensors"):
        run(no_weights)
    corrupt = tmp_path / "corrupt"
    shutil.copytree(short_run, corrupt)
    data = (corrupt / "model.safetensors").read_bytes()
    (corrupt / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="model.safetensors could not be read"):
        run(corrupt)


def test_in_training_rollouts_act_with_the_current_weights(minari_dir, tmp_path):
    """The Trainer's default optimiser (fused AdamW) updates weights without bumping `_version`. S4DM's
    evaluation at the last step, in the training process, must play exactly the episodes that the saved
    checkpoint plays from a fresh process with the same seeds; an evaluation earlier in the run has filled
    the step caches with older weights."""
    out = tmp_path / "s4dm"
    main(base_args(out, "s4dm", 8) + ["--eval_steps", "4", "--save_strategy", "no", "--learning_rate", "3e-3"])
    rows = [json.loads(line) for line in (out / "rollouts.jsonl").read_text().splitlines()]
    assert sorted({r["step"] for r in rows}) == [4, 8]
    last = [r for r in rows if r["step"] == 8]
    code = (
        "import json, sys, hf_s4dm; from transformers import AutoModel; from hf_s4dm.evaluation import evaluate\n"
        "m = AutoModel.from_pretrained(sys.argv[1])\n"
        "print(json.dumps([[e['episode_return'] for e in "
        "evaluate(m, n_episodes=2, target_return=t, seed=10_000, progress=False).to_dict()['episodes']]"
        " for t in m.config.target_returns]))"
    )
    fresh = json.loads(
        subprocess.run(
            [sys.executable, "-c", code, str(out)], capture_output=True, text=True, check=True
        ).stdout.splitlines()[-1]
    )
    in_training = [[e["episode_return"] for e in r["episodes"]] for r in last]
    assert in_training == fresh


def test_seed_preset_is_the_seed_model_and_given_flags_override_it():
    """`--seed_preset` alone gives seed 000's model (N = 256, 16 layers, dplr); a flag given beside it wins."""
    def config(*argv):
        model_args = parse_args(["--model_type", "s4dm", *argv])[0]
        return build_model(model_args, state_dim=11, act_dim=3, max_ep_len=1000, max_length=20).config

    preset = config("--seed_preset", "true")
    assert (preset.d_state, preset.n_layer, preset.mode, preset.dropout) == (256, 16, "dplr", 0.2)
    assert (config("--seed_preset", "true", "--n_layer", "4").n_layer, preset.hidden_size) == (4, 128)
    plain = config()
    assert (plain.d_state, plain.n_layer) == (hf_s4dm.S4DecisionConfig().d_state, hf_s4dm.S4DecisionConfig().n_layer)


def test_main_job_small_version(tmp_path, monkeypatch, capsys):
    """The main job as `accelerate launch examples/train.py` runs it (embedded hopper-medium default, S4D), at a
    tiny size: it collects its data, trains, evaluates, and prints its return beside the data's mean return."""
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    out = tmp_path / "main"
    final = main([
        "--default_dataset_episodes", "3", "--max_steps", "4", "--eval_steps", "4", "--save_steps", "4",
        "--hidden_size", "16", "--n_layer", "1", "--d_state", "8", "--eval_episodes", "2",
        "--output_dir", str(out), "--disable_tqdm", "true",
    ])  # fmt: skip
    (dataset_id,) = minari.list_local_datasets()
    data = minari.load_dataset(dataset_id)
    mean = float(np.mean([ep.rewards.sum() for ep in data.iterate_episodes()]))
    assert final["data_return_mean"] == pytest.approx(mean) and final["env_id"] == "Hopper-v5"
    assert AutoModel.from_pretrained(out).config.mode == "dplr"
    printed = capsys.readouterr().out
    assert f"return {final['return_mean']:.1f} ± " in printed and f"mean return {mean:.1f}" in printed


def test_grid_search_through_the_trainer_resumes_and_tabulates(minari_dir, tmp_path):
    """`--hp_search` runs every point of the grid through `Trainer.hyperparameter_search` (optuna), each trial a
    fresh model with its own d_state; the table's Last column is each trial's last normalised score from its
    own rollouts; `--hp_trials` runs part of the grid and a rerun the rest; then a rerun finds nothing left."""
    import optuna

    from hf_s4dm.envs.specs import normalized_score

    out = tmp_path / "grid"
    argv = base_args(out, "s4dm", 4) + [
        "--eval_steps", "2", "--save_strategy", "no", "--hp_search", "true",
        "--hp_space", '{"learning_rate": [1e-3, 1e-2], "d_state": [8, 16]}',
    ]  # fmt: skip
    first = main(argv + ["--hp_trials", "3"])  # part of the grid now (a session's share), the rest on a rerun
    done = optuna.load_study(study_name="hf_s4dm-grid", storage=first["storage"]).get_trials()
    assert len([t for t in done if t.state.is_finished()]) == 3
    final = main(argv)
    study = optuna.load_study(study_name="hf_s4dm-grid", storage=final["storage"])
    trials = [t for t in study.get_trials() if t.state.is_finished()]
    assert sorted((t.params["learning_rate"], t.params["d_state"]) for t in trials) == [
        (1e-3, 8), (1e-3, 16), (1e-2, 8), (1e-2, 16)
    ]  # fmt: skip
    # each trial trained its own model: at one learning rate, d_state 8 and 16 end apart (the Trainer builds the
    # model before it asks the trial for its parameters; a model_init that read none trained one model twice)
    for lr in (1e-3, 1e-2):
        a, b = (t.value for t in trials if t.params["learning_rate"] == lr)
        assert a != b
    rows = [json.loads(x) for x in (out / "rollouts.jsonl").read_text().splitlines()]
    table = (out / "hp_search.md").read_text()
    for t in trials:  # the objective is the trial's own last high-target evaluation, D4RL-normalised
        (last,) = [r for r in rows if r.get("trial") == t.number and r["step"] == 4 and r["target_return"] == 3600]
        mean = np.mean([e["episode_return"] for e in last["episodes"]])
        assert t.value == pytest.approx(normalized_score("Hopper-v5", mean))
        assert f"| {t.value:.1f} |" in table
    assert final["hp_search"].endswith("hp_search.md")
    # benchmarks/table3.py's rows: each trial's raw high-target returns from the same rollouts
    sys.path.insert(0, str(ROOT))
    from benchmarks.table3 import study_table

    for r in study_table(out):
        by_step = {x["step"]: np.mean([e["episode_return"] for e in x["episodes"]])
                   for x in rows if x.get("trial") == r["trial"] and x["target_return"] == 3600}  # fmt: skip
        assert r["raw_last"] == pytest.approx(by_step[4]) and r["raw_max"] == pytest.approx(max(by_step.values()))
        assert r["last"] == pytest.approx(next(t.value for t in trials if t.number == r["trial"]))
    again = main(argv)
    assert len([t for t in optuna.load_study(study_name="hf_s4dm-grid", storage=again["storage"]).get_trials()]) == 4


def test_a_grid_point_killed_mid_run_runs_again_first(tmp_path):
    """A trial left RUNNING by a killed process is failed and its point queued again: it is still counted as to
    do, and the next trial of the study (the grid sampler would otherwise pick another point) runs it."""
    import optuna

    from hf_s4dm.training import hp_search

    space = {"learning_rate": [1e-3, 1e-2, 1e-1], "d_state": [8, 16]}
    kwargs = hp_search.study_kwargs(space, tmp_path, None)
    study = optuna.create_study(direction="maximize", **kwargs)
    suggest = hp_search.hp_space_fn(space)
    done = study.ask()
    study.tell(done, sum(suggest(done).values()))
    killed = study.ask()
    killed_params = suggest(killed)  # never told: its process died
    assert hp_search.remaining_trials(space, kwargs) == 5
    assert hp_search.requeue_unfinished(space, kwargs) == [(killed_params, "killed")]
    assert hp_search.requeue_unfinished(space, kwargs) == []  # nothing twice
    study = optuna.load_study(study_name=kwargs["study_name"], storage=kwargs["storage"], sampler=kwargs["sampler"])
    assert study.trials[killed.number].state == optuna.trial.TrialState.FAIL
    assert hp_search.remaining_trials(space, kwargs) == 5
    study.optimize(lambda trial: sum(suggest(trial).values()), n_trials=1)
    assert study.trials[-1].params == killed_params
    assert study.trials[-1].state == optuna.trial.TrialState.COMPLETE
    assert hp_search.remaining_trials(space, kwargs) == 4


def test_the_grid_never_prunes_a_point(tmp_path):
    """Every grid point trains its whole budget: a point whose first evaluation is below the median of five done
    points (optuna's default pruner stops it there) is not pruned, so the table has its Last iteration."""
    import optuna

    from hf_s4dm.training import hp_search

    space = {"learning_rate": [1e-4, 1e-3, 1e-2], "d_state": [8, 16]}
    kwargs = hp_search.study_kwargs(space, tmp_path, None)
    study = optuna.create_study(direction="maximize", **kwargs)
    suggest = hp_search.hp_space_fn(space)
    for value in (30.0, 31.0, 32.0, 33.0, 34.0):
        trial = study.ask()
        suggest(trial)
        trial.report(value, step=500)
        study.tell(trial, value)
    slow = study.ask()  # a deep model: far below the others at its first evaluation
    suggest(slow)
    slow.report(1.0, step=500)
    assert not slow.should_prune()
    assert optuna.create_study(direction="maximize").pruner.prune(study, study.trials[-1])  # the default would


def test_points_pruned_by_an_old_study_run_again_to_their_last_evaluation(minari_dir, tmp_path):
    """A study made while optuna's default pruner was on has points stopped at their first evaluation, and every
    grid point started: a rerun queues each pruned point and trains it to the end, though the grid sampler stops
    the study after each trial once the grid is exhausted (so `run_search` calls the search again)."""
    import optuna

    from hf_s4dm.training import hp_search

    out = tmp_path / "grid"
    space = {"learning_rate": [1e-3, 1e-2], "d_state": [8, 16]}
    kwargs = hp_search.study_kwargs(space, out, None)
    study = optuna.create_study(direction="maximize", **kwargs)
    suggest = hp_search.hp_space_fn(space)
    pruned = []

    def objective(trial):  # two points finished, two pruned at step 2 of 4
        params = suggest(trial)
        trial.report(float(trial.number), step=2)
        if trial.number >= 2:
            pruned.append(params)
            raise optuna.TrialPruned()
        return float(trial.number)

    study.optimize(objective, n_trials=4)
    assert hp_search.remaining_trials(space, kwargs) == 2
    argv = base_args(out, "s4dm", 4) + [
        "--eval_steps", "2", "--save_strategy", "no", "--hp_search", "true", "--hp_space", json.dumps(space),
    ]  # fmt: skip
    main(argv)
    study = optuna.load_study(study_name=kwargs["study_name"], storage=kwargs["storage"])
    rerun = [t for t in study.trials[4:] if t.state == optuna.trial.TrialState.COMPLETE]
    assert sorted(tuple(sorted(t.params.items())) for t in rerun) == sorted(tuple(sorted(p.items())) for p in pruned)
    assert all(sorted(t.intermediate_values) == [2, 4] for t in rerun)  # the whole budget, both evaluations
    assert hp_search.remaining_trials(space, kwargs) == 0
    assert len(study.trials) == 6  # nothing ran twice


def test_a_fetch_run_records_its_start_targets(minari_dir, tmp_path):
    """A Fetch training run records the returns its episodes earned by start distance in the checkpoint, so the
    checkpoint alone can ask each episode for its own target ("start"); a checkpoint without one says what to do."""
    from hf_s4dm.evaluation import StartTargets
    from hf_s4dm.evaluation.checkpoints import resolve_targets

    collect("FetchReach-v4", "random", n_episodes=12, dataset_id="test/fetchreach/random-v0", seed=0,
            max_episode_steps=10, progress=False)  # fmt: skip
    out = tmp_path / "fetch"
    main([
        "--dataset", "test/fetchreach/random-v0", "--model_type", "bc", "--output_dir", str(out), "--max_steps", "2",
        "--per_device_train_batch_size", "4", "--hidden_size", "16", "--n_layer", "1", "--context_length", "5",
        "--eval_episodes", "0", "--eval_strategy", "no", "--save_strategy", "no", "--validation_episodes", "0",
        "--disable_tqdm", "true", "--report_to", "none",
    ])  # fmt: skip
    model = AutoModel.from_pretrained(out).eval()
    recorded = StartTargets.from_config(model.config)
    # all 12 episodes trained (no held-out share): the same table as from the dataset itself, 12 neighbours
    expected = StartTargets.from_dataset("test/fetchreach/random-v0", neighbours=12)
    np.testing.assert_allclose(recorded.returns, expected.returns, rtol=1e-6)
    np.testing.assert_allclose(recorded.distances, expected.distances, rtol=1e-6)
    assert recorded.quantile == 0.9 and recorded.neighbours == 12
    result = evaluate(model, n_episodes=2, seed=7, target_return="start", max_episode_steps=3, progress=False)
    firsts = []
    for i in range(2):
        env = make_env("FetchReach-v4")
        firsts.append(env.reset(seed=7 + i)[0])
        env.close()
    np.testing.assert_allclose([e.target_return for e in result.episodes], recorded(np.stack(firsts)))
    assert [label for label, _ in resolve_targets("high,start", model.config, "FetchReach-v4")] == ["high", "start"]
    from hf_s4dm.evaluation import evaluate_checkpoints

    doc = evaluate_checkpoints([out], n_episodes=2, targets="high,start", seed=7, max_episode_steps=3, progress=False)
    high, start = doc["results"]
    assert (high["target"], high["target_rule"], start["target"]) == ("high", None, "start")
    assert start["target_rule"] == "start q0.9 of 12 nearest"
    assert [e["target_return"] for e in start["episodes"]] == pytest.approx(list(recorded(np.stack(firsts))))
    model.config.start_targets = None  # as a checkpoint from before the table, or from data without goals
    with pytest.raises(ValueError, match="config.start_targets.*StartTargets.from_dataset"):
        evaluate(model, n_episodes=1, target_return="start", progress=False)
