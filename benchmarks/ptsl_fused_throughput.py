"""Forward + backward of the PTSL backbone alone: the fused function against the autograd ops.

Shapes of the CARE+PTSL MT10 presets at batch 1280 on task-grouped ids: the actor backbone
(``100 -> 326 -> 8``, a plain call) and the twin critic backbones (``154 -> 324 -> 1``, stacked
parameters run under ``torch.vmap`` as TorchRL's SACLoss runs them). Both variants of each are
timed in alternation, round after round; the table gives the fastest round and the median of
the per-round ratios ``fused / autograd``. The last line is the headline, the larger of the two
ratios: ``fused/autograd ratio: <value>``.

    python benchmarks/ptsl_fused_throughput.py --threads 1 --clock cpu
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable

import torch
from torch.func import functional_call, stack_module_state

from ptsl_torchrl.modules import PTSLBackbone, grouped_task_ids, task_grouped

NUM_TASKS = 10
#: name -> (in_dim, hidden_dim, out_dim, ensemble size or 0 for a plain call)
SHAPES = {"actor": (100, 326, 8, 0), "twin critics (vmap)": (154, 324, 1, 2)}


def _backbone(in_dim: int, hidden: int, out_dim: int, seed: int) -> PTSLBackbone:
    torch.manual_seed(seed)
    net = PTSLBackbone(
        in_dim=in_dim, out_dim=out_dim, num_tasks=NUM_TASKS, hidden_dim=hidden, ptsl_dim=50
    )
    with torch.no_grad():  # trained-like weights: the zero-initialised projections woken up
        for p in net.parameters():
            p.normal_(0.0, 0.05)
    return net


def make_step(shape: str, batch: int, fused: bool) -> Callable[[], None]:
    """One forward + backward of the backbone(s), with or without the fused function."""
    in_dim, hidden, out_dim, ensemble = SHAPES[shape]
    task_id = grouped_task_ids(batch, NUM_TASKS)
    x = torch.randn(batch, in_dim, requires_grad=True)
    if ensemble == 0:
        net = _backbone(in_dim, hidden, out_dim, 0)
        net.fused = fused

        def step() -> None:
            x.grad = None
            net.zero_grad(set_to_none=True)
            with task_grouped():
                net(x, task_id).sum().backward()

        return step
    nets = [_backbone(in_dim, hidden, out_dim, s) for s in range(ensemble)]
    params, buffers = stack_module_state(nets)
    base = copy.deepcopy(nets[0]).to("meta")
    base.fused = fused

    def call(p, b, x):
        return functional_call(base, (p, b), (x, task_id))

    def step() -> None:
        x.grad = None
        for p in params.values():
            p.grad = None
        with task_grouped():
            torch.vmap(call, in_dims=(0, 0, None))(params, buffers, x).sum().backward()

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch-size", type=int, default=1280)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--iters", type=int, default=5, help="steps per round and variant")
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    args = parser.parse_args()
    if args.batch_size < NUM_TASKS:
        parser.error(f"--batch-size must be at least {NUM_TASKS} (a row per task)")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    print(
        f"batch {args.batch_size}, {torch.get_num_threads()} threads, {args.rounds} rounds x "
        f"{args.iters} steps, {args.clock} clock, torch {torch.__version__}"
    )
    print(f"{'backbone':22s} {'fused ms':>9s} {'autograd ms':>12s} {'fused/autograd':>15s}")
    ratios = {}
    for shape in SHAPES:
        steps = {fused: make_step(shape, args.batch_size, fused) for fused in (True, False)}
        for step in steps.values():
            step()
            step()
        times: dict[bool, list[float]] = {True: [], False: []}
        for round_ in range(args.rounds):
            # Alternate which variant goes first.
            order = list(steps.items())
            for fused, step in order if round_ % 2 == 0 else order[::-1]:
                start = clock()
                for _ in range(args.iters):
                    step()
                times[fused].append((clock() - start) / args.iters * 1e3)
        paired = statistics.median(a / b for a, b in zip(times[True], times[False], strict=True))
        print(f"{shape:22s} {min(times[True]):9.2f} {min(times[False]):12.2f} {paired:15.3f}")
        ratios[shape] = paired
    print(f"fused/autograd ratio: {max(ratios.values()):.3f}")


if __name__ == "__main__":
    main()
