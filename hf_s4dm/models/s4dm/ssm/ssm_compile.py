"""A pure tensor function compiled once per input signature, or run eagerly.

`CompiledFunction(fn).specialise(device, example_args)` returns what to call for arguments like
`example_args`, specialised on their signature (shapes, dtypes, devices and the non-tensor values; for the
recurrent step: once per batch size, device and dtype). Values that change every call (the timestep, the state)
never rebuild it. Three routes, fastest first:

- CPU: AOTInductor. `fn` is exported (`torch.export`) and compiled ahead of time into a package. Calls go
  straight to the package loader's C++ `run(list_of_tensors)`, with no Dynamo frame evaluation, guards or
  AOTAutograd wrappers on the path. At batch 1 that path costs more than the kernels: see BENCHMARKS.md,
  `benchmarks/step_call_path.py`. Packages are kept on disk under Inductor's cache directory
  (`hf_s4dm_aoti/`), keyed by the exported graph's code, the inputs' shapes, dtypes and strides, the torch
  version and the Inductor options. A later process loads one in well under a second instead of compiling it
  again. The arguments are a run of tensors followed by one structured argument (the step's weights), whose
  tensors are flattened once per object, not per call. HF_S4DM_AOTI=0 skips this route.
- Otherwise, or where the package cannot be built: `torch.compile(dynamic=False, fullgraph=True)` (Inductor)
  of a private copy of `fn`'s code object. Dynamo keeps its compiled graphs per code object and gives up after 8
  (`recompile_limit`); one graph per copy also means one guard check per call.
- Eager, with the same numbers, where compiling is switched off (HF_S4DM_COMPILE=0), impossible (no C++
  compiler for Inductor on the CPU, no Triton on CUDA, another device, a Python that Dynamo does not support),
  or fails. A warning says why, once per reason and process.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import types
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils._pytree import tree_flatten, tree_leaves, tree_unflatten

ENV_VAR = "HF_S4DM_COMPILE"  # "0" (or false / no / off) runs the step eagerly
AOTI_ENV_VAR = "HF_S4DM_AOTI"  # "0": compile with torch.compile, not AOTInductor
_OFF = ("0", "false", "no", "off")
# Inductor options: fused multiply-adds in the generated C++ (off by default there, for bitwise agreement with
# eager; the step's own tests bound the difference), and the wrapper that calls the kernels in C++ rather
# than Python (the step is a few dozen small kernels, where that wrapper is a large share of the time).
INDUCTOR_OPTIONS = {"cpp.enable_floating_point_contract_flag": "fast", "cpp_wrapper": True}


def _why_eager(device_type: str) -> str | None:
    """Why `fn` cannot be compiled for this device type (None: it can), from what is installed."""
    try:
        if not torch._dynamo.is_dynamo_supported():
            return "torch.compile does not support this Python or platform"
    except Exception as err:  # noqa: BLE001 - any failure here means: do not compile
        return f"torch.compile is unavailable ({type(err).__name__}: {err})"
    if device_type == "cpu":
        try:
            from torch._inductor.cpp_builder import get_cpp_compiler

            get_cpp_compiler()
        except Exception as err:  # noqa: BLE001
            return f"Inductor found no C++ compiler for the CPU ({type(err).__name__}); install g++ or set CXX"
        return None
    if device_type == "cuda":
        from torch.utils._triton import has_triton

        return None if has_triton() else "Inductor needs Triton for CUDA, and it is not installed"
    return f"compiling is not set up for {device_type} devices"


def signature(args: Any) -> tuple:
    """What a compiled graph is specialised on: every tensor's shape, dtype, device and requires_grad, and
    every other leaf's value."""
    return tuple(
        (tuple(x.shape), x.dtype, x.device, x.requires_grad) if isinstance(x, torch.Tensor) else x
        for x in tree_leaves(args)
    )


class CompiledFunction:
    """`fn` compiled per input signature, else `fn` itself; see the module docstring."""

    def __init__(self, fn: Callable, what: str) -> None:
        self.fn, self.what = fn, what
        self._by_signature: dict[tuple, _Compiled] = {}
        self._failed: dict[str, str] = {}  # device type -> why compiling failed there
        self._said: set[str] = set()
        self.builds = 0  # graphs built or loaded (AOTInductor packages and torch.compile graphs)

    def eager_reason(self, device: torch.device) -> str | None:
        """Why calls on `device` run eagerly, or None when they are compiled."""
        flag = os.environ.get(ENV_VAR, "1").strip().lower()
        if flag in _OFF:
            return f"{ENV_VAR}={os.environ[ENV_VAR]}"
        if device.type not in self._failed:
            reason = _why_eager(device.type)
            if reason is None:
                return None
            self._failed[device.type] = reason
        return self._failed[device.type]

    def specialise(self, device: torch.device, example_args: tuple) -> Callable:
        """What to call with arguments like `example_args`: the compiled copy for their signature, or `fn`."""
        reason = self.eager_reason(device)
        if reason is not None:
            self._say(reason)
            return self.fn
        key = signature(example_args)
        compiled = self._by_signature.get(key)
        if compiled is None:
            compiled = self._by_signature[key] = _Compiled(self, device.type)
        return compiled

    def _fail(self, device_type: str, err: Exception) -> None:
        first_line = (str(err).strip().splitlines() or [""])[0][:200]
        reason = self._failed[device_type] = f"compiling failed ({type(err).__name__}: {first_line})"
        self._say(reason)

    def _say(self, reason: str) -> None:
        self._say_once(f"hf_s4dm: {self.what} runs eagerly (same numbers, slower): {reason}")

    def _say_once(self, message: str) -> None:
        if message not in self._said:
            self._said.add(message)
            warnings.warn(message, RuntimeWarning, stacklevel=5)


class _Compiled:
    """`owner.fn` compiled for one signature: an AOTInductor package on the CPU, else a torch.compile copy of its
    code object (its own Dynamo cache), else `owner.fn` itself."""

    def __init__(self, owner: CompiledFunction, device_type: str) -> None:
        fn = owner.fn
        copy = types.FunctionType(fn.__code__.replace(), fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)
        self.owner, self.device_type = owner, device_type
        options = dict(INDUCTOR_OPTIONS) if device_type == "cpu" else None
        self.compiled: Callable | None = torch.compile(copy, dynamic=False, fullgraph=True, options=options)
        self.ahead: _AheadOfTime | None = None
        self._try_ahead = device_type == "cpu" and os.environ.get(AOTI_ENV_VAR, "1").strip().lower() not in _OFF

    def __call__(self, *args):
        if self.ahead is not None:
            return self.ahead(*args)
        if self._try_ahead:
            self._try_ahead = False
            try:
                self.ahead = _AheadOfTime(self.owner.fn, args)
                self.owner.builds += 1
                return self.ahead(*args)
            except Exception as err:  # noqa: BLE001 - an export or compiler failure, or the inputs' fault
                self.owner.fn(*args)  # raises the inputs' own error, if that is what it was
                first_line = (str(err).strip().splitlines() or [""])[0][:200]
                self.owner._say_once(
                    f"hf_s4dm: {self.owner.what}: AOTInductor could not build it ({type(err).__name__}: "
                    f"{first_line}); torch.compile runs it instead (same numbers, a slower call path)"
                )
        if self.compiled is not None and self.device_type not in self.owner._failed:
            try:
                out = self.compiled(*args)
                if not getattr(self, "_counted", False):
                    self._counted = True
                    self.owner.builds += 1
                return out
            except Exception as err:  # noqa: BLE001 - a compiler failure, or the inputs' fault (decided below)
                out = self.owner.fn(*args)  # raises the inputs' own error, if that is what it was
                self.compiled = None
                self.owner._fail(self.device_type, err)
                return out
        return self.owner.fn(*args)


class _FlatModule(torch.nn.Module):
    """`fn(*args)` as a module of the args' tensors alone (what torch.export traces); the other leaves are
    constants of the graph."""

    def __init__(self, fn: Callable, leaves: list, spec, where: list[int]) -> None:
        super().__init__()
        self.fn, self.leaves, self.spec, self.where = fn, leaves, spec, where

    def forward(self, *tensors):
        flat = list(self.leaves)
        for i, t in zip(self.where, tensors):
            flat[i] = t
        return self.fn(*tree_unflatten(flat, self.spec))


def aoti_cache_dir() -> Path:
    """Where AOTInductor packages are kept: `hf_s4dm_aoti/` under Inductor's cache directory
    (TORCHINDUCTOR_CACHE_DIR, by default a folder in the system temp directory)."""
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    return Path(cache_dir()) / "hf_s4dm_aoti"


class _AheadOfTime:
    """`fn` exported and compiled by AOTInductor for the signature of `args` (a run of tensors, then one
    structured argument), called through the package loader's C++ `run`. Builds the package, or loads it from
    `aoti_cache_dir()`."""

    def __init__(self, fn: Callable, args: tuple) -> None:
        if not args or not all(isinstance(x, torch.Tensor) for x in args[:-1]):
            raise TypeError("the arguments must be tensors, then one structured argument")
        leaves, spec = tree_flatten(args)
        where = [i for i, x in enumerate(leaves) if isinstance(x, torch.Tensor)]
        tensors = [leaves[i] for i in where]
        if not all(t.is_contiguous() for t in tensors):
            raise ValueError("every tensor argument must be contiguous (the package is built for their strides)")
        exported = torch.export.export(_FlatModule(fn, leaves, spec, where), tuple(tensors), strict=False)
        key = hashlib.sha256(
            "\n".join([
                exported.graph_module.code,
                repr([(tuple(t.shape), str(t.dtype), t.stride()) for t in tensors]),
                torch.__version__,
                repr(sorted(INDUCTOR_OPTIONS.items())),
            ]).encode()
        ).hexdigest()[:32]  # fmt: skip
        folder = aoti_cache_dir()
        path = folder / f"{key}.pt2"
        if not path.is_file():
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(suffix=".pt2", dir=folder)
            os.close(fd)
            try:
                # a copy: AOTInductor adds its own entries to the dict it is given
                torch._inductor.aoti_compile_and_package(
                    exported, package_path=tmp, inductor_configs=dict(INDUCTOR_OPTIONS)
                )
                os.replace(tmp, path)  # atomic: a concurrent process sees no package or a whole one
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        self.loader = torch._inductor.aoti_load_package(str(path)).loader
        self.out_spec = exported.call_spec.out_spec
        # a flat tuple of tensors (the step's) is returned as such, without a pytree walk per call
        spec = self.out_spec
        self._flat_out = spec.type is tuple and all(spec.child(i).is_leaf() for i in range(spec.num_children))
        self.n_head = len(args) - 1
        self._tail: Any = None
        self._tail_tensors: list[torch.Tensor] = []

    def __call__(self, *args):
        tail = args[-1]
        if tail is not self._tail:  # a new structured argument (the step: once per rollout)
            tensors = [x for x in tree_leaves(tail) if isinstance(x, torch.Tensor)]
            if not all(t.is_contiguous() for t in tensors):
                raise ValueError("every tensor argument must be contiguous (the package is built for their strides)")
            self._tail, self._tail_tensors = tail, tensors
        head = [x if x.is_contiguous() else x.contiguous() for x in args[:-1]]
        out = self.loader.run([*head, *self._tail_tensors])
        return tuple(out) if self._flat_out else tree_unflatten(out, self.out_spec)


def compiled(fn: Callable, what: str) -> CompiledFunction:
    """`fn` behind a `CompiledFunction`."""
    return CompiledFunction(fn, what)
