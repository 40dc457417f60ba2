"""Time one full multi-task SAC update per architecture preset.

One update is what the training recipe runs per vector-env step (``ptsl_torchrl.update``): the
critic step, the actor step against the updated critic, the per-task temperature step and the
soft target update, each with Adam (lr 3e-4), on a task-balanced, task-major batch (1280 by
default), which the task-specific layers detect and run on their grouped path where the task
count divides the batch (MT50 trains at 1250; at 1280 its batches take the general path).

For every architecture's MT10 and MT50 preset (Meta-World v3 shapes by default) it prints the
median and the fastest ms/update over the timing rounds, eager and, with ``--compile``,
``torch.compile``-d, and two ratios on the same benchmark: to MT-SAC at the same parameter
budget (``mtsac_matched``, widened to the ≈1.87 M parameters of CARE, CARE+PTSL and PTSL-only)
and to the paper's MT-SAC (``mtsac``, 1.70 M with the v3 state). The presets are timed interleaved,
in several rounds (every other one in reverse order), so that a shared, noisy machine slows them
all alike and no preset always runs after the same neighbour; the ratios use the
fastest round by default, or the median of the per-round ratios (``--stat paired``, the
steadier of the two when the load comes in bursts). The last line is the headline::

    care_ptsl/mtsac ratio: <MT10 eager ms of CARE+PTSL / ms of MT-SAC at the same budget>

With ``--stat paired`` the line before it gives the quartiles of that ratio over the rounds.

Examples::

    python benchmarks/update_throughput.py --quick --threads 2
    python benchmarks/update_throughput.py --threads 1 --clock cpu   # steadier on a busy machine
    python benchmarks/update_throughput.py --device cuda --compile
    python benchmarks/update_throughput.py --presets mtsac_mt10_v3 care_ptsl_mt10_v3
"""

from __future__ import annotations

import argparse
import copy
import itertools
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase

from ptsl_torchrl import keys
from ptsl_torchrl.models import make_qvalue_nets
from ptsl_torchrl.modules import grouped_task_ids
from ptsl_torchrl.objectives import MultiTaskSACLoss
from ptsl_torchrl.params import ACTION_DIM, PRESETS, build_preset, count_parameters
from ptsl_torchrl.targets import make_target_updater
from ptsl_torchrl.update import ORDERS, make_sac_optimizers, make_sac_update

#: Preset families, ``<family>_<benchmark><state suffix>`` in PRESETS. ``mtsac_matched`` is
#: MT-SAC widened to the ≈1.87 M parameters of CARE / CARE+PTSL / PTSL-only: "MT-SAC at the same
#: budget", the baseline of the ratios.
FAMILIES = ("mtsac", "mtsac_matched", "mtmhsac", "softmod", "care", "care_ptsl", "ptsl")
BASELINE = "mtsac_matched"
PAPER_BASELINE = "mtsac"
STATES = {"v3": "_v3", "v1": ""}


@dataclass
class _Case:
    preset: str
    mode: str
    num_params: int
    update: Callable[[TensorDictBase], TensorDictBase | dict[str, torch.Tensor]]
    batch: TensorDictBase
    times_ms: list[float] = field(default_factory=list)

    @property
    def family(self) -> str:
        """The preset's family: its name without the benchmark and state suffixes."""
        return self.preset.split(f"_{self.benchmark.lower()}")[0]

    @property
    def benchmark(self) -> str:
        return PRESETS[self.preset].benchmark

    @property
    def median_ms(self) -> float:
        return statistics.median(self.times_ms)

    @property
    def min_ms(self) -> float:
        return min(self.times_ms)


def default_presets(state: str) -> list[str]:
    """Every architecture's main MT10 and MT50 preset, for the ``v3`` or ``v1`` state."""
    return [f"{fam}_{bench}{STATES[state]}" for fam in FAMILIES for bench in ("mt10", "mt50")]


def make_batch(
    preset: str, batch_size: int, device: torch.device, *, grouped: bool = True
) -> TensorDict:
    """A random replay batch with the keys the loss reads: task-balanced and task-major, or
    (``grouped=False``) the same ids shuffled."""
    spec = PRESETS[preset]
    task_id = grouped_task_ids(batch_size, spec.num_tasks, device=device)
    if not grouped:
        task_id = task_id[torch.randperm(batch_size, device=device)]
    shape = (batch_size,)

    def zeros() -> torch.Tensor:
        return torch.zeros(*shape, 1, dtype=torch.bool, device=device)

    return TensorDict(
        {
            keys.OBSERVATION: torch.randn(*shape, spec.observation_dim, device=device),
            keys.TASK_ID: task_id,
            keys.ACTION: torch.rand(*shape, ACTION_DIM, device=device) * 2 - 1,
            keys.NEXT: {
                keys.OBSERVATION: torch.randn(*shape, spec.observation_dim, device=device),
                keys.TASK_ID: task_id,
                keys.REWARD: torch.randn(*shape, 1, device=device),
                keys.DONE: zeros(),
                keys.TERMINATED: zeros(),
                keys.TRUNCATED: zeros(),
            },
        },
        batch_size=shape,
        device=device,
    )


def build_case(
    preset: str,
    *,
    batch_size: int,
    device: torch.device,
    mode: str,
    order: str,
    grouped: bool,
) -> _Case:
    """The preset's networks, loss, optimizers, target updater and update function.

    ``mode``: ``"eager"`` or ``"compiled"``.
    """
    spec = PRESETS[preset]
    actor, qvalue = build_preset(preset)
    num_params = count_parameters(actor, qvalue, spec.num_tasks)["paper"]
    loss = MultiTaskSACLoss(
        actor.to(device),
        [q.to(device) for q in make_qvalue_nets(qvalue)],
        num_tasks=spec.num_tasks,
        loss_function="l2",
    )
    loss.make_value_estimator(gamma=0.99)
    compiled = mode == "compiled"
    update = make_sac_update(
        loss,
        make_sac_optimizers(loss, compile=compiled),
        make_target_updater(loss, tau=0.005, tau_encoder=0.05),
        order=order,
        compile=compiled,
        warmup=1,
    )
    batch = make_batch(preset, batch_size, device, grouped=grouped)
    return _Case(preset, mode, num_params, update, batch)


# ---- the same update written in plain PyTorch, for the framework's cost -----------------------


class _PlainMLP(torch.nn.Module):
    def __init__(self, sizes: Sequence[int]) -> None:
        super().__init__()
        layers: list[torch.nn.Module] = []
        for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
            layers.append(torch.nn.Linear(n_in, n_out))
            if i < len(sizes) - 2:
                layers.append(torch.nn.ReLU())
        self.net = torch.nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def make_plain_mtsac_update(
    *,
    observation_dim: int,
    num_tasks: int,
    hidden_dim: int,
    num_layers: int,
    device: torch.device,
    gamma: float = 0.99,
    tau: float = 0.005,
    lr: float = 3e-4,
) -> Callable[[TensorDictBase], dict[str, torch.Tensor]]:
    """MT-SAC's update (twin Q, per-task α, Adam, Polyak) with no TorchRL or TensorDict module.

    The same networks, losses and order as ``make_sac_update(order="sequential")`` with the
    library's defaults (MSE critic loss, the ``α·(-log π - H̄)`` temperature loss): critic step,
    actor step against the updated critic, α step, then the target critics move.
    """
    act = ACTION_DIM
    hidden = [hidden_dim] * num_layers
    actor = _PlainMLP([observation_dim, *hidden, 2 * act]).to(device)
    critics = torch.nn.ModuleList(
        _PlainMLP([observation_dim + act, *hidden, 1]) for _ in range(2)
    ).to(device)
    targets = copy.deepcopy(critics).requires_grad_(False)
    log_alpha = torch.zeros(num_tasks, device=device, requires_grad=True)  # α = 1 at init
    target_entropy = -float(act)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=lr)
    critic_opt = torch.optim.Adam(critics.parameters(), lr=lr)
    alpha_opt = torch.optim.Adam([log_alpha], lr=lr)

    def policy(obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = actor(obs).chunk(2, dim=-1)
        std = torch.nn.functional.softplus(log_std) + 1e-4
        dist = torch.distributions.Normal(mean, std)
        raw = dist.rsample()
        action = torch.tanh(raw)
        # log|d tanh(u)/du| = 2 (log 2 - u - softplus(-2u)), the stable form
        jacobian = 2 * (math.log(2) - raw - torch.nn.functional.softplus(-2 * raw))
        return action, dist.log_prob(raw).sum(-1) - jacobian.sum(-1)

    def q_values(
        nets: torch.nn.ModuleList, obs: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        """``(2, B)``: both critics' values."""
        x = torch.cat([obs, action], dim=-1)
        return torch.stack([net(x).squeeze(-1) for net in nets])

    def update(batch: TensorDictBase) -> dict[str, torch.Tensor]:
        obs = batch[keys.OBSERVATION]
        action = batch[keys.ACTION]
        task = batch[keys.TASK_ID].reshape(-1)
        reward = batch[keys.NEXT, keys.REWARD].reshape(-1)
        done = batch[keys.NEXT, keys.TERMINATED].reshape(-1).float()
        next_obs = batch[keys.NEXT, keys.OBSERVATION]
        alpha = log_alpha.detach().exp()[task]
        # critic
        with torch.no_grad():
            next_action, next_log_prob = policy(next_obs)
            next_q = q_values(targets, next_obs, next_action).min(0).values
            target = reward + gamma * (1 - done) * (next_q - alpha * next_log_prob)
        critic_loss = (q_values(critics, obs, action) - target).pow(2).mean(-1).sum()
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        # actor, against the updated critic (whose parameters take no gradient here)
        new_action, log_prob = policy(obs)
        critics.requires_grad_(False)
        q = q_values(critics, obs, new_action).min(0).values
        critics.requires_grad_(True)
        actor_loss = (alpha * log_prob - q).mean()
        actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_opt.step()
        # per-task temperatures
        alpha_loss = (log_alpha.exp()[task] * (-log_prob.detach() - target_entropy)).mean()
        alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        alpha_opt.step()
        # Polyak update of the target critics
        with torch.no_grad():
            for p_target, p in zip(targets.parameters(), critics.parameters(), strict=True):
                p_target.lerp_(p, tau)
        return {"loss_qvalue": critic_loss, "loss_actor": actor_loss, "loss_alpha": alpha_loss}

    return update


def build_plain_case(preset: str, *, batch_size: int, device: torch.device) -> _Case:
    """An MT-SAC preset's update in plain PyTorch (mode ``"plain"``), on the same batch."""
    spec = PRESETS[preset]
    if spec.arch != "mtsac":
        raise ValueError(f"the plain PyTorch update exists for MT-SAC presets only, not {preset}")
    update = make_plain_mtsac_update(
        observation_dim=spec.observation_dim,
        num_tasks=spec.num_tasks,
        hidden_dim=spec.arch_kwargs["hidden_dim"],
        num_layers=spec.arch_kwargs["num_layers"],
        device=device,
    )
    actor, qvalue = build_preset(preset)
    num_params = count_parameters(actor, qvalue, spec.num_tasks)["paper"]
    return _Case(preset, "plain", num_params, update, make_batch(preset, batch_size, device))


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_block(
    case: _Case, iters: int, device: torch.device, clock: Callable[[], float] = time.perf_counter
) -> float:
    """Mean ms of ``iters`` consecutive updates (synchronised at both ends only)."""
    _sync(device)
    start = clock()
    for _ in range(iters):
        metrics = case.update(case.batch)
    _sync(device)
    elapsed = clock() - start
    if not torch.isfinite(metrics["loss_qvalue"]):
        raise RuntimeError(f"{case.preset}: non-finite critic loss during the benchmark")
    return 1000.0 * elapsed / iters


#: The profiler's names of the matrix products (``--profile``).
MATMULS = (
    "aten::mm",
    "aten::bmm",
    "aten::addmm",
    "aten::baddbmm",
    "aten::addmm_",
    "aten::baddbmm_",
)


def profile_update(case: _Case, updates: int = 2) -> tuple[float, float, int]:
    """Summed self time (ms) of all ops and of the matmuls, and the op count, per update."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU]
    if case.batch.device.type == "cuda":
        activities.append(ProfilerActivity.CUDA)
    with profile(activities=activities) as prof:
        for _ in range(updates):
            case.update(case.batch)
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in events) / 1000 / updates
    matmul = sum(e.self_cpu_time_total for e in events if e.key in MATMULS) / 1000 / updates
    return total, matmul, sum(e.count for e in events) // updates


def _ms(case: _Case, stat: str) -> float:
    return case.min_ms if stat == "min" else case.median_ms


def _over(case: _Case, base: _Case, stat: str) -> float:
    """``case`` / ``base``: of their fastest or median rounds, or the median per-round ratio."""
    if stat == "paired":
        return statistics.median(a / b for a, b in zip(case.times_ms, base.times_ms, strict=True))
    return _ms(case, stat) / _ms(base, stat)


def ratio(
    cases: Sequence[_Case], case: _Case | None, stat: str, baseline: str = BASELINE
) -> float | None:
    """ms of ``case`` / ms of the ``baseline`` family on the same benchmark and mode.

    ``None`` if either is missing.
    """
    if case is None:
        return None
    base = _find(cases, baseline, case.benchmark, case.mode)
    return None if base is None else _over(case, base, stat)


def _find(cases: Sequence[_Case], family: str, benchmark: str, mode: str) -> _Case | None:
    return next(
        (c for c in cases if (c.family, c.benchmark, c.mode) == (family, benchmark, mode)), None
    )


def spread(case: _Case, base: _Case) -> str:
    """Quartiles of ``case``'s per-round ratios to ``base``: the range half the rounds fall in."""
    ratios = [a / b for a, b in zip(case.times_ms, base.times_ms, strict=True)]
    if len(ratios) < 2:
        return f"{ratios[0]:.3f} (one round)"
    q1, q2, q3 = statistics.quantiles(ratios, n=4, method="inclusive")
    return f"p25 {q1:.3f}, median {q2:.3f}, p75 {q3:.3f} over {len(ratios)} rounds"


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def main(argv: Sequence[str] | None = None) -> int:
    """Build every case, time them interleaved, print the table and the headline."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--presets",
        nargs="+",
        default=None,
        choices=sorted(PRESETS),
        metavar="PRESET",
        help="presets to time (default: every family, MT10+MT50)",
    )
    parser.add_argument(
        "--state",
        choices=sorted(STATES),
        default="v3",
        help="v3: 39-d Meta-World v3 shapes (what trains here); v1: the paper's",
    )
    parser.add_argument("--batch-size", type=int, default=1280)
    parser.add_argument("--rounds", type=int, default=5, help="interleaved timing rounds")
    parser.add_argument("--iters", type=int, default=5, help="updates per preset per round")
    parser.add_argument("--warmup", type=int, default=3, help="untimed updates per preset")
    parser.add_argument("--quick", action="store_true", help="3 rounds x 3 updates, 2 warmup")
    parser.add_argument(
        "--stat",
        choices=("min", "median", "paired"),
        default="min",
        help="statistic over rounds used for the ratios; min: the least "
        "disturbed round, the better estimate on a shared machine; paired: the median of "
        "the ratios within each round",
    )
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="wall clock, or this process's CPU time (CPU device only; steadier "
        "on a busy machine, best with --threads 1)",
    )
    parser.add_argument("--order", choices=ORDERS, default="sequential")
    parser.add_argument(
        "--no-grouped",
        action="store_true",
        help="shuffle the batches' task ids (the per-task layers' general path)",
    )
    parser.add_argument(
        "--no-plain",
        action="store_true",
        help="leave out MT-SAC's update written in plain PyTorch (the framework's cost)",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument(
        "--profile",
        action="store_true",
        help="also print, per preset, the profiler's summed self time of the ops of one update "
        "(matmuls and the rest) and their count: the work done, without the Python and "
        "dispatch time between ops",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.rounds, args.iters, args.warmup = 3, 3, 2
    for name in ("batch_size", "rounds", "iters"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.clock == "cpu" and device.type != "cpu":
        parser.error("--clock cpu measures host CPU time; use it with --device cpu")
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    torch.manual_seed(0)

    presets = args.presets or default_presets(args.state)
    modes = ["eager"] + ["compiled"] * args.compile
    print(
        f"device={device} threads={torch.get_num_threads()} batch={args.batch_size} "
        f"order={args.order} grouped={not args.no_grouped} clock={args.clock} "
        f"torch={torch.__version__}"
    )
    cases = []
    for mode in modes:
        for preset in presets:
            case = build_case(
                preset,
                batch_size=args.batch_size,
                device=device,
                mode=mode,
                order=args.order,
                grouped=not args.no_grouped,
            )
            start = time.perf_counter()
            for _ in range(args.warmup):
                case.update(case.batch)
            _sync(device)
            print(
                f"  built {preset} ({case.mode}), warm-up {time.perf_counter() - start:.1f} s",
                flush=True,
            )
            cases.append(case)
    if not args.no_plain:
        for preset in presets:
            if PRESETS[preset].arch == "mtsac":
                case = build_plain_case(preset, batch_size=args.batch_size, device=device)
                for _ in range(args.warmup):
                    case.update(case.batch)
                print(f"  built {preset} (plain PyTorch)", flush=True)
                cases.append(case)

    for round_ in range(args.rounds):
        # Every other round runs backwards, so that no case always follows the same neighbour
        # (which leaves the caches and the allocator in its own state) or sits at one end.
        for case in cases if round_ % 2 == 0 else cases[::-1]:
            case.times_ms.append(time_block(case, args.iters, device, clock))
    profiles = {id(case): profile_update(case) for case in cases} if args.profile else {}

    header = (
        f"{'preset':26s} {'bench':5s} {'params':>10s} {'mode':8s} "
        f"{'median ms':>10s} {'min ms':>8s} {'/budget':>8s} {'/mtsac':>7s}"
    )
    print()
    print(header)
    print("-" * len(header))
    for case in cases:
        print(
            f"{case.preset:26s} {case.benchmark:5s} {case.num_params:>10,} "
            f"{case.mode:8s} {case.median_ms:>10.1f} {case.min_ms:>8.1f} "
            f"{_fmt(ratio(cases, case, args.stat)):>8s} "
            f"{_fmt(ratio(cases, case, args.stat, PAPER_BASELINE)):>7s}"
        )
    print(
        f"(ratios: {args.stat} over rounds; /budget: to {BASELINE}, MT-SAC at the same "
        f"parameter budget; /mtsac: to the paper's {PAPER_BASELINE})"
    )
    if profiles:
        print(f"\n{'preset':26s} {'mode':8s} {'op self ms':>11s} {'matmul ms':>10s} {'ops':>6s}")
        for case in cases:
            total, matmul, count = profiles[id(case)]
            print(f"{case.preset:26s} {case.mode:8s} {total:11.1f} {matmul:10.1f} {count:6d}")
        print("(one update, profiler self time summed over its ops: no Python or dispatch gaps)")
    for mode in ("compiled", "eager") if args.compile else ("eager",):
        for arch in ("ptsl", "care_ptsl"):
            mt10, mt50 = (_find(cases, arch, b, mode) for b in ("MT10", "MT50"))
            value = _over(mt50, mt10, args.stat) if mt10 and mt50 else None
            print(f"{arch} mt50/mt10 ratio ({mode}): {_fmt(value)}  (target <= 1.2)")
    if args.compile:
        value = ratio(cases, _find(cases, "care_ptsl", "MT10", "compiled"), args.stat)
        print(f"care_ptsl/mtsac ratio (compiled): {_fmt(value)}  (target <= 1.15)")
    for bench in ("MT10", "MT50"):
        ours, plain = _find(cases, "mtsac", bench, "eager"), _find(cases, "mtsac", bench, "plain")
        value = _over(ours, plain, args.stat) if ours and plain else None
        print(f"mtsac torchrl/plain ratio ({bench}): {_fmt(value)}  (target <= 1.10)")
    headline = _find(cases, "care_ptsl", "MT10", "eager")
    base = _find(cases, BASELINE, "MT10", "eager")
    if args.stat == "paired" and headline is not None and base is not None:
        print(f"care_ptsl/mtsac per-round ratios: {spread(headline, base)}")
    value = ratio(cases, headline, args.stat)
    print(f"care_ptsl/mtsac ratio: {_fmt(value)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
