"""Numeric kernel pinning, applied by ``pickassist/__init__`` before numpy loads.

No numpy here: this module runs before it is imported.
"""

from __future__ import annotations

from importlib import metadata

# numpy >= 2.4 names its x86 dispatch targets by microarchitecture level; X86_V4 is
# AVX-512 (Skylake-X), ICL and SPR the later AVX-512 sets.
NUMPY_AVX512_TARGETS = "X86_V4 AVX512_ICL AVX512_SPR"
OPENBLAS_KERNEL = "Haswell"


def cpu_flags(cpuinfo: str = "/proc/cpuinfo") -> set[str]:
    """The first CPU's feature flags (empty where /proc/cpuinfo is missing: not Linux x86)."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _numpy_at_least(major: int, minor: int) -> bool:
    try:
        parts = metadata.version("numpy").split(".")
        return (int(parts[0]), int(parts[1])) >= (major, minor)
    except (metadata.PackageNotFoundError, ValueError, IndexError):
        return False


def opencv_avx512_features(flags: set[str]) -> list[str]:
    """OpenCV's names of the AVX-512 features and dispatch groups this CPU has (the
    tracker's colour and morphology kernels dispatch to AVX512-SKX and -CLX).  Only
    those: OpenCV warns on stderr at every import about naming one the CPU lacks."""
    out = []
    if "avx512f" in flags:
        out.append("AVX512F")
    if {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"} <= flags:
        out.append("AVX512-SKX")
        if "avx512_vnni" in flags:
            out.append("AVX512-CLX")
    return out


def pin_kernels(environ, flags: set[str] | None = None) -> dict[str, str]:
    """Set the kernel choice in ``environ`` unless the user set it; return what was set.

    OpenBLAS, numpy and OpenCV each read their variable when they load.

    OpenBLAS is pinned to its Haswell kernels only where the CPU has AVX2 and FMA (a
    forced kernel is not checked against the CPU: SkylakeX was accepted on an AVX2-only
    machine, where an AVX-512 instruction would stop the process).
    """
    flags = cpu_flags() if flags is None else flags
    chosen: dict[str, str] = {}
    if {"avx2", "fma"} <= flags and "OPENBLAS_CORETYPE" not in environ:
        chosen["OPENBLAS_CORETYPE"] = OPENBLAS_KERNEL
    if flags and "NPY_DISABLE_CPU_FEATURES" not in environ and _numpy_at_least(2, 4):
        chosen["NPY_DISABLE_CPU_FEATURES"] = NUMPY_AVX512_TARGETS
    opencv = opencv_avx512_features(flags)
    if opencv and "OPENCV_CPU_DISABLE" not in environ:
        chosen["OPENCV_CPU_DISABLE"] = ",".join(opencv)
    environ.update(chosen)
    return chosen
