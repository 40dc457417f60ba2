"""Smoke runs of the benchmark scripts at tiny sizes: they keep running and print a headline."""

from __future__ import annotations

import importlib.util
import math
import os
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _run(name: str, argv: list[str], monkeypatch) -> None:
    module = _load(name)
    monkeypatch.setattr(sys, "argv", [name, *argv])
    module.main()


def test_update_benchmark_with_the_autograd_paths(capsys):
    module = _load("update_throughput")
    argv = ["--presets", "mtsac_matched_mt10_v3", "care_ptsl_mt10_v3", "--batch-size", "20"]
    argv += ["--rounds", "2", "--iters", "1", "--warmup", "1", "--autograd-ptsl"]
    argv += ["--autograd-care", "--unfolded", "--stat", "paired", "--profile", "--python-bodies"]
    assert module.main(argv) == 0
    out = capsys.readouterr().out
    assert "autograd PTSL ops" in out and "autograd CARE ops" in out and "op self ms" in out
    assert "task encoding not folded" in out and "(Python fused bodies)" in out
    assert " py-bodies " in out and "fused_bodies=" in out
    # Two rounds: the quartiles of the headline's per-round ratios come right before it.
    assert out.strip().splitlines()[-2].startswith("care_ptsl/mtsac per-round ratios: p25 ")
    assert "over 2 rounds" in out.strip().splitlines()[-2]
    assert out.strip().splitlines()[-1].startswith("care_ptsl/mtsac ratio: ")


PAIRED = ["--stat", "paired"]


def test_module_benchmark(capsys, monkeypatch):
    argv = ["--batch-size", "20", "--rounds", "1", "--iters", "1", "--benchmarks", "MT10"]
    argv += ["--no-gather", "--autograd-ptsl", "--autograd-care", "--unfolded"]
    argv += ["--python-bodies"]
    _run("module_throughput", [*argv, "--torch-vmap-route", *PAIRED], monkeypatch)
    out = capsys.readouterr().out
    assert "autograd PTSL ops" in out and "autograd CARE ops" in out
    assert "(Python fused bodies)" in out and " py-bodies " in out and "; fused bodies: " in out
    assert "torch's vmap handler" in out and " torch-vmap " in out
    assert "task encoding not folded" in out and "under memory load" not in out
    assert "care_ptsl/mtsac per-round ratios (MT10): " in out and "(one round)" in out
    assert ", cpu; forward + backward of actor + twin critics (vmap)" in out
    assert out.strip().splitlines()[-1].startswith("care_ptsl/mtsac ratio: ")


def test_module_benchmark_with_separate_critics(capsys, monkeypatch):
    argv = ["--batch-size", "20", "--rounds", "1", "--iters", "1", "--benchmarks", "MT10"]
    argv += ["--families", "care_ptsl", "--no-gather", "--critics", "separate"]
    _run("module_throughput", argv, monkeypatch)
    out = capsys.readouterr().out
    assert "twin critics (separate)" in out
    assert out.strip().splitlines()[-1].startswith("care_ptsl/mtsac ratio: ")


@pytest.mark.parametrize("preset", ["mtsac_matched_mt10", "care_ptsl_mt10"])
def test_vmapped_twin_critics_match_two_separate_calls(preset):
    """The benchmark's vmapped critics compute what two calls do: outputs and gradients."""
    module = _load("module_throughput")
    from ptsl_torchrl.modules import grouped_task_ids, task_grouped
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
        with task_grouped():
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


def test_module_benchmark_under_memory_load(capsys, monkeypatch):
    argv = ["--batch-size", "20", "--rounds", "1", "--iters", "1", "--benchmarks", "MT10"]
    _run(
        "module_throughput",
        [*argv, "--no-gather", "--memory-load", "--families", "care_ptsl"],
        monkeypatch,
    )
    out = capsys.readouterr().out
    assert "under memory load" in out
    # Only the headline's two families, without the paper MT-SAC to compare with.
    rows = [line.split() for line in out.splitlines() if line.startswith("MT10 ")]
    assert {row[1] for row in rows} == {"mtsac_matched", "care_ptsl"}
    assert all(row[-1] == "n/a" for row in rows)
    assert "per-round ratios" not in out  # not paired: no quartiles
    assert out.strip().splitlines()[-1].startswith("care_ptsl/mtsac ratio: ")


def test_module_benchmark_splits_fixed_and_per_row_costs(capsys, monkeypatch):
    argv = ["--batch-size", "20", "--split-batch", "10", "--rounds", "2", "--iters", "1"]
    _run(
        "module_throughput", [*argv, "--benchmarks", "MT10", "--families", "care_ptsl"], monkeypatch
    )
    out = capsys.readouterr().out
    assert "split from batches 10 and 20" in out
    split = out.split("split from batches", 1)[1].splitlines()
    rows = [line.split() for line in split if line.startswith("MT10 ")]
    assert [row[1] for row in rows] == ["mtsac_matched", "care_ptsl"]
    assert all(len(row) == 6 for row in rows)
    # The baseline against itself, unless a disturbed round left no positive fit to divide by.
    assert all(value in ("1.00", "nan") for value in rows[0][-2:])
    assert out.strip().splitlines()[-1].startswith("care_ptsl/mtsac ratio: ")


def test_module_benchmark_refuses_the_cpu_clock_on_a_gpu(monkeypatch, capsys):
    # Refused while parsing, before any network is built: no GPU is needed to check it.
    with pytest.raises(SystemExit):
        _run("module_throughput", ["--device", "cuda", "--clock", "cpu"], monkeypatch)
    assert "--clock cpu measures host CPU time" in capsys.readouterr().err


@pytest.mark.parametrize("split", ["0", "20", "40"])
def test_module_benchmark_rejects_a_split_batch_out_of_range(split, monkeypatch, capsys):
    with pytest.raises(SystemExit):
        _run("module_throughput", ["--batch-size", "20", "--split-batch", split], monkeypatch)
    assert "--split-batch must be between 1 and --batch-size - 1 (19)" in capsys.readouterr().err


def test_fused_backbone_benchmark(capsys, monkeypatch):
    _run(
        "ptsl_fused_throughput",
        ["--batch-size", "20", "--rounds", "1", "--iters", "1"],
        monkeypatch,
    )
    out = capsys.readouterr().out
    assert "twin critics (vmap)" in out
    assert out.strip().splitlines()[-1].startswith("fused/autograd ratio: ")


def test_fused_backbone_benchmark_rejects_batches_without_a_row_per_task(monkeypatch, capsys):
    with pytest.raises(SystemExit):
        _run("ptsl_fused_throughput", ["--batch-size", "5"], monkeypatch)
    assert "at least 10 (a row per task)" in capsys.readouterr().err


def test_gemm_alignment_benchmark(capsys, monkeypatch):
    _run("gemm_alignment", ["--batch-size", "16", "--rounds", "1", "--iters", "1"], monkeypatch)
    out = capsys.readouterr().out
    assert "mtsac_matched_mt10" in out and "care_ptsl_mt10" in out


def test_split_ratios_leave_out_rounds_without_a_positive_base():
    module = _load("module_throughput")
    assert module._median_ratio([2.0, 3.0, 5.0], [1.0, 0.0, -1.0]) == 2.0
    assert math.isnan(module._median_ratio([1.0], [0.0]))


def test_vmap_route_switches_and_restores():
    from ptsl_torchrl.modules import fused_function

    module = _load("module_throughput")
    assert fused_function.DIRECT_VMAP
    with module.vmap_route(False):
        assert not fused_function.DIRECT_VMAP
    assert fused_function.DIRECT_VMAP
    with pytest.raises(RuntimeError), module.vmap_route(False):
        raise RuntimeError
    assert fused_function.DIRECT_VMAP


def _perf_usable() -> bool:
    import shutil
    import subprocess

    if shutil.which("perf") is None:
        return False
    # As the script does: a perf child attached to this (its parent) process.
    probe = subprocess.run(
        ["perf", "record", "-q", "-p", str(os.getpid()), "-o", "/dev/null", "--", "sleep", "0.1"],
        capture_output=True,
    )
    return probe.returncode == 0


@pytest.fixture
def sibling_scripts(monkeypatch):
    """For scripts that import their sibling module_throughput and set the thread count."""
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.mark.skipif(not _perf_usable(), reason="needs Linux perf, allowed to record")
def test_perf_step_profile(capsys, monkeypatch, sibling_scripts):
    argv = ["--presets", "mtsac_mt10_v3", "--batch-size", "20", "--seconds", "1"]
    _run("perf_step", [*argv, "--threads", "1"], monkeypatch)
    out = capsys.readouterr().out
    assert "mtsac_mt10_v3: " in out and " ms/step over " in out
    assert "main    libtorch_cpu" in out
    assert "BLAS (all threads): packed sgemm " in out


def test_perf_step_rejects_unknown_presets(capsys, monkeypatch, sibling_scripts):
    with pytest.raises(SystemExit):
        _run("perf_step", ["--presets", "mtsac_mt10_v3", "care_ptls_mt10"], monkeypatch)
    assert "unknown presets ['care_ptls_mt10']" in capsys.readouterr().err


def test_perf_step_says_when_perf_is_missing(monkeypatch, sibling_scripts):
    import shutil

    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(SystemExit, match="perf not found"):
        _run("perf_step", ["--presets", "mtsac_mt10_v3", "--seconds", "1"], monkeypatch)


@pytest.fixture
def overhead_floor(sibling_scripts):
    """The overhead_floor script as a module."""
    return _load("overhead_floor")


def test_overhead_floor(overhead_floor, capsys):
    overhead_floor.main(
        ["--rounds", "1", "--iters", "1", "--families", "care_ptsl", "--width", "4"]
    )
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].startswith("widths 4 (ptsl_dim 2), one row per task, 1 threads, cpu clock")
    rows = {line.split()[1]: line.split() for line in out[2:]}
    assert set(rows) == {"mtsac_matched", "care_ptsl"}
    assert rows["mtsac_matched"][4] == "1.00"  # the baseline's own ratio
    # CARE+PTSL makes more calls than MT-SAC: aten operations and Python function calls.
    assert int(rows["care_ptsl"][5]) > int(rows["mtsac_matched"][5]) > 0
    assert int(rows["care_ptsl"][6]) > int(rows["mtsac_matched"][6]) > 0


def test_overhead_floor_cuts_every_width(overhead_floor):
    assert overhead_floor.tiny_widths("care_ptsl_mt10", 8) == {
        "hidden_dim": 8,
        "encoder_hidden_dim": 8,
        "feature_dim": 8,
        "task_encoding_dim": 8,
        "ptsl_dim": 4,
    }
    assert overhead_floor.tiny_widths("mtsac_matched_mt10", 3) == {"hidden_dim": 3}


def test_overhead_floor_rejects_a_zero_width(overhead_floor, capsys):
    with pytest.raises(SystemExit):
        overhead_floor.main(["--width", "0"])
    assert "must be positive" in capsys.readouterr().err
