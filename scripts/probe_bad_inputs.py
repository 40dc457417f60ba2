"""Run the training and evaluation recipes on bad inputs and faults; print what each one did.

    python scripts/probe_bad_inputs.py [--out table.md]

Each case runs the real command line in a fresh, empty folder, and the table gives its exit
code, the seconds it took to fail, the files it created or changed (in that folder and in the
run it points at), and the first line of its message. The checkpoint cases use a tiny run
that the script trains first (about a minute on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
TRAIN = [sys.executable, str(ROOT / "recipes" / "train.py")]
EVALUATE = [sys.executable, str(ROOT / "recipes" / "evaluate.py")]
TINY = [
    "env.benchmark=[reach-v3,drawer-close-v3]",
    "model=mtsac",
    "model.hidden_dim=16",
    "logger=csv",
    "progress=false",
    "env.max_episode_steps=10",
    "total_steps=40",
    "eval_every=20",
    "eval_episodes=1",
    "checkpoint_every=20",
    "algo.init_random_steps=10",
    "algo.batch_size=20",
    "threads=1",
]


def tree(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def run(name: str, command: list[str], watch: Path | None = None) -> dict[str, str]:
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        before = tree(watch) if watch else {}
        env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
        start = time.perf_counter()
        proc = subprocess.run(command, cwd=work, capture_output=True, text=True, env=env)
        seconds = time.perf_counter() - start
        changed = sorted(tree(work))
        if watch:
            after = tree(watch)
            changed += [f"{watch.name}/{k}" for k in after if before.get(k) != after[k]]
            changed += [f"{watch.name}/{k} (deleted)" for k in before if k not in after]
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    message = lines[-1] if lines else proc.stdout.strip().splitlines()[-1]
    return {
        "case": name,
        "exit": str(proc.returncode),
        "seconds": f"{seconds:.1f}",
        "files changed": ", ".join(changed) if changed else "none",
        "stderr lines": str(len(lines)),
        "message": message.replace("|", "\\|")[:240],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = parser.parse_args()

    scratch = Path(tempfile.mkdtemp(prefix="probe_"))
    good = scratch / "good"
    subprocess.run([*TRAIN, *TINY, f"run_dir={good}"], check=True, capture_output=True)
    ckpt = good / "checkpoint.pt"
    bad = scratch / "bad"
    bad.mkdir()
    (bad / "garbage.pt").write_bytes(os.urandom(4096))
    (bad / "truncated.pt").write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    torch.save({"weight": torch.zeros(3)}, bad / "foreign.pt")
    (bad / "emb.json").write_text('{"reach-v3": [0.1, 0.2]}')

    new = [*TINY, "run_dir=run"]
    cases = [
        ("typo with + (algo)", [*TRAIN, *new, "+algo.batch_sise=128"], None),
        ("typo with + (top level)", [*TRAIN, *new, "+totl_steps=100"], None),
        ("typo without + (Hydra's own check)", [*TRAIN, *new, "algo.batch_sise=128"], None),
        ("unknown loss", [*TRAIN, *new, "algo.loss_function=l3"], None),
        ("infinite learning rate", [*TRAIN, *new, "algo.actor_lr=inf"], None),
        ("infinite alpha init", [*TRAIN, *new, "algo.alpha_init=inf"], None),
        ("infinite utd ratio", [*TRAIN, *new, "algo.utd_ratio=inf"], None),
        ("bad residual", [*TRAIN, *new[:1], "model=ptsl", *new[2:], "model.residual=x"], None),
        ("bad target entropy", [*TRAIN, *new, "algo.target_entropy=high"], None),
        ("negative seed", [*TRAIN, *new, "seed=-1"], None),
        ("negative threads", [*TRAIN, *new, "threads=-1"], None),
        ("device=gpu0", [*TRAIN, *new, "device=gpu0"], None),
        ("bad embedding file", [*TRAIN, *new[:1], "model=care", *new[2:],
                                f"model.task_embeddings_path={bad / 'emb.json'}"], None),
        ("existing run dir without resume", [*TRAIN, *TINY, f"run_dir={good}"], good),
        ("resume of a finished run", [*TRAIN, *TINY, f"run_dir={good}", "resume=true"], good),
        ("garbage checkpoint (train)", [*TRAIN, *new, f"resume={bad / 'garbage.pt'}"], None),
        ("truncated checkpoint (train)", [*TRAIN, *new, f"resume={bad / 'truncated.pt'}"], None),
        ("foreign checkpoint (train)", [*TRAIN, *new, f"resume={bad / 'foreign.pt'}"], None),
        ("other-architecture checkpoint (train)",
         [*TRAIN, *TINY, f"run_dir={good}", "resume=true", "total_steps=60",
          "model.hidden_dim=32"], good),
        ("garbage checkpoint (evaluate)",
         [*EVALUATE, str(good), "--checkpoint", str(bad / "garbage.pt")], good),
        ("truncated checkpoint (evaluate)",
         [*EVALUATE, str(good), "--checkpoint", str(bad / "truncated.pt")], good),
        ("foreign checkpoint (evaluate)",
         [*EVALUATE, str(good), "--checkpoint", str(bad / "foreign.pt")], good),
    ]  # fmt: skip
    if not torch.cuda.is_available():
        cases.insert(12, ("device=cuda without a GPU", [*TRAIN, *new, "device=cuda"], None))
    rows = [run(name, command, watch) for name, command, watch in cases]
    columns = list(rows[0])
    table = [
        "| " + " | ".join(columns) + " |",
        "|" + "|".join("---" for _ in columns) + "|",
        *("| " + " | ".join(row[c] for c in columns) + " |" for row in rows),
    ]
    text = "\n".join(table) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
