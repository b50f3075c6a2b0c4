"""A pure tensor function compiled by `torch.compile` (Inductor) once per input signature, or run eagerly.

`CompiledFunction(fn).specialise(device, example_args)` returns what to call for arguments like
`example_args`: a compiled copy of `fn` made for their signature (shapes, dtypes, devices and the non-tensor
values; for the recurrent step: once per batch size, device and dtype), or `fn` itself. Each signature gets its
own copy of `fn`'s code object: Dynamo keeps its compiled graphs per code object and gives up after 8
(`recompile_limit`), and one graph per copy also means one guard check per call. The copy is compiled with
`dynamic=False, fullgraph=True`; values that change every call (the timestep, the state) never recompile it.

`fn` runs eagerly, with the same numbers, where compiling is switched off (HF_S4DM_COMPILE=0), impossible (no
C++ compiler for Inductor on the CPU, no Triton on CUDA, another device, a Python that Dynamo does not
support), or fails; a warning says why, once per reason and process.
"""

from __future__ import annotations

import os
import types
import warnings
from collections.abc import Callable
from typing import Any

import torch
from torch.utils._pytree import tree_leaves

ENV_VAR = "HF_S4DM_COMPILE"  # "0" (or false / no / off) runs the step eagerly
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
        if reason not in self._said:
            self._said.add(reason)
            warnings.warn(
                f"hf_s4dm: {self.what} runs eagerly (same numbers, slower): {reason}", RuntimeWarning, stacklevel=5
            )


class _Compiled:
    """A compiled copy of `owner.fn` (its own code object, so its own Dynamo cache) for one signature."""

    def __init__(self, owner: CompiledFunction, device_type: str) -> None:
        fn = owner.fn
        copy = types.FunctionType(fn.__code__.replace(), fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)
        self.owner, self.device_type = owner, device_type
        options = INDUCTOR_OPTIONS if device_type == "cpu" else None
        self.compiled: Callable | None = torch.compile(copy, dynamic=False, fullgraph=True, options=options)

    def __call__(self, *args):
        if self.compiled is not None and self.device_type not in self.owner._failed:
            try:
                return self.compiled(*args)
            except Exception as err:  # noqa: BLE001 - a compiler failure, or the inputs' fault (decided below)
                out = self.owner.fn(*args)  # raises the inputs' own error, if that is what it was
                self.compiled = None
                self.owner._fail(self.device_type, err)
                return out
        return self.owner.fn(*args)


def compiled(fn: Callable, what: str) -> CompiledFunction:
    """`fn` behind a `CompiledFunction`."""
    return CompiledFunction(fn, what)
