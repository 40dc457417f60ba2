"""Where a module step's CPU time goes: ``perf`` samples by thread, library and BLAS kernel.

The module benchmark (``module_throughput.py``) times forward + backward of a preset's actor and
twin critics; this script runs that same step in a loop and samples it with Linux ``perf``,
attached once the step is warm (imports, network construction and the first calls are left
out). For each preset it prints the wall time per step and the sampled CPU time per step
(perf's ``cpu-clock`` periods, all threads), split:

* by thread (the main thread, and the intra-op worker threads of torch's thread pool) and by
  shared library: ``libtorch_cpu`` is the kernels and the dispatcher, ``libgomp`` the worker
  threads waiting at OpenMP barriers (spinning while the main thread runs something serial),
  ``libpython`` the interpreter, ``[kernel]`` page faults and other system time;
* by BLAS kernel family: MKL's packed kernels (``sgemm_kernel_0*``) against its ``nocopy``
  kernels, which it picks for products with a small dimension (the rank-``D`` projections and
  the per-task blocks) and which read their operands unpacked.

Rows under 0.1 ms per step are left out. It needs ``perf`` installed and allowed to attach
to the process (``perf_event_paranoid`` <= 2).

    python benchmarks/perf_step.py                              # same-budget MT-SAC, CARE+PTSL
    python benchmarks/perf_step.py --presets ptsl_mt10 --threads 1 --seconds 5
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import torch
from module_throughput import make_step  # a sibling script: run as benchmarks/perf_step.py

from ptsl_torchrl.params import PRESETS

#: Shared libraries reported by name; the rest are summed as "other".
LIBRARIES = {
    "libtorch_cpu": "torch kernels + dispatcher",
    "libgomp": "OpenMP barrier waits",
    "libpython": "Python interpreter",
    "libtorch_python": "torch Python bindings",
    "libc.so": "libc (malloc, memcpy)",
    "[kernel.kallsyms]": "kernel (page faults, ...)",
    "ptsl_torchrl_native": "compiled fused bodies (C++)",
}


def _library(dso: str) -> str:
    for key in LIBRARIES:
        if dso.startswith(key):
            return key
    return "other"


def _report(data: Path, sort: str, steps: int) -> list[tuple[float, list[str]]]:
    """``perf report`` rows as (sampled CPU ms per step, the sort key's columns)."""
    out = subprocess.run(
        [
            *("perf", "report", "-i", str(data), "--no-children", "--stdio", "-g", "none"),
            *("-F", f"period,{sort}"),
        ],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    rows = []
    for line in out.splitlines():
        match = re.match(r"\s*(\d+)\s+(.*)", line)
        if match:
            # cpu-clock periods are nanoseconds of CPU time
            rows.append((float(match.group(1)) / 1e6 / steps, match.group(2).split()))
    return rows


def profile(preset: str, seconds: float, batch_size: int, workdir: Path) -> None:
    step = make_step(preset, batch_size, "grouped")
    for _ in range(5):
        step()
    data = workdir / f"{preset}.data"
    perf = subprocess.Popen(
        [
            "perf",
            "record",
            "-q",
            "-p",
            str(os.getpid()),
            "-o",
            str(data),
            "--",
            "sleep",
            str(seconds),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    # The loop runs while perf samples: perf's window and the timed steps are the same seconds.
    start, steps = time.perf_counter(), 0
    while perf.poll() is None:
        step()
        steps += 1
    elapsed = time.perf_counter() - start
    if perf.returncode != 0 or not data.exists():
        raise SystemExit(f"perf record failed (exit {perf.returncode}); is perf allowed here?")
    by_library = _report(data, "pid,dso", steps)
    cpu_ms = sum(ms for ms, _ in by_library)  # over all threads
    print(
        f"\n{preset}: {elapsed / steps * 1e3:.1f} ms/step over {steps} steps, "
        f"{torch.get_num_threads()} threads, {cpu_ms:.1f} ms of sampled CPU time per step"
    )
    shares: dict[tuple[str, str], float] = {}
    for ms, cols in by_library:
        tid = int(cols[0].split(":")[0])
        role = "main" if tid == os.getpid() else "worker"
        key = (role, _library(cols[-1]))
        shares[key] = shares.get(key, 0.0) + ms
    print(f"  {'thread':7s} {'library':18s} {'ms/step':>8s} {'share':>6s}  what")
    for (role, lib), ms in sorted(shares.items(), key=lambda kv: (kv[0][0], -kv[1])):
        if ms >= 0.1:  # ms per step
            share = 100 * ms / cpu_ms
            print(f"  {role:7s} {lib:18s} {ms:8.2f} {share:5.1f}%  {LIBRARIES.get(lib, '')}")
    packed = nocopy = 0.0
    for ms, cols in _report(data, "sym", steps):
        name = cols[-1]
        if "sgemm_kernel_nocopy" in name:
            nocopy += ms
        elif "sgemm" in name:
            packed += ms  # packed kernels and their packing copies
    print(f"  BLAS (all threads): packed sgemm {packed:.2f} ms/step, nocopy sgemm {nocopy:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--presets",
        nargs="+",
        default=["mtsac_matched_mt10", "care_ptsl_mt10"],
        help="preset names (ptsl_torchrl.params.PRESETS)",
    )
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--seconds", type=float, default=10.0, help="sampling time per preset")
    parser.add_argument("--batch-size", type=int, default=1280)
    args = parser.parse_args()
    unknown = [name for name in args.presets if name not in PRESETS]
    if unknown:
        parser.error(f"unknown presets {unknown}; known: {', '.join(sorted(PRESETS))}")
    if args.seconds <= 0 or args.threads < 1 or args.batch_size < 1:
        parser.error("--seconds, --threads and --batch-size must be positive")
    if shutil.which("perf") is None:
        raise SystemExit("perf not found: install linux-tools (Debian: apt install linux-perf)")
    torch.set_num_threads(args.threads)
    print(
        f"batch {args.batch_size}, {args.threads} threads, forward + backward of actor + twin "
        "critics (vmap), grouped task ids; shares of perf's samples over all threads"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            profile(preset, args.seconds, args.batch_size, Path(tmp))


if __name__ == "__main__":
    main()
