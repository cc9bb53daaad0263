"""The online step's path (``models.fast_path``): compiled when it can be, bfloat16 only where it is native,
the choice said in one line, and a default compile that fails falls back to eager."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_models import TINY_PREDNET

import models
from models.compiled import CompiledStepper, CompileFailed
from models.fast_path import cache_dir, choose_path, cpu_isa, native_bf16, onednn_cap, use_cache_dir
from pipelines.predict import OnlinePredictor


def test_an_avx2_cap_means_no_native_bf16_and_is_named(monkeypatch) -> None:
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert not native_bf16("cpu")
    assert cpu_isa().endswith("oneDNN capped at AVX2")
    path = choose_path("cpu", compile=False, precision="auto")
    assert not path.bf16 and path.line() == f"path: cpu ({cpu_isa()}), eager, float32"


def test_onednn_spelling_no_cap_is_no_cap(monkeypatch) -> None:
    """oneDNN 3 spells "no cap" DEFAULT (ALL before): neither is named as a cap."""
    for spelling in ("DEFAULT", "all"):
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", spelling)
        assert "capped" not in cpu_isa() and onednn_cap() == ""
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "avx512_core_fp16")
    assert onednn_cap() == "AVX512_CORE_FP16" and cpu_isa().endswith("oneDNN capped at AVX512_CORE_FP16")


def test_asked_for_bf16_runs_and_says_when_it_will_be_slower(monkeypatch) -> None:
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    path = choose_path("cpu", compile=False, precision="bf16")
    assert (
        path.bf16
        and "bfloat16 is emulated on this cpu (no AMX or AVX512-BF16): slower than fp32" in path.line()
    )
    assert not choose_path("cpu", compile=False, precision="fp32").bf16
    with pytest.raises(ValueError, match="precision must be one of auto, fp32, bf16, got 'fp16'"):
        choose_path("cpu", precision="fp16")


def test_auto_bf16_follows_the_hardware() -> None:
    assert choose_path("cpu", compile=False).bf16 == native_bf16("cpu")


def test_the_default_compiles_with_a_compiler_and_runs_eager_without(monkeypatch) -> None:
    monkeypatch.setenv("CXX", "g++")
    monkeypatch.setattr("models.compiled.shutil.which", lambda name: f"/usr/bin/{name}")
    found = choose_path("cpu")
    assert found.compiled and found.auto_compile and found.notes == ()
    monkeypatch.setattr("models.compiled.shutil.which", lambda name: None)
    missing = choose_path("cpu")
    assert not missing.compiled and not missing.auto_compile
    assert "eager: compiling for the CPU needs a C++ compiler: CXX=g++ is not on PATH" in missing.line()
    forced = choose_path("cpu", compile=True)  # the caller refuses it at warm-up, naming the compiler
    assert forced.compiled and not forced.auto_compile and forced.notes == ()


def test_compiled_graphs_are_kept_in_the_users_cache_folder(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "gridgen" / "inductor"
    assert use_cache_dir().is_dir()
    import os

    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "xdg" / "gridgen" / "inductor")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine"


def test_a_default_compile_that_fails_falls_back_to_eager_and_says_why(monkeypatch) -> None:
    """Only the default falls back: an explicit --compile that fails is the user's error (test_stream)."""
    torch.manual_seed(0)
    model = models.build("prednet", **TINY_PREDNET)

    def broken(self, like, horizon):
        raise CompileFailed("compiling the step failed: an Inductor error")

    monkeypatch.setattr(CompiledStepper, "warm_up", broken)
    monkeypatch.setattr("models.compiled.shutil.which", lambda name: f"/usr/bin/{name}")
    monkeypatch.delenv("CXX", raising=False)
    path = choose_path("cpu", precision="fp32")
    assert path.compiled and path.auto_compile
    predictor = OnlinePredictor(model, "prednet", 2, path=path)
    predictor.warm_up(64)
    assert not isinstance(predictor.stepper, CompiledStepper) and not predictor.path.compiled
    assert "eager: compiling the step failed: an Inductor error" in predictor.path.line()
    grids = predictor(np.zeros((2, 64, 64), np.uint8))
    assert grids.shape == (2, 2, 64, 64)
    explicit = OnlinePredictor(model, "prednet", 2, path=choose_path("cpu", compile=True, precision="fp32"))
    with pytest.raises(Exception, match="--compile: model prednet: compiling the step failed"):
        explicit.warm_up(64)
