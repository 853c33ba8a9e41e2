"""The machine a run happens on: the processor (model and vector extensions) and the CPUs this
process may use. Benchmarks record :func:`processor_info`; ``fwuav pipeline`` defaults its worker
count to :func:`available_cpus`."""
from __future__ import annotations

import os
import platform
from typing import Any

__all__ = ["processor_info", "available_cpus"]

#: The vector extensions worth recording (the flags in ``/proc/cpuinfo`` that start with these).
_VECTOR_FLAG_PREFIXES = ("sse", "ssse", "avx", "fma", "amx", "f16c", "neon", "asimd", "sve")


def processor_info() -> dict[str, Any]:
    """The processor model and its vector extensions (SSE/AVX/AVX-512/FMA/AMX flags on x86, NEON/SVE
    on ARM), read from ``/proc/cpuinfo`` on Linux; ``platform.processor()`` and no flags elsewhere.
    Every benchmark records it (``fwuav bench`` adds it to the JSON), since the same code runs 3-4x
    slower on a processor without AVX-512 and with a smaller cache."""
    model, flags = platform.processor() or None, []
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if key in ("model name", "cpu model", "hardware") and model in (None, "", platform.machine()):
                    model = value.strip()
                elif key in ("flags", "features") and not flags:
                    flags = value.split()
                if key == "" and model and flags:  # end of the first processor's block
                    break
    except OSError:
        pass
    vector = sorted({f for f in flags if f.startswith(_VECTOR_FLAG_PREFIXES)})
    return {"model": model, "vector_extensions": vector}


def available_cpus() -> int:
    """The CPUs this process may run on: its affinity set on Linux (a container or ``taskset`` may
    allow fewer than the machine has), else ``os.cpu_count()``; at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)
