"""The CPU kernels pinned to AVX2 before torch loads, and what a run records of its machine."""

from __future__ import annotations

import subprocess
import sys

import pytest

from synloc_exp.machine import MODE_VARIABLE, PINNED, cpu_flags, machine_tags, pin_cpu_kernels


def test_pin_sets_every_knob_and_keeps_the_users_values():
    env = {"MKL_CBWR": "COMPATIBLE"}
    values = pin_cpu_kernels(env)
    assert env["ATEN_CPU_CAPABILITY"] == "avx2" and env["ONEDNN_MAX_CPU_ISA"] == "AVX2"
    assert env["MKL_CBWR"] == "COMPATIBLE"  # the user's value wins
    assert values == {name: env[name] for name in PINNED}


def test_native_mode_sets_nothing_and_a_bad_mode_is_named():
    env = {MODE_VARIABLE: "native"}
    assert pin_cpu_kernels(env) == dict.fromkeys(PINNED, "")
    assert set(env) == {MODE_VARIABLE}
    with pytest.raises(ValueError, match=rf"{MODE_VARIABLE}: expected one of .*got 'avx512'"):
        pin_cpu_kernels({MODE_VARIABLE: "avx512"})


# numpy's dispatch targets above AVX2 (numpy 2.4's names; X86_V4 implies AVX512_SKX).
NUMPY_ABOVE_AVX2 = ("X86_V4", "AVX512_SKX", "AVX512_ICL", "AVX512_SPR")


def _kernels_after_entry_point(extra_env: dict[str, str]) -> tuple[str, bool]:
    """torch's capability and whether numpy dispatches to AVX-512, in a child that imports the entry point."""
    import os

    env = {k: v for k, v in os.environ.items() if k not in PINNED and k != MODE_VARIABLE} | extra_env
    code = (
        "import synloc_exp.__main__, torch; from numpy._core._multiarray_umath import __cpu_features__ as f; "
        f"print(torch.backends.cpu.get_cpu_capability(), any(f.get(n) for n in {NUMPY_ABOVE_AVX2!r}))"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    capability, numpy_avx512 = out.split()
    return capability, numpy_avx512 == "True"


@pytest.mark.skipif("avx2" not in cpu_flags(), reason="the CPU has no AVX2")
def test_the_entry_point_pins_torch_and_numpy_to_avx2_before_they_load():
    assert _kernels_after_entry_point({}) == ("AVX2", False)
    capability, numpy_avx512 = _kernels_after_entry_point({MODE_VARIABLE: "native"})
    assert capability == machine_tags()["machine.cpu_capability"]  # this test process runs unpinned
    assert numpy_avx512 == ("avx512f" in cpu_flags() and "avx512bw" in cpu_flags())


def test_machine_tags_name_the_cpu_and_the_kernels():
    tags = machine_tags()
    assert tags["machine.cpu_kernels"].count("=") == len(PINNED)
    assert tags["machine.cpu_avx512"] in ("true", "false")
    assert int(tags["machine.cores"]) >= 1 and tags["machine.gpu"]


def test_the_cpu_kernels_are_part_of_every_stage_key(monkeypatch):
    """Another oneDNN setting gives another training, detection and localization stage (same config)."""
    from synloc_exp.orchestration import specs
    from synloc_exp.orchestration.config import compose

    cfg = compose(["+experiment=A1", "scale=smoke"])
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    before = specs.model_spec(cfg, "pose", {"train": "f", "val": "g"})
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE")
    after = specs.model_spec(cfg, "pose", {"train": "f", "val": "g"})
    assert before["cpu_kernels"]["onednn_max_isa"] == "AVX2" and after["cpu_kernels"]["onednn_max_isa"] == "AVX512_CORE"
    assert {k: v for k, v in before.items() if k != "cpu_kernels"} == {
        k: v for k, v in after.items() if k != "cpu_kernels"
    }
