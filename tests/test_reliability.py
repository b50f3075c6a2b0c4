"""Nothing lost, nothing silently wrong (issue 21): bad inputs, bad arguments, crashes, concurrent runs.

Each test reproduces one way a user's work or results were lost or silently wrong, against the real parts
(simulators, Minari datasets written by Minari, examples/train.py and the Trainer, safetensors checkpoints).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import datasets
import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import hf_s4dm
from hf_s4dm import S4DecisionConfig, S4DecisionModel
from hf_s4dm.data import collect, from_minari, load_episodes, make_policy
from hf_s4dm.evaluation import (
    EvaluationFaulted,
    FaultTolerantEnv,
    evaluate,
    evaluate_checkpoints,
    load_checkpoint,
)
from hf_s4dm.training.run_folder import LOCK_FILE

# ------------------------------------------------------------------ the model: clear errors, float64 step


def _s4dm(**kw) -> S4DecisionModel:
    cfg = dict(state_dim=3, act_dim=2, hidden_size=16, n_layer=2, d_state=8, max_ep_len=50, max_length=20)
    return S4DecisionModel(S4DecisionConfig(**{**cfg, **kw})).eval()


def _inputs(B=2, L=5, dtype=torch.float32, timesteps=None):
    g = torch.Generator().manual_seed(0)
    return dict(
        states=torch.randn(B, L, 3, generator=g).to(dtype),
        actions=torch.randn(B, L, 2, generator=g).to(dtype),
        rewards=torch.zeros(B, L, 1, dtype=dtype),
        returns_to_go=torch.randn(B, L, 1, generator=g).to(dtype),
        timesteps=torch.arange(L).repeat(B, 1) if timesteps is None else timesteps,
        attention_mask=torch.ones(B, L, dtype=torch.long),
    )


def _rollout(model, x, T):
    """step over the first T steps of x; the actions of every step (B, T, act_dim)."""
    cache, out = None, []
    for t in range(T):
        a, cache = model.step(
            x["states"][:, t], x["returns_to_go"][:, t], x["timesteps"][:, t],
            prev_actions=None if t == 0 else x["actions"][:, t - 1], cache=cache,
        )  # fmt: skip
        out.append(a)
    return torch.stack(out, dim=1)


@pytest.mark.parametrize("mode", ["dplr", "diag"])
def test_step_works_in_float64_like_forward(mode):
    model = _s4dm(mode=mode, init="legs").double()
    x = _inputs(dtype=torch.float64)
    with torch.no_grad():
        full = model(**x).action_preds  # (B, L, act_dim) float64
    stepped = _rollout(model, x, 5)
    assert stepped.dtype == torch.float64
    torch.testing.assert_close(stepped, full, rtol=0, atol=1e-6)  # forward convolves in float32


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_precision_weights_are_refused_with_a_message(dtype):
    model = _s4dm().to(dtype)
    x = _inputs(dtype=dtype)
    for call in (lambda: model(**x), lambda: model.step(x["states"][:, 0], x["returns_to_go"][:, 0],
                                                        x["timesteps"][:, 0])):  # fmt: skip
        with pytest.raises(ValueError, match=r"weights are torch\.(bfloat16|float16).*float32 or float64.*autocast"):
            call()


def test_autocast_bf16_runs_forward_and_step():
    """The mixed-precision route the refusal points to: float32 weights under torch.autocast."""
    model = _s4dm()
    x = _inputs()
    with torch.autocast("cpu", dtype=torch.bfloat16), torch.no_grad():
        full = model(**x).action_preds
        stepped = _rollout(model, x, 3)
    torch.testing.assert_close(stepped.float(), full[:, :3].float(), rtol=0, atol=2e-2)


@pytest.mark.parametrize(
    "case, match",
    [
        ("float64 inputs", r"forward: states is torch\.float64 but the model's weights are torch\.float32"),
        ("timesteps too large", r"timesteps must lie in \[0, max_ep_len=50\), got values in \[50, 50\]"),
        ("negative timesteps", r"timesteps must lie in \[0, max_ep_len=50\), got values in \[-1, -1\]"),
        ("float timesteps", r"timesteps must be integers"),
        ("batch 0", r"empty input \(batch B=0, length L=5\)"),
    ],
)
def test_forward_bad_inputs_name_the_bound(case, match):
    model = _s4dm()
    x = {
        "float64 inputs": lambda: _inputs(dtype=torch.float64),
        "timesteps too large": lambda: _inputs(timesteps=torch.full((2, 5), 50)),
        "negative timesteps": lambda: _inputs(timesteps=torch.full((2, 5), -1)),
        "float timesteps": lambda: _inputs(timesteps=torch.zeros(2, 5)),
        "batch 0": lambda: _inputs(B=0),
    }[case]()
    with pytest.raises(ValueError, match=match):
        model(**x)


def test_step_bad_inputs_name_the_bound():
    model = _s4dm()
    s, r = torch.randn(2, 3), torch.randn(2, 1)
    with pytest.raises(ValueError, match=r"step: timesteps must lie in \[0, max_ep_len=50\), got values in \[0, 50\]"):
        model.step(s, r, torch.tensor([0, 50]))
    with pytest.raises(ValueError, match=r"step: empty batch \(B=0\)"):
        model.step(torch.randn(0, 3), torch.randn(0, 1), torch.zeros(0, dtype=torch.long))
    with pytest.raises(ValueError, match=r"step: states is torch\.float64"):
        model.step(s.double(), r, torch.zeros(2, dtype=torch.long))


@pytest.mark.parametrize("model_type", ["s4dm", "bc"])
def test_step_batch_size_change_is_a_clear_error(model_type):
    if model_type == "s4dm":
        model = _s4dm()
    else:
        model = hf_s4dm.BehaviorCloningModel(hf_s4dm.BehaviorCloningConfig(state_dim=3, act_dim=2, hidden_size=8))
    a, cache = model.step(torch.randn(2, 3), torch.randn(2, 1), torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match=r"cache holds 2 rollouts but this call has B=3.*cache=None"):
        model.step(torch.randn(3, 3), torch.randn(3, 1), torch.ones(3, dtype=torch.long),
                   prev_actions=torch.zeros(3, 2), cache=cache)  # fmt: skip


# ------------------------------------------------------------------ data: checked whole, clear messages

DATASET = "test/hopper/reliability-v0"


@pytest.fixture(scope="module")
def minari_dir(tmp_path_factory):
    """A real Minari dataset (written by Minari) of 8 random Hopper-v5 episodes, in its own datasets folder."""
    path = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    collect("Hopper-v5", "random", n_episodes=8, dataset_id=DATASET, seed=0, progress=False)
    yield path
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


def test_minari_dataset_with_a_deleted_part_file_is_an_error_naming_it(minari_dir, tmp_path):
    whole = from_minari(DATASET, progress=False)
    assert len(whole) == 8 and whole["seed"] == list(range(8))
    copy = tmp_path / "copy"
    shutil.copytree(minari_dir / DATASET, copy)
    missing = copy / "data" / "3" / "part-0.arrow"
    missing.unlink()
    with pytest.raises(FileNotFoundError, match=rf"episode 3 of 8: its data file \(part-\*\.arrow\) is missing from {copy}/data/3"):
        from_minari(copy, progress=False)
    with pytest.raises(FileNotFoundError, match="episode 3 of 8"):  # through the loader train.py uses
        load_episodes(str(copy), progress=False)


def test_minari_part_file_from_another_episode_is_an_error(minari_dir, tmp_path):
    """Episode files that do not match their metadata (here episode 2's data under episode 5) are refused."""
    copy = tmp_path / "copy"
    shutil.copytree(minari_dir / DATASET, copy)
    lengths = [json.loads((copy / "data" / str(i) / "metadata.json").read_text())["total_steps"] for i in range(8)]
    a, b = next((i, j) for i in range(8) for j in range(8) if lengths[i] != lengths[j])
    shutil.copy(copy / "data" / str(a) / "part-0.arrow", copy / "data" / str(b) / "part-0.arrow")
    with pytest.raises(ValueError, match=rf"episode {b}: {lengths[a]} steps read but its metadata.json records {lengths[b]}"):
        from_minari(copy, progress=False)


def _saved(tmp_path, name, episodes) -> str:
    datasets.Dataset.from_dict({k: [e[k] for e in episodes] for k in episodes[0]}).save_to_disk(tmp_path / name)
    return str(tmp_path / name)


def test_empty_episode_and_text_columns_are_named_not_called_ragged(minari_dir, tmp_path):
    real = from_minari(DATASET, progress=False).select_columns(
        ["observations", "actions", "rewards", "terminations", "truncations"]
    )
    ep = {k: np.asarray(v).tolist() for k, v in real.with_format("numpy")[0].items()}
    empty = {k: [] for k in ep}
    path = _saved(tmp_path, "empty", [ep, empty])
    with pytest.raises(ValueError, match=r"empty: episode 1: empty episode \(0 steps\)"):
        load_episodes(path, progress=False)
    text = dict(ep, rewards=[str(r) for r in ep["rewards"]])
    path = _saved(tmp_path, "text", [text])
    with pytest.raises(ValueError, match=r"episode 0, field 'rewards': expected numbers, got str values"):
        load_episodes(path, progress=False)


def test_mixture_weights_must_sum_to_one():
    env = gym.make("Hopper-v5")
    with pytest.raises(ValueError, match=r"sum to 1, got 0\.5 \+ 0\.7 = 1\.2"):
        make_policy("random:0.5,random:0.7", env, 0)
    with pytest.raises(ValueError, match=r"give every component a weight"):
        make_policy("random:0.5,random", env, 0)
    assert make_policy("random:0.25,random:0.75", env, 0).weights.tolist() == [0.25, 0.75]
    assert make_policy("random,random", env, 0).weights.tolist() == [0.5, 0.5]
    env.close()


# The same `hf-s4dm data build` run by two processes released at once (a file barrier), so that both find no
# dataset and both set out to build it.
_BUILD = """
import sys, time, pathlib
from hf_s4dm.cli import main
go = pathlib.Path(sys.argv[1])
print("ready", flush=True)
while not go.exists():
    time.sleep(0.002)
sys.exit(main(["data", "build", "fetchreach-random", "--size", "6", "--quiet"]))
"""


def test_concurrent_data_builds_wait_for_one_another_and_reuse_the_dataset(tmp_path):
    env = dict(os.environ, MINARI_DATASETS_PATH=str(tmp_path / "minari"), OMP_NUM_THREADS="1")
    go = tmp_path / "go"
    procs = [
        subprocess.Popen([sys.executable, "-c", _BUILD, str(go)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env)  # fmt: skip
        for _ in range(2)
    ]
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    go.touch()
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, out + err[-3000:]
    first = [line for line in outs[0][0].splitlines() if line.startswith("Minari dataset ")]
    second = [line for line in outs[1][0].splitlines() if line.startswith("Minari dataset ")]
    assert first and first == second  # both name the same dataset: 6 episodes, 300 steps
    assert "(6 episodes, 300 steps)" in first[0]
    dataset_id = first[0].split()[2]
    os.environ["MINARI_DATASETS_PATH"], old = str(tmp_path / "minari"), os.environ.get("MINARI_DATASETS_PATH")
    try:
        episodes = from_minari(dataset_id, progress=False)  # whole and intact
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH")
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
    assert len(episodes) == 6 and episodes["seed"] == list(range(6))


# ------------------------------------------------------------------ evaluation: faults apart, NaN refused


def _hopper_model() -> S4DecisionModel:
    torch.manual_seed(0)
    cfg = S4DecisionConfig(state_dim=11, act_dim=3, hidden_size=16, n_layer=1, d_state=8, max_ep_len=1000,
                           max_length=20, env_id="Hopper-v5", state_mean=[0.0] * 11, state_std=[1.0] * 11)  # fmt: skip
    return S4DecisionModel(cfg).eval()


class BrokenBySeed(gym.Wrapper):
    """A real Hopper-v5 that misbehaves by episode seed: seed % 4 == 1 -> reset raises; 2 -> a None reward at
    step 3; 3 -> an observation of the wrong shape at step 2; 0 -> plays normally."""

    def reset(self, *, seed=None, options=None):
        self.kind, self.t = (seed or 0) % 4, 0
        if self.kind == 1:
            raise RuntimeError("the simulator could not load its model")
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        if self.kind == 2 and self.t == 3:
            reward = None
        if self.kind == 3 and self.t == 2:
            obs = obs[:5]
        return obs, reward, terminated, truncated, info


def test_faulted_episodes_are_counted_apart_with_their_reason():
    from hf_s4dm.envs.make import make_env

    model = _hopper_model()
    result = evaluate(model, n_episodes=4, seed=0, max_episode_steps=20, progress=False,
                      env_fn=lambda: BrokenBySeed(make_env("Hopper-v5", max_episode_steps=20)))  # fmt: skip
    faults = [e.fault for e in result.episodes]
    assert faults[0] is None
    assert faults[1] == "env error: reset raised RuntimeError: the simulator could not load its model"
    assert faults[2] == "env error: step returned reward None, not a number"
    assert faults[3] == "env error: step returned an observation has shape (5,), the observation space (11,)"
    agg = result.aggregates()
    assert agg["episodes"] == 1 and agg["faults"] == 3
    clean = evaluate(model, n_episodes=1, seed=0, max_episode_steps=20, progress=False)
    # the mean of the one played episode only (batch 4 vs 1: float32 rounding in the model's matmuls)
    assert agg["return_mean"] == pytest.approx(clean.aggregates()["return_mean"], rel=1e-6)
    assert agg["length_mean"] == clean.episodes[0].length


def test_an_evaluation_where_every_episode_faulted_is_an_error():
    from hf_s4dm.envs.make import make_env

    class FailsAtFirstStep(gym.Wrapper):
        def step(self, action):
            raise RuntimeError("mj_step: simulation unstable")

    with pytest.raises(EvaluationFaulted, match=r"all 3 episodes faulted.*step raised RuntimeError.*x3"):
        evaluate(_hopper_model(), n_episodes=3, seed=0, max_episode_steps=20, progress=False,
                 env_fn=lambda: FailsAtFirstStep(make_env("Hopper-v5", max_episode_steps=20)))  # fmt: skip


def test_non_finite_action_is_the_models_fault_not_the_simulators():
    from hf_s4dm.envs.make import make_env

    env = FaultTolerantEnv(make_env("Hopper-v5"))
    obs, _ = env.reset(seed=0)
    before = env.unwrapped.data.qpos.copy()
    _, reward, terminated, _, info = env.step(np.full(3, np.nan))
    assert terminated and info["fault"] == "model: non-finite action (NaN or inf)"
    np.testing.assert_array_equal(env.unwrapped.data.qpos, before)  # the simulator was not stepped
    env.close()


def test_evaluating_a_model_with_a_nan_weight_is_refused(tmp_path):
    model = _hopper_model()
    with torch.no_grad():
        model.blocks[0].output_linear.weight[0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"blocks\.0\.output_linear\.weight holds 1 NaN or inf value\(s\)"):
        evaluate(model, n_episodes=1, seed=0, max_episode_steps=5, progress=False)
    model.save_pretrained(tmp_path / "ckpt")  # the same through `hf-s4dm evaluate`
    with pytest.raises(ValueError, match=r"output_linear\.weight holds 1 NaN"):
        evaluate_checkpoints([tmp_path / "ckpt"], n_episodes=1, targets="high", max_episode_steps=5,
                             progress=False)  # fmt: skip


def test_truncated_safetensors_names_the_file(tmp_path):
    _hopper_model().save_pretrained(tmp_path / "ckpt")
    weights = tmp_path / "ckpt" / "model.safetensors"
    with open(weights, "r+b") as f:
        f.truncate(weights.stat().st_size // 2)
    with pytest.raises(ValueError, match=rf"{weights}: not a readable safetensors file .*truncated or corrupt"):
        load_checkpoint(tmp_path / "ckpt")


# ------------------------------------------------------------------ examples/train.py: arguments, folder, crashes

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "examples" / "train.py"


def _train_main():
    from hf_s4dm.training.train import main

    return main


def train_args(out: Path, steps: int = 8, dataset: str = DATASET) -> list[str]:
    return [
        "--dataset", dataset, "--model_type", "s4dm", "--output_dir", str(out), "--max_steps", str(steps),
        "--per_device_train_batch_size", "8", "--learning_rate", "1e-3", "--warmup_steps", "0",
        "--logging_steps", "2", "--hidden_size", "16", "--n_layer", "1", "--d_state", "8", "--mode", "diag",
        "--context_length", "10", "--validation_episodes", "0", "--eval_episodes", "0", "--eval_strategy", "no",
        "--save_strategy", "steps", "--save_steps", "4", "--save_total_limit", "5", "--disable_tqdm", "true",
        "--seed", "3",
    ]  # fmt: skip


def _env(minari_dir) -> dict:
    return dict(os.environ, MINARI_DATASETS_PATH=str(minari_dir), OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--eval_max_episode_steps", "0"], r"--eval_max_episode_steps must be a positive integer"),
        (["--eval_context", "0"], r"--eval_context K must be a positive number of steps, got 0"),
        (["--eval_episodes", "-1"], r"--eval_episodes must be >= 0"),
        (["--eval_target_returns", "abc"], r"--eval_target_returns 'abc': 'abc' is not a number"),
        (["--eval_target_returns", "3600,nan"], r"'nan' is not a finite return"),
        (["--model_type", "dt", "--d_state", "16"], r"--model_type dt does not use --d_state \(s4dm only\)"),
        (["--model_type", "bc", "--seed_preset", "true", "--n_head", "2"],
         r"--model_type bc does not use --seed_preset \(s4dm only\), --n_head \(dt only\)"),
        (["--model_type", "s4dm", "--context_steps", "4"], r"does not use --context_steps \(bc only\)"),
        (["--d_state", "7"], r"--d_state=7: must be even"),
        (["--mode", "diag", "--init", "hippo"], r"--init='hippo'"),
        (["--hidden_size", "0"], r"--hidden_size must be a positive integer, got 0"),
        (["--model_type", "dt", "--hidden_size", "30", "--n_head", "4"], r"--n_head 4: must be a positive divisor"),
        (["--gamma", "0"], r"--gamma must be in \(0, 1\]"),
        (["--padding_side", "middle"], r"--padding_side must be one of left, right"),
        (["--reward_type", "shaped"], r"--reward_type must be dense or sparse"),
    ],
)  # fmt: skip
def test_every_bad_argument_stops_before_any_data_is_read(tmp_path, extra, message):
    """The dataset does not exist: an argument error that comes first was found before any data was read."""
    out = tmp_path / "bad"
    argv = ["--dataset", "no/such/dataset-v0", "--output_dir", str(out), "--max_steps", "2", *extra]
    with pytest.raises(ValueError, match=message):
        _train_main()(argv)
    assert not out.exists() or not any(out.iterdir())


def test_env_id_other_than_the_datasets_needs_allow_env_mismatch(minari_dir, tmp_path):
    main = _train_main()
    with pytest.raises(ValueError, match=r"--env_id Walker2d-v5 but .* was recorded in Hopper-v5.*--allow_env_mismatch"):
        main(train_args(tmp_path / "a") + ["--env_id", "Walker2d-v5"])
    with pytest.raises(ValueError, match=r"state_dim=11, act_dim=3 but Walker2d-v5 has state_dim=17"):
        main(train_args(tmp_path / "a") + ["--env_id", "Walker2d-v5", "--allow_env_mismatch"])


def test_nan_blow_up_exits_non_zero_before_its_next_checkpoint(minari_dir, tmp_path):
    out = tmp_path / "blowup"
    argv = train_args(out, steps=40) + ["--learning_rate", "1e6", "--max_grad_norm", "0", "--save_steps", "2",
                                        "--logging_steps", "1"]  # fmt: skip
    proc = subprocess.run([sys.executable, str(TRAIN), *argv], capture_output=True, text=True, env=_env(minari_dir),
                          timeout=600)  # fmt: skip
    assert proc.returncode != 0
    found = re.search(r"training diverged at step (\d+): (the loss is nan|the gradient norm is nan|the optimizer "
                      r"step left \d+ of \d+ values of parameter \S+ NaN or inf)", proc.stderr)  # fmt: skip
    assert found, proc.stderr[-3000:]
    step = int(found.group(1))
    saved = sorted(int(p.name.split("-")[1]) for p in out.glob("checkpoint-*"))
    assert saved and max(saved) < step  # nothing of the diverged step (or after it) was saved
    assert f"the last good checkpoint is {out / f'checkpoint-{max(saved)}'}" in proc.stderr
    for row in (json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()):
        if "loss" in row:  # what was logged is a real loss: never a NaN averaged away into 0.0
            assert math.isfinite(row["loss"]) and row["step"] < step
    assert not (out / "model.safetensors").exists()


# Runs examples/train.py and kills itself with SIGKILL in the middle of writing checkpoint-8's weights: half of
# model.safetensors is on disk when the process dies, as with a kill -9 (or an OOM kill) during the save.
_KILLED_DURING_SAVE = """
import os, runpy, signal, sys
import transformers.modeling_utils as mu
real = mu.safe_save_file
def save_and_die(tensors, filename, *args, **kwargs):
    real(tensors, filename, *args, **kwargs)
    if "checkpoint-8" in str(filename):
        size = os.path.getsize(filename)
        with open(filename, "r+b") as f:
            f.truncate(size // 2)
        os.kill(os.getpid(), signal.SIGKILL)
mu.safe_save_file = save_and_die
sys.argv = [sys.argv[1], *sys.argv[2:]]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_kill_during_a_checkpoint_save_then_resume_ends_bit_identical(minari_dir, tmp_path, caplog):
    main = _train_main()
    main(train_args(tmp_path / "whole", steps=12))  # the uninterrupted run
    out = tmp_path / "killed"
    proc = subprocess.run([sys.executable, "-c", _KILLED_DURING_SAVE, str(TRAIN), *train_args(out, steps=12)],
                          capture_output=True, text=True, env=_env(minari_dir), timeout=600)  # fmt: skip
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    assert (out / "checkpoint-4").is_dir() and not (out / "checkpoint-8").exists()
    assert (out / LOCK_FILE).exists()  # left behind by the dead process
    # what a save interrupted under older code left: a checkpoint-N folder with a 0-byte config.json
    shutil.copytree(out / "checkpoint-4", out / "checkpoint-9")
    (out / "checkpoint-9" / "config.json").write_text("")
    with caplog.at_level(logging.WARNING):
        main(train_args(out, steps=12))
    text = caplog.text
    assert "took over the lock left by pid" in text
    assert f"skipping {out / 'checkpoint-9'}: config.json is empty" in text
    assert "a checkpoint save that did not finish" in text  # the .partial-checkpoint-8 folder, removed
    assert not list(out.glob(".partial-*"))
    a = load_file(tmp_path / "whole" / "model.safetensors")
    b = load_file(out / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((out / "checkpoint-12" / "trainer_state.json").read_text())["global_step"] == 12


def test_two_train_processes_into_one_folder(minari_dir, tmp_path, caplog):
    """A second examples/train.py into a live run's folder stops at once naming the first; once the first is
    gone (kill -9), its lock is stale and the next run takes it over."""
    out = tmp_path / "shared"
    env = _env(minari_dir)
    first = subprocess.Popen([sys.executable, str(TRAIN), *train_args(out, steps=100_000), "--save_strategy", "no"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)  # fmt: skip
    try:
        deadline = time.time() + 300
        while not ((out / LOCK_FILE).is_file() and f'"pid": {first.pid}' in (out / LOCK_FILE).read_text()):
            assert first.poll() is None and time.time() < deadline, "the first run never took the lock"
            time.sleep(0.2)
        second = subprocess.run([sys.executable, str(TRAIN), *train_args(out, steps=4)], capture_output=True,
                                text=True, env=env, timeout=600)  # fmt: skip
        assert second.returncode != 0
        assert re.search(rf"{out} is in use by another run \(pid {first.pid} on .*train\.py .*--output_dir {out}",
                         second.stderr), second.stderr[-3000:]  # fmt: skip
        assert first.poll() is None  # the first run goes on, untouched
    finally:
        first.kill()
        first.wait()
    with caplog.at_level(logging.WARNING):
        _train_main()(train_args(out, steps=4))
    assert f"took over the lock left by pid {first.pid}" in caplog.text
    assert (out / "checkpoint-4").is_dir() and not (out / LOCK_FILE).exists()  # released on exit


def test_a_finished_folder_of_another_dataset_or_model_stops_before_training(minari_dir, tmp_path):
    main = _train_main()
    out = tmp_path / "run"
    main(train_args(out, steps=8))  # checkpoint-4 and checkpoint-8
    identity = json.loads((out / "run.json").read_text())
    assert identity["dataset"]["id"] == DATASET and identity["dataset"]["episodes"] == 8
    assert identity["architecture"]["hidden_size"] == 16 and identity["architecture"]["model_type"] == "s4_decision"
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}

    with pytest.raises(ValueError, match=r"its model differs in hidden_size \(16, this run 32\).*use "
                                         r"--overwrite_output_dir, or another --output_dir"):  # fmt: skip
        main(train_args(out, steps=8) + ["--hidden_size", "32"])
    other = "test/hopper/other-v0"
    collect("Hopper-v5", "random", n_episodes=6, dataset_id=other, seed=100, progress=False)
    with pytest.raises(ValueError, match=rf"its dataset is {DATASET}, 8 episodes, fingerprint \w+; this run's is "
                                         rf"{other}, 6 episodes"):  # fmt: skip
        main(train_args(out, steps=8, dataset=other))
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == before  # nothing touched

    # a folder from before run.json: the architecture of its checkpoint still stops a mismatched resume
    (out / "run.json").unlink()
    with pytest.raises(ValueError, match=r"hidden_size \(16, this run 32\)"):
        main(train_args(out, steps=8) + ["--hidden_size", "32"])

    main(train_args(out, steps=4, dataset=other) + ["--overwrite_output_dir"])  # starts over, on purpose:
    # the earlier run's checkpoints are gone, so no later resume can continue from its checkpoint-8
    assert json.loads((out / "run.json").read_text())["dataset"]["id"] == other
    state = json.loads((out / "checkpoint-4" / "trainer_state.json").read_text())
    assert state["global_step"] == 4 and sorted(p.name for p in out.glob("checkpoint-*")) == ["checkpoint-4"]


def test_a_parameter_gone_nan_stops_training_at_that_step(minari_dir, tmp_path):
    """The parameter check: an update that leaves a NaN weight (here written by a callback after the third
    optimizer step, as a broken optimizer or a bad all-reduce would) stops the run before the step is logged."""
    from transformers import TrainerCallback, TrainingArguments

    from hf_s4dm.data import DecisionTrajectoryCollator
    from hf_s4dm.training import DecisionTrainer, TrainingDiverged

    class PoisonAfterThirdUpdate(TrainerCallback):
        def on_optimizer_step(self, args, state, control, model=None, **kwargs):
            if state.global_step == 2:
                with torch.no_grad():
                    model.embed_state.weight[0, 0] = float("nan")

    collator = DecisionTrajectoryCollator(from_minari(DATASET, progress=False), context_length=10,
                                          max_ep_len=1000, env_id="Hopper-v5")  # fmt: skip
    args = TrainingArguments(output_dir=str(tmp_path), max_steps=6, per_device_train_batch_size=4, save_steps=2,
                             logging_steps=1, remove_unused_columns=False, use_cpu=True, disable_tqdm=True,
                             report_to="none", logging_nan_inf_filter=False)  # fmt: skip
    trainer = DecisionTrainer(model=_hopper_model().train(), args=args, train_dataset=collator.segments(24),
                              data_collator=collator, callbacks=[PoisonAfterThirdUpdate()])  # fmt: skip
    with pytest.raises(TrainingDiverged, match=r"diverged at step 3: the optimizer step left 1 of \d+ values of "
                                               rf"parameter embed_state\.weight NaN.*{tmp_path}/checkpoint-2"):  # fmt: skip
        trainer.train()
    assert sorted(p.name for p in tmp_path.glob("checkpoint-*")) == ["checkpoint-2"]
    assert [h["step"] for h in trainer.state.log_history if "loss" in h] == [1, 2]
