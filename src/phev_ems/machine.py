"""What a result was computed on: the CPU's vector instruction set, JAX and XLA's flags.

XLA compiles for the CPU it runs on, so the same code and the same JAX give the same numbers to
the bit on CPUs of one kind, but not across kinds. Measured (JAX 0.10.2, 2 cores): on an AMD
EPYC with AVX-512, DP on 3xWLTC from SOC0 0.8 costs 17.339423 CNY, on the AVX2 machines that
wrote docs/results until stop 27 17.339480; a training, chaotic, ends elsewhere (the compare
run's PDQN-TD3 gaps to DP moved by 0.1-0.7 points). ``XLA_FLAGS=--xla_cpu_max_isa=AVX2`` on the AVX-512
machine gives the AVX2 machines' DP and baselines to the bit, but not their trainings, at about
half the training speed (README, "Same numbers"). So results record these facts
(:func:`describe`), and no cap is set.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

VECTOR_ISAS = (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"), ("sse4_2", "SSE4.2"),
               ("asimd", "NEON"))
"""``/proc/cpuinfo`` flag and name of each vector instruction set, widest first."""


def cpu_vector_isa(cpuinfo: str | None = None) -> str:
    """The widest vector instruction set of this CPU by ``/proc/cpuinfo`` (``AVX-512``,
    ``AVX2``, ...), or ``unknown`` where there is no such file (macOS, Windows)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return "unknown"
    flags = set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            flags = set(value.split())
            break
    return next((name for flag, name in VECTOR_ISAS if flag in flags), "unknown")


def describe() -> dict:
    """``machine`` (``x86_64``, ``arm64``), ``cpu_vector_isa``, ``jax`` (its version) and
    ``xla_flags`` (``$XLA_FLAGS``, "" when unset): what decides a result's last bits besides
    the code and its inputs."""
    import jax

    return dict(machine=platform.machine(), cpu_vector_isa=cpu_vector_isa(),
                jax=jax.__version__, xla_flags=os.environ.get("XLA_FLAGS", ""))
