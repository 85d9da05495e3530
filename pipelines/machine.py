"""Where a run ran: the CPU, written beside every wall time (the machine kinds differ up to ~3x in speed).

lscpu's model name alone does not tell the kinds apart: two machines both named "AMD EPYC" have differed
~1.15-1.25x in this project's training step (0.24-0.26 against 0.33 s median; one without AVX-512, one of CPU
family 26 with it), so the family, the model number and whether AVX-512 is there are written beside the name."""
from __future__ import annotations

import platform
from pathlib import Path


def first_processor(cpuinfo: str) -> dict[str, str]:
    """The fields of `/proc/cpuinfo`'s first processor block."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            if fields:
                break                      # the first processor's block is enough
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


def describe_cpu(cpuinfo: str) -> str:
    """`/proc/cpuinfo`'s first processor as "NAME (family F, model M, AVX-512|no AVX-512)"."""
    fields = first_processor(cpuinfo)
    name = fields.get("model name")
    if not name:
        return ""
    extra = [f"family {fields['cpu family']}"] if "cpu family" in fields else []
    extra += [f"model {fields['model']}"] if "model" in fields else []
    if "flags" in fields:
        extra.append("AVX-512" if "avx512f" in fields["flags"].split() else "no AVX-512")
    return f"{name} ({', '.join(extra)})" if extra else name


def cpu_bf16_support(cpuinfo: str | None = None) -> bool:
    """Whether the CPU has bfloat16 dot-product instructions (AVX512_BF16 or AMX-BF16) for `cpu_bf16` training."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
    flags = first_processor(cpuinfo).get("flags", "").split()
    return "avx512_bf16" in flags or "amx_bf16" in flags


def cpu_model() -> str:
    try:
        described = describe_cpu(Path("/proc/cpuinfo").read_text())
    except OSError:
        described = ""
    return described or platform.processor()
