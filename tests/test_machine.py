"""What a result records of the machine that computed it (phev_ems.machine)."""

import os

import jax

from phev_ems import machine

AVX512 = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse4_2 avx avx2 fma avx512f avx512bw\n"
AVX2 = "processor\t: 0\nflags\t\t: fpu sse4_1 sse4_2 avx avx2 fma\n"
ARM = "processor\t: 0\nFeatures\t: fp asimd evtstrm aes crc32\n"


def test_cpu_vector_isa_is_the_widest_in_cpuinfo():
    assert machine.cpu_vector_isa(AVX512) == "AVX-512"
    assert machine.cpu_vector_isa(AVX2) == "AVX2"
    assert machine.cpu_vector_isa(ARM) == "NEON"
    assert machine.cpu_vector_isa("processor : 0\n") == "unknown"
    assert machine.cpu_vector_isa() in {name for _, name in machine.VECTOR_ISAS} | {"unknown"}


def test_describe_names_jax_and_xla_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX2")
    d = machine.describe()
    assert d["jax"] == jax.__version__ and d["xla_flags"] == "--xla_cpu_max_isa=AVX2"
    monkeypatch.delenv("XLA_FLAGS")
    assert machine.describe()["xla_flags"] == "" and "XLA_FLAGS" not in os.environ
