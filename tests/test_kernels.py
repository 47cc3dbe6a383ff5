"""The numeric kernels are pinned so replays give the same bytes on every x86-64 machine."""

import os
import subprocess
import sys

import pytest

from pickassist._kernels import NUMPY_AVX512_TARGETS, cpu_flags, pin_kernels

AVX2 = {"avx2", "fma", "sse2"}


def test_haswell_is_pinned_on_an_avx2_machine():
    env = {}
    chosen = pin_kernels(env, flags=AVX2 | {"avx512f"})
    assert env["OPENBLAS_CORETYPE"] == "Haswell" and chosen["OPENBLAS_CORETYPE"] == "Haswell"
    assert env["NPY_DISABLE_CPU_FEATURES"] == NUMPY_AVX512_TARGETS


def test_opencv_avx512_is_off_only_where_the_cpu_has_it():
    skx = {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"}
    env = {}
    pin_kernels(env, flags=AVX2 | skx | {"avx512_vnni"})
    assert env["OPENCV_CPU_DISABLE"] == "AVX512F,AVX512-SKX,AVX512-CLX"
    env = {}
    pin_kernels(env, flags=AVX2 | {"avx512f"})
    assert env["OPENCV_CPU_DISABLE"] == "AVX512F"
    env = {}
    pin_kernels(env, flags=AVX2)  # naming a feature the CPU lacks makes OpenCV warn
    assert "OPENCV_CPU_DISABLE" not in env


def test_no_forced_kernel_where_the_cpu_lacks_avx2():
    # A forced kernel is not checked by OpenBLAS: Haswell on a pre-AVX2 CPU would stop
    # the process with an illegal instruction.
    env = {}
    pin_kernels(env, flags={"sse2", "avx"})
    assert "OPENBLAS_CORETYPE" not in env


def test_a_users_setting_wins():
    env = {"OPENBLAS_CORETYPE": "Zen", "NPY_DISABLE_CPU_FEATURES": "", "OPENCV_CPU_DISABLE": ""}
    assert pin_kernels(env, flags=AVX2 | {"avx512f"}) == {}
    assert env == {"OPENBLAS_CORETYPE": "Zen", "NPY_DISABLE_CPU_FEATURES": "", "OPENCV_CPU_DISABLE": ""}


def test_missing_cpuinfo_means_no_flags(tmp_path):
    assert cpu_flags(str(tmp_path / "nope")) == set()


@pytest.mark.skipif(not {"avx2", "fma"} <= cpu_flags(), reason="needs an AVX2 + FMA CPU")
def test_a_process_importing_pickassist_runs_the_haswell_kernels():
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES")}
    code = ("import os, pickassist, numpy, threadpoolctl; print(os.environ['OPENBLAS_CORETYPE']); "
            "print(sorted({i['architecture'] for i in threadpoolctl.threadpool_info() "
            "if i['internal_api'] == 'openblas'}))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    # The variable is what an AVX-512 machine needs (there OpenBLAS would choose SkylakeX).
    assert out.stdout.split() == ["Haswell", "['Haswell']"], out.stderr


@pytest.mark.skipif(not {"avx2", "fma"} <= cpu_flags(), reason="needs an AVX2 + FMA CPU")
def test_this_test_process_runs_the_pinned_kernels():
    # On an AVX-512 machine this catches a plugin importing numpy before pickassist pinned it.
    import threadpoolctl

    kernels = {i["architecture"] for i in threadpoolctl.threadpool_info() if i["internal_api"] == "openblas"}
    assert kernels == {"Haswell"} or os.environ.get("OPENBLAS_CORETYPE", "Haswell") != "Haswell"
