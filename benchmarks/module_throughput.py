"""Forward + backward time of actor + twin critics for every architecture's presets.

One step is: actor network on ``(observation, task_id)`` and two independently initialised Q
networks on ``(observation, action, task_id)``, summed and back-propagated, at the SAC batch
size (1280). The two Q networks run as SACLoss runs its twin critics, one ``torch.vmap`` call
over their stacked parameters; ``--critics separate`` calls them one after the other instead
(each network then pays its per-call cost on its own). Ids are task-balanced (the
``grouped_task_ids`` layout, which the per-task layers detect and run as one batched matmul
over the tasks), as a task-balanced replay sample is. PTSL architectures are also timed on
random ids (the ``bucketed`` path).

Rounds interleave all configurations (every other round in reverse order) so that machine
noise hits them alike and none always runs after the same neighbour; the best round of
each is reported (the least disturbed by other load), with the median beside it. Ratios (of
best rounds) are to MT-SAC at the same parameter budget (``mtsac_matched``, ≈1.87 M, like
CARE, CARE+PTSL and PTSL-only) and to the paper's MT-SAC (``mtsac``, 1.64 M), on the same
benchmark.

    python benchmarks/module_throughput.py             # paper presets, MT10 and MT50
    python benchmarks/module_throughput.py --quick     # fewer rounds (about a minute)
    python benchmarks/module_throughput.py --threads 1 --clock cpu   # steadier on a busy machine
    python benchmarks/module_throughput.py --families care_ptsl   # the headline's two families only
    python benchmarks/module_throughput.py --split-batch 50   # + fixed and per-row cost of each
    python benchmarks/module_throughput.py --critics separate   # two critic calls, no vmap
    python benchmarks/module_throughput.py --device cuda --quick   # on a GPU

``--clock cpu`` times with the process's CPU time instead of the wall clock: on a machine shared
with other jobs it is far less disturbed by preemption (use it with ``--threads 1``; with more
threads it also counts the threads' spin-waiting). ``--memory-load`` runs a second process that
copies a 64 MiB tensor in a loop for as long as the timing lasts: how much each architecture's
step slows when another core takes memory bandwidth, as other jobs on a shared host do.
``--families`` times only the families named, with MT-SAC at the same budget and CARE+PTSL
(the headline's two) always among them: the fewer configurations a round holds, the closer in
time each one runs to its baseline, and the less a change of outside load between the two
moves their paired ratio. ``--split-batch N`` also times every grouped configuration at batch
``N`` in the same rounds and splits its step into a fixed cost per step and a cost per row (a
straight line through the two batch sizes): a ratio to MT-SAC made of fixed cost shrinks as
the batch grows, one made of per-row work does not.

The last line is the headline, ``care_ptsl/mtsac ratio: <value>``: CARE+PTSL over MT-SAC at the
same budget, grouped path, the larger of the MT10 and MT50 ratios. With ``--stat paired`` the
lines before it give, per benchmark, the quartiles of that ratio over the rounds: how far a
single round's ratio strays on the machine at hand.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping

import torch
from tensordict import TensorDict

from ptsl_torchrl.models import make_networks, make_qvalue_nets
from ptsl_torchrl.modules import grouped_task_ids
from ptsl_torchrl.modules.task_embeddings import metaworld_task_names
from ptsl_torchrl.params import ACTION_DIM, PRESETS

#: Preset families timed, ``<family>_<benchmark>`` in PRESETS. ``mtsac_matched`` is MT-SAC widened
#: to the ≈1.87 M parameters of CARE / CARE+PTSL / PTSL-only: the "MT-SAC at the same budget".
FAMILIES = ("mtsac", "mtsac_matched", "mtmhsac", "softmod", "care", "care_ptsl", "ptsl")
BASELINE = "mtsac_matched"
PTSL_ARCHS = ("care_ptsl", "ptsl")
#: How a step runs the twin critics: one vmapped call over their stacked parameters (SACLoss's
#: way, the default) or two calls one after the other.
CRITICS = ("vmap", "separate")


def twin_critics(
    q1: torch.nn.Module, q2: torch.nn.Module, critics: str
) -> tuple[Callable[..., torch.Tensor], list[torch.Tensor]]:
    """The summed outputs of two Q networks, and the leaf tensors their gradients reach.

    ``"vmap"``: as SACLoss runs its critics, one ``torch.vmap`` call over the two networks'
    stacked parameters, swapped into ``q1`` by tensordict's ``to_module``; the stacked tensors
    are the leaves, as the loss's ``qvalue_network_params`` are in training. ``"separate"``: one
    call per network, whose own parameters are the leaves.
    """
    if critics not in CRITICS:
        raise ValueError(f"critics must be one of {CRITICS}, got {critics!r}")
    if critics == "separate":
        leaves = [p for net in (q1, q2) for p in net.parameters() if p.requires_grad]

        def separate(*inputs: torch.Tensor) -> torch.Tensor:
            return q1(*inputs).sum() + q2(*inputs).sum()

        return separate, leaves

    stacked = TensorDict.from_modules(q1, q2, as_module=True)

    def one_q(weights: TensorDict, inputs: tuple[torch.Tensor, ...]) -> torch.Tensor:
        with weights.to_module(q1):
            return q1(*inputs)

    ensemble = torch.vmap(one_q, (0, None))  # the inputs are shared by both critics

    def vmapped(*inputs: torch.Tensor) -> torch.Tensor:
        return ensemble(stacked, inputs).sum()

    return vmapped, [p for p in stacked.values(True, True) if p.requires_grad]


def preset_networks(
    name: str, overrides: Mapping[str, object] | None = None
) -> tuple[torch.nn.Module, torch.nn.Module, torch.nn.Module]:
    """A preset's plain actor network and two independently initialised Q networks.

    ``overrides``: builder keyword arguments that replace the preset's (e.g. smaller widths).
    """
    preset = PRESETS[name]
    actor, q1 = make_networks(
        arch=preset.arch,
        num_tasks=preset.num_tasks,
        observation_dim=preset.observation_dim,
        action_dim=ACTION_DIM,
        task_names=metaworld_task_names(preset.benchmark),
        **{**preset.arch_kwargs, **(overrides or {})},
    )
    return actor, *make_qvalue_nets(q1)


def make_step(
    name: str,
    batch_size: int,
    dispatch: str,
    critics: str = "vmap",
    device: torch.device | str = "cpu",
    overrides: Mapping[str, object] | None = None,
) -> Callable[[], None]:
    """A closure running one forward + backward of the preset's actor and twin critics.

    ``dispatch``: ``"grouped"`` (task-grouped ids) or ``"bucketed"`` (random ids).
    ``critics``: how the twin critics run (``twin_critics``). ``overrides``: see
    ``preset_networks``.
    """
    preset = PRESETS[name]
    actor, q1, q2 = (net.to(device) for net in preset_networks(name, overrides))
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(batch_size, preset.observation_dim, generator=gen).to(device)
    action = (torch.rand(batch_size, ACTION_DIM, generator=gen) * 2 - 1).to(device)
    if dispatch == "grouped":
        task_id = grouped_task_ids(batch_size, preset.num_tasks, device=device)
    else:
        task_id = torch.randint(preset.num_tasks, (batch_size,), generator=gen).to(device)
    twin_q, params = twin_critics(q1, q2, critics)
    params = [p for p in actor.parameters() if p.requires_grad] + params

    def step() -> None:
        for p in params:
            p.grad = None
        out = actor(obs, task_id).sum() + twin_q(obs, action, task_id)
        out.backward()

    return step


#: The ``--memory-load`` process: one thread streaming 64 MiB copies, far beyond any cache.
MEMORY_LOAD = (
    "import torch; torch.set_num_threads(1); a = torch.ones(1 << 24); b = torch.empty_like(a)\n"
    "while True: b.copy_(a)"
)


@contextlib.contextmanager
def memory_load(enabled: bool) -> Iterator[None]:
    """While open (if ``enabled``), a second process takes memory bandwidth."""
    if not enabled:
        yield
        return
    load = subprocess.Popen([sys.executable, "-c", MEMORY_LOAD])
    try:
        time.sleep(1.0)  # started and streaming before the first timed round
        if load.poll() is not None:
            raise RuntimeError(f"the --memory-load process exited with code {load.returncode}")
        yield
    finally:
        load.kill()
        load.wait()


def _median_ratio(values: list[float], bases: list[float]) -> float:
    """Median of the per-round ratios, over the rounds whose base is positive (else NaN).

    A round disturbed at one batch size can give a fit with a cost at or below zero: it has no
    meaningful ratio, and is left out rather than divided by.
    """
    ratios = [a / b for a, b in zip(values, bases, strict=True) if b > 0]
    return statistics.median(ratios) if ratios else math.nan


def print_split(
    times: dict[tuple[str, str, str], list[float]],
    small_times: dict[tuple[str, str, str], list[float]],
    batch: int,
    small_batch: int,
) -> None:
    """Each grouped step as ``fixed + rows * per_row``, from its two batch sizes per round.

    A ratio to MT-SAC that comes from the fixed part (Python, dispatch, per-op and per-tensor
    bookkeeping, weight-sized copies) shrinks as the batch grows; one from the per-row part
    (the work) does not. Medians over the rounds; ratios are the medians of per-round ratios.
    """

    def fits(key: tuple[str, str, str]) -> tuple[list[float], list[float]]:
        per_row = [
            (a - b) / (batch - small_batch)
            for a, b in zip(times[key], small_times[key], strict=True)
        ]
        fixed = [b - small_batch * r for b, r in zip(small_times[key], per_row, strict=True)]
        return fixed, per_row

    print(
        f"split from batches {small_batch} and {batch} (medians over rounds): "
        "step = fixed + rows x per-row"
    )
    print(
        f"{'benchmark':9s} {'preset':14s} {'fixed ms':>9s} {'us/row':>8s} "
        f"{'fixed / budget':>15s} {'per-row / budget':>17s}"
    )
    for key in small_times:
        bench, arch, _ = key
        fixed, per_row = fits(key)
        base_fixed, base_row = fits((bench, BASELINE, "grouped"))
        fixed_ratio = _median_ratio(fixed, base_fixed)
        row_ratio = _median_ratio(per_row, base_row)
        print(
            f"{bench:9s} {arch:14s} {statistics.median(fixed):9.2f} "
            f"{statistics.median(per_row) * 1e3:8.2f} {fixed_ratio:15.2f} {row_ratio:17.2f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch-size", type=int, default=1280)
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--rounds", type=int, default=7, help="timed rounds (best reported)")
    parser.add_argument("--iters", type=int, default=5, help="steps per round and config")
    parser.add_argument("--quick", action="store_true", help="3 rounds of 3 steps")
    parser.add_argument("--benchmarks", nargs="+", default=["MT10", "MT50"])
    parser.add_argument(
        "--families",
        nargs="+",
        choices=FAMILIES,
        default=list(FAMILIES),
        help=f"preset families to time ({BASELINE} and care_ptsl are always timed)",
    )
    parser.add_argument(
        "--observation", choices=["v1", "v3"], default="v1", help="paper (12-d) or v3 (39-d)"
    )
    parser.add_argument(
        "--critics",
        choices=CRITICS,
        default="vmap",
        help="twin critics as one vmapped call over stacked parameters (as SACLoss runs them) "
        "or as two calls one after the other",
    )
    parser.add_argument(
        "--device",
        default="cuda" if torch.cuda.is_available() else "cpu",
        help="where the networks run (timed with a synchronisation at both ends of a round)",
    )
    parser.add_argument(
        "--clock", choices=["wall", "cpu"], default="wall", help="wall clock or process CPU time"
    )
    parser.add_argument(
        "--memory-load",
        action="store_true",
        help="time while a second process streams memory copies (bandwidth contention)",
    )
    parser.add_argument(
        "--split-batch",
        type=int,
        default=None,
        metavar="N",
        help="also time the grouped configs at batch N (in the same rounds) and split each "
        "step into a fixed cost per step and a cost per row",
    )
    parser.add_argument(
        "--stat",
        choices=["min", "paired"],
        default="min",
        help="ratios of the fastest rounds, or the median of the per-round ratios",
    )
    args = parser.parse_args()
    if args.split_batch is not None and not 0 < args.split_batch < args.batch_size:
        parser.error(
            f"--split-batch must be between 1 and --batch-size - 1 ({args.batch_size - 1}), "
            f"got {args.split_batch}"
        )
    device = torch.device(args.device)
    if args.clock == "cpu" and device.type != "cpu":
        parser.error("--clock cpu measures host CPU time; use it with --device cpu")
    if args.quick:
        args.rounds, args.iters = 3, 3
    torch.set_num_threads(args.threads)
    suffix = "" if args.observation == "v1" else "_v3"

    families = [f for f in FAMILIES if f in {*args.families, BASELINE, "care_ptsl"}]
    configs: dict[tuple[str, str, str], Callable[[], None]] = {}
    small: dict[tuple[str, str, str], Callable[[], None]] = {}  # --split-batch, grouped only
    for bench in args.benchmarks:
        for arch in families:
            name = f"{arch}_{bench.lower()}{suffix}"
            dispatches = ["grouped"]
            if arch in PTSL_ARCHS:
                dispatches.append("bucketed")
            for dispatch in dispatches:
                configs[(bench, arch, dispatch)] = make_step(
                    name, args.batch_size, dispatch, args.critics, device
                )
            if args.split_batch is not None:
                small[(bench, arch, "grouped")] = make_step(
                    name, args.split_batch, "grouped", args.critics, device
                )
    for step in (*configs.values(), *small.values()):  # warm-up (allocator, first calls)
        step()
        step()

    clock = time.perf_counter if args.clock == "wall" else time.process_time

    def sync() -> None:
        # Kernels run asynchronously on a GPU: a round ends when its last one has.
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    times: dict[tuple[str, str, str], list[float]] = {key: [] for key in configs}
    small_times: dict[tuple[str, str, str], list[float]] = {key: [] for key in small}
    # One list of every timed step: (its times, the step), so that both batch sizes interleave.
    timed = [(times[key], step) for key, step in configs.items()]
    timed += [(small_times[key], step) for key, step in small.items()]
    with memory_load(args.memory_load):
        for round_ in range(args.rounds):
            # Every other round runs backwards: no configuration always follows the same one.
            for record, step in timed if round_ % 2 == 0 else timed[::-1]:
                sync()
                start = clock()
                for _ in range(args.iters):
                    step()
                sync()
                record.append((clock() - start) / args.iters * 1e3)
    ms = {key: min(values) for key, values in times.items()}

    def over(key: tuple[str, str, str], base: tuple[str, str, str]) -> float:
        # Fastest rounds, or (--stat paired) the median of the per-round ratios.
        if base not in times:
            return float("nan")
        if args.stat == "paired":
            return statistics.median(a / b for a, b in zip(times[key], times[base], strict=True))
        return ms[key] / ms[base]

    def spread(key: tuple[str, str, str], base: tuple[str, str, str]) -> str:
        # How far the per-round ratios scatter: their quartiles, the range that half the
        # rounds fall in (a median near a target says little if this range spans it).
        ratios = [a / b for a, b in zip(times[key], times[base], strict=True)]
        if len(ratios) < 2:
            return f"{ratios[0]:.2f} (one round)"
        q1, q2, q3 = statistics.quantiles(ratios, n=4, method="inclusive")
        return f"p25 {q1:.2f}, median {q2:.2f}, p75 {q3:.2f} over {len(ratios)} rounds"

    median = {key: statistics.median(values) for key, values in times.items()}

    print(
        f"batch {args.batch_size}, {args.threads} threads, {args.rounds} rounds x {args.iters} "
        f"steps, {args.clock} clock, {args.observation} presets, ratios: {args.stat}"
        f"{', under memory load' if args.memory_load else ''}, {device}; forward + backward of "
        f"actor + twin critics ({args.critics})"
    )
    print(
        f"{'benchmark':9s} {'preset':14s} {'task path':9s} {'ms/step':>8s} {'median':>8s} "
        f"{'/ budget':>8s} {'/ mtsac':>8s}"
    )
    for (bench, arch, dispatch), value in ms.items():
        budget = over((bench, arch, dispatch), (bench, BASELINE, "grouped"))
        paper = over((bench, arch, dispatch), (bench, "mtsac", "grouped"))
        mid = median[(bench, arch, dispatch)]
        paper_text = "n/a" if math.isnan(paper) else f"{paper:.2f}"  # mtsac not timed
        print(
            f"{bench:9s} {arch:14s} {dispatch:9s} {value:8.1f} {mid:8.1f} {budget:8.2f} "
            f"{paper_text:>8s}"
        )
    if small:
        print_split(times, small_times, args.batch_size, args.split_batch)
    if "MT10" in args.benchmarks and "MT50" in args.benchmarks:
        for arch in (a for a in PTSL_ARCHS if a in families):
            ratio = over(("MT50", arch, "grouped"), ("MT10", arch, "grouped"))
            print(f"{arch} MT50/MT10 ratio: {ratio:.2f}")
    headline = max(
        over((bench, "care_ptsl", "grouped"), (bench, BASELINE, "grouped"))
        for bench in args.benchmarks
    )
    if args.stat == "paired":
        for bench in args.benchmarks:
            rounds = spread((bench, "care_ptsl", "grouped"), (bench, BASELINE, "grouped"))
            print(f"care_ptsl/mtsac per-round ratios ({bench}): {rounds}")
    print(f"care_ptsl/mtsac ratio: {headline:.2f}")


if __name__ == "__main__":
    main()
