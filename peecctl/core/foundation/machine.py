"""Which kind of CPU this is, as far as learning speed goes (docs/performance.md).

The project's timings differ about 2x between CPU kinds (bf16 LSTMs run where AVX-512 with bf16
or AMX is there, fp32 elsewhere), so a measured rate is kept per kind and compared only within
one: ``avx512-bf16`` (avx512_bf16 or amx_bf16), ``avx512`` (AVX-512 without bf16), ``avx2``,
``other``; ``unknown`` where the flags cannot be read (no ``/proc/cpuinfo``).
"""

from __future__ import annotations

from pathlib import Path

KINDS = ("avx512-bf16", "avx512", "avx2", "other", "unknown")
CPUINFO = Path("/proc/cpuinfo")


def kind_of_flags(flags: set[str]) -> str:
    """The kind of a CPU with these ``/proc/cpuinfo`` flags."""
    if flags & {"avx512_bf16", "amx_bf16"}:
        return "avx512-bf16"
    if "avx512f" in flags:
        return "avx512"
    if "avx2" in flags:
        return "avx2"
    return "other"


def cpu_kind(cpuinfo: Path = CPUINFO) -> str:
    """This machine's kind (:data:`KINDS`), from the first ``flags`` line of ``/proc/cpuinfo``."""
    try:
        text = cpuinfo.read_text(errors="replace")
    except OSError:
        return "unknown"
    for line in text.splitlines():
        if line.startswith("flags"):
            return kind_of_flags(set(line.partition(":")[2].split()))
    return "unknown"
