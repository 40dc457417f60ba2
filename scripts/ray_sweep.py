"""Run a sweep of ``recipes/train.py`` on a Ray cluster, one Ray task per job.

    python scripts/ray_sweep.py --address auto --gpus-per-job 1 -- device=cuda \
        +experiment=care_ptsl_mt10_mwplus,mtsac_matched_mt10_mwplus seed=1,2,3
    python scripts/ray_sweep.py --address local --cpus-per-job 1 -- seed=1,2 total_steps=1000

The overrides after ``--`` are expanded as ``recipes/train.py -m`` expands them (Hydra's basic
sweeper: every combination of the comma-separated values). Every job runs the training recipe
as its own process on a node of the cluster, as a job of the sweep ``--sweep-name``: its run dir
is ``<sweep dir>/<run_name>``, the sweep is its wandb group and it is ``resume=auto``, so that
running the same command with the same ``--sweep-name`` again continues the stopped runs
(finished runs do nothing). The nodes must see this checkout and the sweep dir at the same
paths (a shared file system), as for SLURM. Ctrl-C (or ``ray.cancel``) stops every running job
at the end of its episode with a checkpoint (SIGTERM to its process).

``--address auto`` joins the running cluster (``ray start --head`` / ``RAY_ADDRESS``), ``local``
starts a Ray instance on this machine for the sweep. Exit code 0 when every job succeeded.
"""

from __future__ import annotations

import argparse
import datetime
import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ptsl_torchrl.sweeps import sweep_job_overrides  # noqa: E402


def expand(overrides: list[str]) -> list[list[str]]:
    """The jobs of a sweep: one override list per combination, in ``-m``'s order."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(overrides)
    return [job for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]


def run_job(args: list[str], cwd: str, log: str) -> int:
    """One job: the training recipe as a child process; SIGTERM to it when the task is
    cancelled, so that it stops with a checkpoint."""
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as out:
        proc = subprocess.Popen(
            [sys.executable, str(ROOT / "recipes" / "train.py"), *args],
            cwd=cwd,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        try:
            return proc.wait()
        except BaseException:
            proc.send_signal(signal.SIGTERM)
            proc.wait()
            raise


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--address", default="auto", help="Ray address, or 'local'")
    parser.add_argument("--sweep-name", default=None, help="default: the current time")
    parser.add_argument("--sweep-dir", default=None, help="default: sweeps/<sweep name>")
    parser.add_argument("--cpus-per-job", type=float, default=1.0)
    parser.add_argument("--gpus-per-job", type=float, default=0.0)
    parser.add_argument("--local-cpus", type=int, default=None, help="CPUs of a local instance")
    parser.add_argument("overrides", nargs="*", help="recipes/train.py overrides, after --")
    opts = parser.parse_args(argv)

    import ray

    name = opts.sweep_name or datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    sweep_dir = Path(opts.sweep_dir or Path("sweeps") / name).resolve()
    jobs = expand(opts.overrides)
    common = sweep_job_overrides(name, str(sweep_dir))
    env_vars = {k: os.environ[k] for k in ("PYTHONPATH",) if k in os.environ}
    if opts.address == "local":
        ray.init(
            num_cpus=opts.local_cpus, include_dashboard=False, runtime_env={"env_vars": env_vars}
        )
    else:
        ray.init(address=opts.address, runtime_env={"env_vars": env_vars})
    task = ray.remote(run_job).options(num_cpus=opts.cpus_per_job, num_gpus=opts.gpus_per_job)
    print(f"sweep {name}: {len(jobs)} jobs into {sweep_dir}")
    refs = []
    for i, job in enumerate(jobs):
        print(f"  #{i}: {' '.join(job)}")
        log = str(sweep_dir / ".ray" / f"job_{i}.log")
        refs.append(task.remote([*job, *common], os.getcwd(), log))
    try:
        codes = ray.get(refs)
    except KeyboardInterrupt:
        for ref in refs:
            ray.cancel(ref)
        print("stopping: every running job writes a checkpoint at the end of its episode")
        ray.wait(refs, num_returns=len(refs), timeout=600)
        return 130
    finally:
        ray.shutdown()
    for i, code in enumerate(codes):
        print(f"  #{i}: exit code {code} (log: {sweep_dir / '.ray' / f'job_{i}.log'})")
    return 0 if all(code == 0 for code in codes) else 1


if __name__ == "__main__":
    sys.exit(main())
