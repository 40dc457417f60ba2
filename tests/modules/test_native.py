"""Tests for the loader of the fused stacks' compiled bodies (the C++ extension)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time

import pytest
import torch

from ptsl_torchrl.modules import PTSLBackbone, grouped_task_ids, native, task_grouped


def test_use_native_switches_and_restores(compiled_bodies):
    assert native.available()
    with native.use_native(False):
        assert native.extension() is None
        with native.use_native(True):
            assert native.extension() is compiled_bodies
        assert not native.available()
    assert native.available()


def test_use_native_rejects_a_non_bool():
    with pytest.raises(TypeError, match="takes a bool"), native.use_native("no"):
        pass


def test_the_environment_variable_switches_it_off():
    code = "from ptsl_torchrl.modules import native; print(native.available())"
    env = {**os.environ, native.ENV_VAR: "0"}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "False"


def test_a_failed_build_falls_back_to_the_python_bodies(monkeypatch, caplog):
    builds = []

    def failing_build():
        builds.append(1)
        raise RuntimeError("no compiler")

    monkeypatch.setattr(native, "_module", None)
    monkeypatch.setattr(native, "_failed", False)
    monkeypatch.setattr(native, "_enabled", True)
    monkeypatch.setattr(native, "_build", failing_build)
    with caplog.at_level(logging.WARNING, logger=native.__name__):
        assert native.extension() is None
        assert native.extension() is None  # not retried on every call
    assert builds == [1]
    assert "could not be built" in caplog.text and "no compiler" in caplog.text
    # The fused stack still runs, on its Python bodies.
    net = PTSLBackbone(in_dim=40, out_dim=3, num_tasks=4, hidden_dim=16, ptsl_dim=6)
    x = torch.randn(8, 40, requires_grad=True)
    with task_grouped():
        y = net(x, grouped_task_ids(8, 4))
    y.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_each_torch_and_python_build_has_its_own_directory(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    directory = native.build_directory()
    assert directory.parent == tmp_path
    assert directory.name.startswith(native.NAME)
    assert torch.__version__.split("+")[0] in directory.name
    assert f"py{sys.version_info.major}{sys.version_info.minor}" in directory.name


def test_a_killed_builds_lock_is_removed_and_a_live_one_kept(tmp_path, caplog):
    lock = tmp_path / "lock"
    lock.touch()
    native._clear_stale_lock(tmp_path)  # a build in progress: waited on, as torch does
    assert lock.exists()
    old = time.time() - native.STALE_LOCK_SECONDS - 60
    os.utime(lock, (old, old))
    with caplog.at_level(logging.WARNING, logger=native.__name__):
        native._clear_stale_lock(tmp_path)
    assert not lock.exists() and "did not finish" in caplog.text
    native._clear_stale_lock(tmp_path)  # no lock: nothing to do


def test_a_bad_environment_value_is_a_clear_error(monkeypatch):
    monkeypatch.setenv(native.ENV_VAR, "maybe")
    with pytest.raises(ValueError, match="PTSL_TORCHRL_NATIVE must be one of"):
        native._enabled_by_environment()
    for value, enabled in [("0", False), ("OFF", False), (" yes ", True), ("", True)]:
        monkeypatch.setenv(native.ENV_VAR, value)
        assert native._enabled_by_environment() is enabled
