"""The CPU written beside every wall time tells apart machines that share a model name."""
from pipelines.machine import cpu_model, describe_cpu

ZEN5 = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 26
model\t\t: 2
model name\t: AMD EPYC
flags\t\t: fpu sse2 avx2 avx512f avx512bw

processor\t: 1
model name\t: something else
"""


def test_family_model_and_avx512_are_written_beside_the_name():
    assert describe_cpu(ZEN5) == "AMD EPYC (family 26, model 2, AVX-512)"
    older = ZEN5.replace("cpu family\t: 26", "cpu family\t: 25").replace(" avx512f avx512bw", "")
    assert describe_cpu(older) == "AMD EPYC (family 25, model 2, no AVX-512)"


def test_a_cpuinfo_without_a_model_name_falls_back():
    assert describe_cpu("processor\t: 0\nflags\t: fpu\n") == ""
    assert describe_cpu("model name\t: Some CPU\n") == "Some CPU"
    assert isinstance(cpu_model(), str)


def test_bf16_support_reads_the_flags():
    from pipelines.machine import cpu_bf16_support

    assert not cpu_bf16_support(ZEN5)
    assert cpu_bf16_support(ZEN5.replace("avx512bw", "avx512bw avx512_bf16"))
    assert cpu_bf16_support("flags\t: fpu amx_tile amx_bf16\n")
    assert not cpu_bf16_support("")
