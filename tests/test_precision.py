"""Precision that fits the device: each answer of the capability check, forced by mocks (any CPU)."""

from __future__ import annotations

from contextlib import contextmanager
from unittest import mock

import pytest
import torch

from robot_dift.precision import native_bf16, resolve_precision


@contextmanager
def cpu_with(avx512_bf16: bool = False, amx: bool = False, capability: str = "AVX2"):
    with (
        mock.patch("torch.cpu._is_avx512_bf16_supported", return_value=avx512_bf16),
        mock.patch("torch.cpu._is_amx_tile_supported", return_value=amx),
        mock.patch("torch.backends.cpu.get_cpu_capability", return_value=capability),
    ):
        yield


@contextmanager
def cuda_with(bf16: bool):
    with (
        mock.patch("torch.cuda.is_available", return_value=True),
        mock.patch("torch.cuda.is_bf16_supported", return_value=bf16),
    ):
        yield


@pytest.mark.parametrize(
    ("avx512_bf16", "amx", "expected"),
    [(False, False, "fp32"), (True, False, "bf16"), (False, True, "bf16"), (True, True, "bf16")],
)
def test_auto_on_a_cpu_is_bf16_only_where_native(avx512_bf16, amx, expected):
    with cpu_with(avx512_bf16, amx, "AVX512" if avx512_bf16 else "AVX2"):
        p = resolve_precision("auto", "cpu", prefer="bf16")
        assert native_bf16("cpu") == (expected == "bf16")
    assert (p.resolved, p.emulated, p.device) == (expected, False, "cpu")
    assert ("natively" in p.reason) == (expected == "bf16")
    assert p.dtype == {"fp32": torch.float32, "bf16": torch.bfloat16}[expected]


def test_auto_follows_the_preference_and_cuda_support():
    with cpu_with(amx=True):
        assert resolve_precision("auto", "cpu", prefer="fp32").resolved == "fp32"  # preference wins
        assert resolve_precision("auto", "cpu", prefer="no").accelerate == "no"  # accelerate's spelling
    with cuda_with(bf16=True):
        assert resolve_precision("auto", "cuda", prefer="bf16").resolved == "bf16"
        assert resolve_precision("auto", "cuda", prefer="fp32").resolved == "fp32"
    with cuda_with(bf16=False):
        assert resolve_precision("auto", "cuda", prefer="bf16").resolved == "fp32"


def test_explicit_bf16_is_honoured_but_marked_emulated_without_native_support():
    with cpu_with(capability="AVX2"):
        p = resolve_precision("bf16", "cpu")
        record = p.as_dict()
    assert (p.resolved, p.emulated) == ("bf16", True)
    assert "emulated" in p.reason and "AVX2" in p.reason
    assert (
        record["cpu_capability"] == "AVX2" and record["native_bf16"] is False and record["emulated"] is True
    )
    with cpu_with(amx=True, capability="AMX"):
        assert resolve_precision("bf16", "cpu").emulated is False


def test_bad_values_fail_naming_the_value():
    with pytest.raises(ValueError, match=r"precision='fp8'; allowed: auto, fp32, bf16, fp16"):
        resolve_precision("fp8")
    with pytest.raises(ValueError, match="'fp16' needs a CUDA device"):
        resolve_precision("fp16", "cpu")


def test_the_stand_ins_and_training_resolve_to_fp32_on_a_cpu_without_native_bf16(tmp_path):
    from robot_dift.presets import resolve_train
    from robot_dift.teacher.diffusion import TeacherConfig, unet_precision, vae_precision
    from robot_dift.train.stages import train_precision

    teacher = TeacherConfig()  # the quickstart's and the grid's teacher: precision fields left at default
    paper = resolve_train(
        "stage1", "paper", data=("droid/",), out=str(tmp_path), encoder_source=str(tmp_path)
    )
    with cpu_with(capability="AVX2"), mock.patch("torch.cuda.is_available", return_value=False):
        assert vae_precision(teacher).resolved == "fp32"  # was bf16 autocast by default: 37x slower here
        assert unet_precision(teacher).resolved == "fp32"
        assert train_precision(paper).accelerate == "no"
    with cpu_with(amx=True, capability="AMX"), mock.patch("torch.cuda.is_available", return_value=False):
        assert vae_precision(teacher).resolved == "bf16"  # its preference where bf16 is native
        assert unet_precision(teacher).resolved == "fp32"  # fp32 was faster at its width everywhere
        assert train_precision(paper).accelerate == "bf16"
    with cuda_with(bf16=True):
        assert train_precision(paper).accelerate == "bf16"  # the paper's recipe on a GPU


def test_inference_auto_depends_on_the_component():
    from robot_dift.constants import EVAL_PREFERS, SERVE_PREFERS
    from robot_dift.policy.inference import resolve_dtype

    with cpu_with(amx=True, capability="AMX"):
        assert resolve_dtype("auto", "cpu", prefer=SERVE_PREFERS) == torch.bfloat16  # serving: fastest
        assert resolve_dtype("auto", "cpu", prefer=EVAL_PREFERS) == torch.float32  # eval: as trained
    with cpu_with():
        assert resolve_dtype("auto", "cpu", prefer=SERVE_PREFERS) == torch.float32
    with pytest.raises(ValueError, match="dtype='int8'; allowed: auto, fp32, bf16, fp16"):
        resolve_dtype("int8", "cpu")
