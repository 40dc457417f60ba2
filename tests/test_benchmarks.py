"""Smoke runs of the benchmark scripts at tiny sizes (each runs and exits cleanly), and checks of
the helpers whose results the benchmarks rely on."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str) -> ModuleType:
    if str(BENCHMARKS) not in sys.path:  # the scripts import their sibling helpers, as when run
        sys.path.insert(0, str(BENCHMARKS))
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _run(name: str, argv: list[str], monkeypatch) -> None:
    module = _load(name)
    monkeypatch.setattr(sys, "argv", [name, *argv])
    module.main()


def test_update_benchmark_runs():
    module = _load("update_throughput")
    argv = ["--presets", "mtsac_mt10_v3", "care_ptsl_mt10_v3", "--batch-size", "20"]
    argv += ["--rounds", "2", "--iters", "1", "--warmup", "1", "--stat", "paired", "--profile"]
    assert module.main(argv) == 0


def test_module_benchmark_runs(monkeypatch):
    argv = ["--batch-size", "20", "--rounds", "2", "--iters", "1", "--benchmarks", "MT10"]
    argv += ["--families", "care_ptsl", "--split-batch", "10", "--stat", "paired"]
    _run("module_throughput", argv, monkeypatch)


@pytest.mark.slow  # builds MT10 twice
def test_collect_benchmark_runs(monkeypatch):
    argv = ["--frames", "500", "--rounds", "1", "--strategies", "sync"]
    _run("collect_throughput", [*argv, "--max-episode-steps", "20"], monkeypatch)


@pytest.mark.parametrize("preset", ["mtsac_matched_mt10", "care_ptsl_mt10"])
def test_vmapped_twin_critics_match_two_separate_calls(preset):
    """The benchmark's vmapped critics compute what two calls do: outputs and gradients."""
    module = _load("module_throughput")
    from ptsl_torchrl.modules import grouped_task_ids
    from ptsl_torchrl.params import ACTION_DIM, PRESETS

    torch.manual_seed(0)
    spec = PRESETS[preset]
    _, q1, q2 = module.preset_networks(preset)
    with torch.no_grad():  # non-zero task branches, so that every part gets a gradient
        for p in (*q1.parameters(), *q2.parameters()):
            p.add_(0.01 * torch.randn_like(p))
    obs = torch.randn(20, spec.observation_dim)
    action = torch.rand(20, ACTION_DIM) * 2 - 1
    task_id = grouped_task_ids(20, spec.num_tasks)
    results = {}
    for critics in module.CRITICS:
        twin_q, leaves = module.twin_critics(q1, q2, critics)
        out = twin_q(obs, action, task_id)
        out.backward()
        results[critics] = (out.detach(), leaves)
    (vmapped, stacked), (separate, own) = results["vmap"], results["separate"]
    torch.testing.assert_close(vmapped, separate)
    half = len(own) // 2
    assert len(stacked) == half
    for leaf, p1, p2 in zip(stacked, own[:half], own[half:], strict=True):
        torch.testing.assert_close(leaf.grad, torch.stack([p1.grad, p2.grad]))


def test_twin_critics_reject_an_unknown_mode():
    module = _load("module_throughput")
    q = torch.nn.Linear(2, 1)
    with pytest.raises(ValueError, match="critics must be one of"):
        module.twin_critics(q, q, "loop")


def test_split_ratios_leave_out_rounds_without_a_positive_base():
    module = _load("module_throughput")
    assert module._median_ratio([2.0, 3.0, 5.0], [1.0, 0.0, -1.0]) == 2.0
    assert math.isnan(module._median_ratio([1.0], [0.0]))


def test_train_benchmark_runs(tmp_path, capsys):
    """The real training loop, timed at a tiny size: one arm, results as JSON and markdown."""
    module = _load("train_throughput")
    out = tmp_path / "tt.json"
    argv = ["--quick", "--tiny", "--methods", "mtsac", "--collectors", "serial"]
    assert module.main([*argv, "--updates", "eager", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    (run,) = result["runs"]
    assert run["arm"] == ["MT10", "mtsac", "serial", "eager"]
    assert run["sps"] > 0 and run["setup_s"] >= 0 and run["compile_s"] is None
    assert run["updates"] == 5 + 10  # warm-up and measured steps, one update each
    assert "| MT10 | mtsac | serial | eager | 1 |" in out.with_suffix(".md").read_text()
    assert "steps/s" in capsys.readouterr().out


def test_train_benchmark_ratios_are_paired_by_round():
    module = _load("train_throughput")
    arms = [("MT10", "mtsac", c, u) for c in ("serial", "async") for u in ("eager", "compiled")]
    rates = {("serial", "eager"): [10, 20], ("serial", "compiled"): [15, 20]}
    rates |= {("async", "eager"): [30, 40], ("async", "compiled"): [30, 80]}
    runs = [
        {"round": k, "arm": list(arm), "sps": rates[arm[2:]][k], "compile_s": None}
        | {"setup_s": 1.0, "warm_s": 1.0}
        for arm in arms
        for k in range(2)
    ]
    summary, ratios = module.summarize(runs, arms)
    assert [row["sps"] for row in summary] == [15, 17.5, 35, 55]
    assert summary[0]["projected_full_run_h"] == pytest.approx(1e6 / 15 / 3600)
    got = {(r["arm"], r["ratio"]): r["per_round"] for r in ratios}
    assert got[("async/eager", "async/serial")] == [3.0, 2.0]
    assert got[("async/compiled", "async/serial")] == [2.0, 4.0]
    assert got[("serial/compiled", "compiled/eager")] == [1.5, 1.0]
    assert got[("async/compiled", "compiled/eager")] == [1.0, 2.0]
    assert [r["median"] for r in ratios if r["arm"] == "async/compiled"] == [3.0, 1.5]


@pytest.mark.parametrize("script", sorted(p.name for p in BENCHMARKS.glob("*.sh")))
def test_shell_script_parses_and_its_presets_exist(script):
    import re
    import subprocess

    path = BENCHMARKS / script
    subprocess.run(["bash", "-n", str(path)], check=True)
    text = path.read_text()
    experiments = BENCHMARKS.parent / "configs" / "experiment"
    # every preset the script names in full: PRESET=${PRESET:-name} and +experiment=name
    names = re.findall(r"PRESET:-([A-Za-z0-9_]+)\}", text)
    names += re.findall(r"\+experiment=([A-Za-z0-9_]+)(?=[\"\s])", text)
    for name in names:
        assert (experiments / f"{name}.yaml").is_file(), f"{script} names a missing preset {name}"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A 20-step MT-SAC run on two single tasks, with its checkpoint."""
    from recipe_utils import compose_config, load_recipe

    run_dir = tmp_path_factory.mktemp("tiny") / "run"
    cfg = compose_config(
        [
            "env=single_task",
            "env.benchmark=[reach-v3,drawer-close-v3]",
            "model=mtsac",
            "model.hidden_dim=16",
            "logger=csv",
            "progress=false",
            "threads=1",
            f"run_dir={run_dir}",
            "env.max_episode_steps=10",
            "total_steps=20",
            "eval_every=0",
            "checkpoint_every=20",
            "algo.init_random_steps=10",
            "algo.batch_size=20",
        ]
    )
    load_recipe("train").train(cfg)
    return run_dir


def test_q_check_compares_critic_values_with_discounted_returns(tiny_run):
    result = _load("q_check").check(tiny_run, steps=[0, 9])
    assert result["env_steps"] == 20 and set(result["tasks"]) == {"reach-v3", "drawer-close-v3"}
    for modes in result["tasks"].values():
        assert set(modes) == {"mean", "sampled"}
        for row in modes.values():
            assert set(row["steps"]) == {"0", "9"} and row["alpha"] > 0
            for cell in row["steps"].values():
                assert math.isfinite(cell["Q"]) and math.isfinite(cell["G"])


@pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high:UserWarning")
def test_rollout_trace_follows_the_policy_and_the_scripted_expert(tiny_run, monkeypatch, capsys):
    module = _load("rollout_trace")
    for scripted in (False, True):
        names, td, env_steps = module.trace(tiny_run, scripted=scripted)
        assert names == ["reach-v3", "drawer-close-v3"]
        assert td.batch_size == torch.Size([2, 10]) and env_steps == (0 if scripted else 20)
        assert torch.isfinite(td["action"]).all() and td["action"].abs().max() <= 1.0
    monkeypatch.setattr(sys, "argv", ["rollout_trace", str(tiny_run), "--every", "5"])
    module.main()
    out = capsys.readouterr().out
    assert "policy at env step 20" in out and out.count("first success at step") == 2


def test_reward_probe_drives_the_gripper_through_the_waypoints(tiny_run, monkeypatch, capsys):
    module = _load("reward_probe")
    points = [np.array([0.0, 0.6, 0.25]), np.array([0.05, 0.65, 0.2])]
    rows = module.probe(tiny_run, points, task="drawer-close-v3", hold=40)
    assert len(rows) == 2
    for row, point in zip(rows, points, strict=True):
        assert np.abs(np.array(row["hand"]) - point).max() < 0.01
        assert math.isfinite(row["reward"]) and row["tcp_to_object"] > 0
        assert {"success", "grasp_reward", "in_place_reward"} <= set(row)
    with pytest.raises(ValueError, match="not in the run's tasks"):
        module.probe(tiny_run, points, task="push-v3")
    with pytest.raises(ValueError, match="hold must be"):
        module.probe(tiny_run, points, hold=0)
    with pytest.raises(ValueError, match="exceed the env's episode"):
        module.probe(tiny_run, points * 10, hold=30)
    with pytest.raises(argparse.ArgumentTypeError, match="x,y,z"):
        module.parse_point("0.1,0.2")
    monkeypatch.setattr(
        sys, "argv", ["reward_probe", str(tiny_run), "--to=0,0.6,0.25", "--hold", "20"]
    )
    module.main()
    assert "grasp_reward" in capsys.readouterr().out


def _budget(cfg, *extra: str) -> dict:
    """What a learning-check script must keep equal across methods: SAC values and schedule."""
    from omegaconf import OmegaConf

    keys = ("total_steps", "eval_every", "eval_episodes", *extra)
    return {"algo": OmegaConf.to_container(cfg.algo), **{k: cfg[k] for k in keys}}


@pytest.mark.parametrize("variant", ["preset", "fast"])
def test_mt10_script_runs_every_method_on_the_same_budget(variant):
    """benchmarks/mt10_mwplus_cpu.sh: each method's paper preset, the same overrides for all."""
    import re

    from recipe_utils import compose_config

    from ptsl_torchrl.config import validate_config

    text = (BENCHMARKS / "mt10_mwplus_cpu.sh").read_text()
    methods = re.search(r'METHODS=\$\{METHODS:-"([^"]+)"\}', text).group(1).split()
    assert methods == ["care_ptsl", "ptsl", "care", "mtsac_matched"]
    # the overrides the script's run() passes, with its defaults for the shell variables
    call = re.search(r"recipes/train\.py (.*?)>>", text, re.S).group(1)
    values = {
        "TOTAL_STEPS": re.search(r"TOTAL_STEPS:-(\d+)", text).group(1),
        "EVAL_EVERY": re.search(r"EVAL_EVERY:-(\d+)", text).group(1),
    }
    # the variant's branch of the script's case: SAC="..." and LABEL=...
    branch = re.search(rf'\n  {variant}\) SAC="([^"]*)"\s+LABEL=("?)(\w*)\2 ;;', text)
    values["SAC"], values["LABEL"] = branch.group(1), branch.group(3)
    assert values["LABEL"] == {"preset": "", "fast": "_fast"}[variant]
    tokens = [t.strip('"') for t in call.replace("\\\n", " ").split()]
    assert tokens[:2] == ["+experiment=$1_mt10_mwplus", "preset=$1_mt10_mwplus$LABEL"], tokens
    tokens = [t for t in tokens[2:] if t != "$EXTRA" and not t.startswith(("seed=", "run_dir="))]
    overrides = " ".join(re.sub(r"\$(\w+)", lambda m: values[m.group(1)], t) for t in tokens)
    changed = {"alpha_init": 0.1, "actor_lr": 1e-3, "critic_lr": 1e-3, "alpha_lr": 1e-3}
    budget = None
    for method in methods:
        exp = f"+experiment={method}_mt10_mwplus"
        label = f"preset={method}_mt10_mwplus{values['LABEL']}"
        cfg = compose_config([exp, label, *overrides.split()])
        validate_config(cfg)
        assert cfg.env.protocol == "mwplus" and cfg.env.goals == "resample"
        assert cfg.env.max_episode_steps == 500 and cfg.env.reward_function_version == "v2"
        # the SAC values are the presets' own (but the labelled variant's two changes), and
        # the budget is the same for every method
        preset = compose_config([exp])
        for key in ("gamma", "tau", "actor_lr", "critic_lr", "alpha_lr", "alpha_init"):
            want = changed[key] if variant == "fast" and key in changed else preset.algo[key]
            assert cfg.algo[key] == want, (method, key)
        assert cfg.model == preset.model
        this = _budget(cfg, "threads")
        assert budget in (None, this), method
        budget = this
    assert budget["algo"]["batch_size"] == 320 and budget["algo"]["utd_ratio"] == 0.5


def test_keep_logs_copies_what_the_report_reads_and_refuses_a_non_run(tmp_path):
    import subprocess

    run = tmp_path / "run"
    (run / "csv" / "x" / "scalars" / "eval").mkdir(parents=True)
    (run / "csv" / "x" / "scalars" / "eval" / "success_rate.csv").write_text("0,0.0\n")
    (run / "run_meta.json").write_text("{}")
    (run / "config.yaml").write_text("seed: 1\n")
    (run / "checkpoint.pt").write_bytes(b"big")
    dest = tmp_path / "kept" / "s1"
    script = str(BENCHMARKS / "keep_logs.sh")
    subprocess.run(["bash", script, str(run), str(dest)], check=True)
    assert sorted(p.name for p in dest.iterdir()) == ["config.yaml", "csv", "run_meta.json"]
    assert (dest / "csv" / "x" / "scalars" / "eval" / "success_rate.csv").read_text() == "0,0.0\n"
    # a second copy replaces the logs rather than nesting them
    subprocess.run(["bash", script, str(run), str(dest)], check=True)
    assert not (dest / "csv" / "csv").exists()
    (run / "config.yaml").unlink()
    bad = subprocess.run(["bash", script, str(run), str(tmp_path / "other")], capture_output=True)
    assert bad.returncode == 1 and b"has no config.yaml" in bad.stderr
    assert not (tmp_path / "other").exists()


@pytest.mark.parametrize("protocol", ["paper", "mwplus"])
def test_cpu_learning_script_runs_both_methods_on_the_same_budget(protocol):
    """benchmarks/cpu_learning.sh: the cpu_smoke presets, 3 seeds, one budget for both methods."""
    import re

    from recipe_utils import compose_config

    from ptsl_torchrl.config import validate_config

    text = (BENCHMARKS / "cpu_learning.sh").read_text()
    methods = re.search(r'METHODS=\$\{METHODS:-"([^"]+)"\}', text).group(1).split()
    assert methods == ["care_ptsl", "mtsac"]
    assert re.search(r'SEEDS=\$\{SEEDS:-"([^"]+)"\}', text).group(1).split() == ["1", "2", "3"]
    total = re.search(r"TOTAL_STEPS:-(\d+)", text).group(1)
    call = re.search(r"recipes/train\.py (.*?)>>", text, re.S).group(1)
    tokens = [t.strip('"') for t in call.replace("\\\n", " ").split()]
    assert tokens[0] == "+experiment=cpu_smoke_$1_$PROTOCOL", tokens
    assert "total_steps=$TOTAL_STEPS" in tokens and "resume=auto" in tokens
    budget = None
    for method in methods:
        cfg = compose_config([f"+experiment=cpu_smoke_{method}_{protocol}", f"total_steps={total}"])
        validate_config(cfg)
        # the script's default budget is the presets' own
        assert (
            cfg.total_steps
            == compose_config([f"+experiment=cpu_smoke_{method}_{protocol}"]).total_steps
        )
        assert cfg.env.protocol == protocol
        if protocol == "paper":
            assert cfg.env.goals == "fixed" and cfg.env.max_episode_steps == 150
        this = _budget(cfg)
        assert budget in (None, this), method
        budget = this
    assert budget["algo"]["batch_size"] == 320 and budget["algo"]["utd_ratio"] == 0.5


def test_keep_all_logs_copies_every_run_and_skips_a_folder_without_metadata(tmp_path):
    import subprocess

    runs = tmp_path / "runs"
    for name in ("a_s1", "b_s1"):
        (runs / name / "csv").mkdir(parents=True)
        (runs / name / "run_meta.json").write_text("{}")
        (runs / name / "config.yaml").write_text("seed: 1\n")
    (runs / "failed_s2").mkdir()  # a run that failed before its start
    dest = tmp_path / "kept"
    subprocess.run(["bash", str(BENCHMARKS / "keep_all_logs.sh"), str(runs), str(dest)], check=True)
    assert sorted(p.name for p in dest.iterdir()) == ["a_s1", "b_s1"]
