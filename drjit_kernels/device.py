"""The name of the device a backend runs on (GPU model or CPU model), for result files
and for finding tuning results."""

from __future__ import annotations

import platform
import subprocess


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def gpu_name() -> str:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=20)
        names = [x.strip() for x in out.stdout.splitlines() if x.strip()]
        if names:
            return names[0]
    except (OSError, subprocess.SubprocessError):
        pass
    return "unknown NVIDIA GPU"


def device_name(variant: str) -> str:
    if variant.startswith("cuda"):
        return gpu_name()
    import os
    return f"{cpu_name()} ({os.cpu_count()} threads)"
