"""Matmul speed at each preset's hidden width against the next multiple of 16.

The same-budget ratios of the module and update benchmarks compare networks whose hidden
widths the parameter budget fixes (MT-SAC 427, CARE+PTSL 326, PTSL-only 367, ...). CPU BLAS
kernels write the output in vector-width column blocks (16 floats with AVX-512), so a width
just past a multiple of 16 can cost more time than the next multiple, whose matmul has more
arithmetic. This script times the hidden layer's matmul, ``(B, H) @ (H, H)``, at each preset's
width ``H`` and at ``H`` rounded up to a multiple of 16, in alternation, and prints both with
their GFLOP/s: how much of a ratio between two presets is the luck of their widths.

    python benchmarks/gemm_alignment.py --threads 1 --clock cpu
"""

from __future__ import annotations

import argparse
import time

import torch

from ptsl_torchrl.params import PRESETS

#: Families whose hidden widths enter the same-budget headline ratios.
FAMILIES = ("mtsac_matched", "care", "care_ptsl", "ptsl")


def widths() -> dict[int, list[str]]:
    """Hidden width -> the presets of :data:`FAMILIES` that use it."""
    found: dict[int, list[str]] = {}
    for name, preset in PRESETS.items():
        family = name.rsplit("_mt", 1)[0]
        if family in FAMILIES:
            found.setdefault(preset.arch_kwargs["hidden_dim"], []).append(name)
    return dict(sorted(found.items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch-size", type=int, default=1280)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--iters", type=int, default=20, help="matmuls per round and width")
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    parser.add_argument("--multiple", type=int, default=16, help="width rounded up to this")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    batch = args.batch_size
    print(
        f"(B, H) @ (H, H), B = {batch}, {torch.get_num_threads()} threads, {args.rounds} rounds "
        f"x {args.iters} matmuls, {args.clock} clock, torch {torch.__version__}"
    )
    print(f"{'H':>4s} {'ms':>7s} {'GF/s':>6s}  {'H up':>5s} {'ms':>7s} {'GF/s':>6s}  presets")
    gen = torch.Generator().manual_seed(0)
    for width, names in widths().items():
        up = -(-width // args.multiple) * args.multiple
        operands = {
            h: (torch.randn(batch, h, generator=gen), torch.randn(h, h, generator=gen))
            for h in (width, up)
        }
        times: dict[int, list[float]] = {h: [] for h in operands}
        for _ in range(args.rounds):
            for h, (a, b) in operands.items():
                a @ b  # warm the operands into cache alike for both widths
                start = clock()
                for _ in range(args.iters):
                    a @ b
                times[h].append((clock() - start) / args.iters)
        best = {h: min(values) for h, values in times.items()}
        rate = {h: 2 * batch * h * h / best[h] / 1e9 for h in best}
        print(
            f"{width:4d} {best[width] * 1e3:7.3f} {rate[width]:6.1f}  {up:5d} "
            f"{best[up] * 1e3:7.3f} {rate[up]:6.1f}  {', '.join(names)}"
        )


if __name__ == "__main__":
    main()
