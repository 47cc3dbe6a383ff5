"""PickAssist: proactive robot assistance with Environment-adaptive Interaction ProMPs.

Implements Qian et al., "Environment-adaptive learning from demonstration for proactive
assistance in human-robot collaborative tasks", as a library (``primitives``, ``phase``,
``demos``, ``evaluation``) and as Zenoh services (``bus``, ``services/``).
"""

import os as _os

from pickassist._kernels import pin_kernels as _pin_kernels

# The primitives work on matrices of a few hundred rows, where a multi-threaded BLAS
# only spins: measured on the 2-core target machine under load, one EIProMP forecast
# took 44 ms with OpenBLAS' default threads and 1.4 ms with one thread (a 120x120
# matmul: 734 us against 97 us).  Set before numpy loads; a user's explicit setting wins.
# If numpy is already loaded (a script imported it first), threadpoolctl limits the
# running BLAS instead.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
# Same bytes on every x86-64 machine (DESIGN §3, the replay regression): OpenBLAS
# (DYNAMIC_ARCH) and numpy choose SIMD kernels by CPU, and the kernels round differently
# in the last bit.  A recording made where OpenBLAS chose its SkylakeX kernels replayed
# 1e-16 apart on an AVX2-only machine (Haswell kernels); forcing SkylakeX there reproduced
# it, until a later call died of an illegal instruction (exit 132).  Haswell (AVX2 + FMA) is the newest kernel AVX2 and AVX-512 machines
# share, so it is pinned where the CPU has it; numpy's and OpenCV's AVX-512 dispatch is
# off to match (the tracker replay runs OpenCV's colour and morphology kernels).
_pin_kernels(_os.environ)
if "numpy" in __import__("sys").modules and _os.environ["OPENBLAS_NUM_THREADS"] == "1":
    from threadpoolctl import threadpool_limits as _limits

    _limits(limits=1, user_api="blas")

__version__ = "0.1.0"
