"""Optimizer settings of the SSM parameters: marked where they are made, gathered into parameter groups.

As in state-spaces/s4 `s4d.py` (`register(name, tensor, lr)`), Δ, A, B and P carry their own optimizer
settings, learning rate min(lr, ssm lr) and no weight decay, because weight decay on them would pull the
state space towards A = 0 (no memory) and a large learning rate makes the kernel unstable.
"""

from __future__ import annotations

import torch
from torch import nn

SSM_OPTIM_ATTR = "_s4_optim"

# Parameters of these modules get no weight decay (like transformers' `get_decay_parameter_names`, plus embeddings).
_NO_DECAY_MODULES = (nn.LayerNorm, nn.GroupNorm, nn.Embedding, nn.modules.batchnorm._NormBase)
if hasattr(nn, "RMSNorm"):
    _NO_DECAY_MODULES = (*_NO_DECAY_MODULES, nn.RMSNorm)


def register_ssm_parameter(module: nn.Module, name: str, tensor: torch.Tensor, lr: float) -> nn.Parameter:
    """Register `tensor` as parameter `name` of `module`, marked with lr and weight decay 0; returns it.

    The mark is an attribute on the parameter (`param._s4_optim = {"lr": lr, "weight_decay": 0.0}`) and,
    because loaders may replace parameter objects (meta-device init, `from_pretrained`), a record on the
    module (`module._s4_optim[name]`) that `ssm_parameter_groups` falls back to.
    """
    if not lr > 0:
        raise ValueError(f"{type(module).__name__}.{name}: SSM learning rate must be positive, got lr={lr}")
    param = nn.Parameter(tensor)
    module.register_parameter(name, param)
    optim = {"lr": float(lr), "weight_decay": 0.0}
    setattr(param, SSM_OPTIM_ATTR, optim)
    records = module.__dict__.setdefault(SSM_OPTIM_ATTR, {})
    records[name] = dict(optim)
    return param


def ssm_parameter_groups(model: nn.Module, lr: float, weight_decay: float) -> list[dict]:
    """Optimizer parameter groups for a model containing S4 layers; returns a list of dicts for torch.optim.

    - ordinary parameters: lr, weight_decay (weight matrices, C, D);
    - biases and the parameters of LayerNorm / other norms / nn.Embedding: lr, weight decay 0;
    - marked SSM parameters (log_dt, A, B, P): lr = min(marked lr, lr), weight decay 0, one group per lr.
    Every parameter with requires_grad lands in exactly one group (frozen ones in none); empty groups are left out.
    """
    if not lr > 0:
        raise ValueError(f"ssm_parameter_groups: lr must be positive, got {lr}")
    if weight_decay < 0:
        raise ValueError(f"ssm_parameter_groups: weight_decay must be >= 0, got {weight_decay}")
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    ssm: dict[float, list[nn.Parameter]] = {}
    seen: set[int] = set()
    for module in model.modules():
        records = module.__dict__.get(SSM_OPTIM_ATTR, {})
        for name, param in module.named_parameters(recurse=False):
            if id(param) in seen or not param.requires_grad:
                continue
            seen.add(id(param))
            optim = getattr(param, SSM_OPTIM_ATTR, None) or records.get(name)
            if optim is not None:
                ssm.setdefault(min(float(optim["lr"]), float(lr)), []).append(param)
            elif name == "bias" or name.endswith("_bias") or isinstance(module, _NO_DECAY_MODULES):
                no_decay.append(param)
            else:
                decay.append(param)
    groups = [
        {"params": decay, "lr": lr, "weight_decay": weight_decay},
        {"params": no_decay, "lr": lr, "weight_decay": 0.0},
    ]
    groups += [
        {"params": params, "lr": group_lr, "weight_decay": 0.0} for group_lr, params in sorted(ssm.items())
    ]
    return [g for g in groups if g["params"]]
