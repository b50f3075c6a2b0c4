"""The S4 layer of S4DM: kernels (dplr = S4 with HiPPO-LegS and the Cauchy kernel; diag = S4D), the causal
FFT convolution and its recurrence (complex, and the real form the compiled step runs), the residual block,
the optimizer groups of the SSM parameters, and compiling a step with an eager fallback.

Files here import only torch, numpy, the standard library and each other (single-level relative imports): they
are copied flat into `trust_remote_code` checkpoints.
"""

from .ssm_block import ACTIVATIONS, S4Block
from .ssm_compile import CompiledFunction, compiled
from .ssm_kernel_diag import S4DKernel
from .ssm_kernel_dplr import S4DPLRKernel
from .ssm_layer import INITS, MODES, S4Layer
from .ssm_optim import register_ssm_parameter, ssm_parameter_groups
from .ssm_step_real import RealRun, run, zero_state

__all__ = [
    "ACTIVATIONS",
    "INITS",
    "MODES",
    "CompiledFunction",
    "RealRun",
    "S4Block",
    "S4DKernel",
    "S4DPLRKernel",
    "S4Layer",
    "register_ssm_parameter",
    "compiled",
    "run",
    "ssm_parameter_groups",
    "zero_state",
]
