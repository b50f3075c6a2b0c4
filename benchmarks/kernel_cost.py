"""Kernel generation cost, dplr (S4: Cauchy + Woodbury) against diag (S4D: Vandermonde), 1024 to 16384 tokens.

    python benchmarks/kernel_cost.py [--H 128] [--N 64 256] [--L 1024 4096 16384] [--threads 2] [--backward] [--repeats 3]

Times `kernel(L)` (and its backward with `--backward`) for one layer of H channels; minimum of `--repeats` runs.
"""

from __future__ import annotations

import argparse
import time

import torch

from hf_s4dm.models.s4dm.ssm import S4DKernel, S4DPLRKernel


def timed(fn, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--H", type=int, default=128)
    parser.add_argument("--N", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--L", type=int, nargs="+", default=[1024, 2048, 4096, 8192, 16384])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--backward", action="store_true", help="time forward + backward")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    what = "forward + backward" if args.backward else "forward"
    print(f"CPU, {args.threads} threads; H = {args.H}; {what}; seconds, minimum of {args.repeats}")
    print(f"{'N':>5}{'L':>7}{'dplr s':>10}{'diag s':>10}{'dplr/diag':>11}")
    for N in args.N:
        for L in args.L:
            dplr = S4DPLRKernel(d_model=args.H, d_state=N, l_max=L)
            diag = S4DKernel(d_model=args.H, d_state=N, init="legs")

            def run(kernel, L=L):
                def fn():
                    k = kernel(L)
                    if args.backward:
                        k.sum().backward()

                return fn

            if not args.backward:
                with torch.no_grad():
                    t_dplr, t_diag = timed(run(dplr), args.repeats), timed(run(diag), args.repeats)
            else:
                t_dplr, t_diag = timed(run(dplr), args.repeats), timed(run(diag), args.repeats)
            print(f"{N:>5}{L:>7}{t_dplr:>10.4f}{t_diag:>10.4f}{t_dplr / t_diag:>11.1f}")


if __name__ == "__main__":
    main()
