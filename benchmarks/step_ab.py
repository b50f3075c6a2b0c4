"""S4DM's `step` at another git revision against the working tree's, timed alternately in one process.

    python benchmarks/step_ab.py --against REV [--modes dplr diag] [--batch 1 16] [--t 100] [--repeats 200]

For a change to the step (the model, its SSM layers and the step's graph, all under hf_s4dm/models/s4dm/): that
folder as it is at REV is loaded as a second package beside the current one (the configuration class and every
module outside it are the working tree's, so only changes under that folder are compared), both models get the
same weights, and each is advanced to position t. Then one action of each
is timed, alternating, in two settings: after a DT K = 20 call each (the caches as a rollout leaves them, as in
step_latency.py), and back to back. Before timing it checks that both give the same actions. Hidden 128, 3
layers, 1 thread, as step_latency.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import subprocess
import sys
import tempfile
import types
from pathlib import Path

import torch
from transformers import DecisionTransformerModel

from hf_s4dm import S4DecisionConfig
from hf_s4dm.models.dt import dt_config
from hf_s4dm.models.s4dm import configuration_s4dm, modeling_s4dm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.step_latency import ACT_DIM, STATE_DIM, K, dt_call, timed_interleaved  # noqa: E402

FOLDER = "hf_s4dm/models/s4dm"


def module_at(rev: str, folder: Path):
    """modeling_s4dm.py as it is at `rev`, imported with the rest of FOLDER at `rev` as a second package: its
    relative imports resolve within that copy, except the configuration (the working tree's class, so that one
    config builds both models) and imports from outside FOLDER (the working tree's)."""
    try:
        archive = subprocess.run(["git", "archive", rev, FOLDER], cwd=ROOT, capture_output=True, check=True).stdout
    except subprocess.CalledProcessError as err:
        raise SystemExit(f"--against {rev}: git cannot read {FOLDER} there ({err.stderr.decode().strip()})") from err
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    name = "hf_s4dm.models._s4dm_before"
    package = types.ModuleType(name)
    package.__path__ = [str(folder / FOLDER)]  # a package whose __init__ is not run (it registers the classes)
    sys.modules[name] = package
    sys.modules[f"{name}.configuration_s4dm"] = configuration_s4dm
    return importlib.import_module(f"{name}.modeling_s4dm")


def advanced(model, B: int, t: int):
    """A `step` call at position t (the cache advanced through t steps, not timed), and the action at t - 1."""
    s, r = torch.randn(B, STATE_DIM), torch.randn(B, 1)
    action, cache = None, None
    for i in range(t):
        action, cache = model.step(s, r, torch.full((B,), i), prev_actions=action, cache=cache)
    steps = torch.full((B,), t)
    return (lambda: model.step(s, r, steps, prev_actions=action, cache=dataclasses.replace(cache))), action


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", required=True, help="the git revision to compare with (e.g. HEAD, a commit)")
    p.add_argument("--modes", nargs="+", default=["dplr", "diag"], choices=["dplr", "diag"])
    p.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    p.add_argument("--t", type=int, default=100)
    p.add_argument("--repeats", type=int, default=200)
    args = p.parse_args(argv)
    if args.t < 1 or args.repeats < 1 or min(args.batch) < 1:
        p.error("--t, --repeats and every --batch must be at least 1")
    torch.set_num_threads(1)
    cpu = torch.device("cpu")
    dt = DecisionTransformerModel(
        dt_config(max_length=K + 1, dropout=0.1, state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=128, n_layer=3,
                  n_head=1, max_ep_len=4096)
    ).eval()  # fmt: skip
    print(f"S4DM step at {args.against} (before) and in the working tree (after); hidden 128, 3 layers, 1 thread, "
          f"t = {args.t}; median ms of {args.repeats} alternating calls")  # fmt: skip
    print(f"{'mode':<6}{'B':>4}{'':>3}{'after DT: before':>18}{'after':>8}{'ratio':>7}{'back to back: before':>23}"
          f"{'after':>8}{'ratio':>7}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        before_module = module_at(args.against, Path(tmp))
        for mode in args.modes:
            cfg = S4DecisionConfig(state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=128, n_layer=3, mode=mode,
                                   max_ep_len=max(4096, args.t + 1))  # fmt: skip
            after = modeling_s4dm.S4DecisionModel(cfg).eval()  # built outside inference_mode, as a user's
            before = before_module.S4DecisionModel(cfg).eval()
            before.load_state_dict(after.state_dict())
            for B in args.batch:
                with torch.inference_mode():
                    torch.manual_seed(B)
                    call_b, act_b = advanced(before, B, args.t)
                    torch.manual_seed(B)
                    call_a, act_a = advanced(after, B, args.t)
                    diff = (act_a - act_b).abs().max().item()
                    if diff > 1e-5:
                        raise SystemExit(f"{mode} batch {B}: the two steps' actions differ by {diff:.2e} at t = "
                                         f"{args.t - 1}; time only changes that keep the numbers")  # fmt: skip
                    other = dt_call(dt, B, K, cpu)
                    cold = timed_interleaved([call_b, other, call_a, other], args.repeats, cpu)
                    warm = timed_interleaved([call_b, call_a], args.repeats, cpu)
                    print(f"{mode:<6}{B:>4}{'':>3}{1e3 * cold[0]:>18.3f}{1e3 * cold[2]:>8.3f}{cold[2] / cold[0]:>7.2f}"
                          f"{1e3 * warm[0]:>23.3f}{1e3 * warm[1]:>8.3f}{warm[1] / warm[0]:>7.2f}")  # fmt: skip
    print("ratio = after / before; actions equal within 1e-5 in every row")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
