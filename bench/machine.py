"""Machine and device facts recorded beside every benchmark result."""

from __future__ import annotations

import datetime
import os
import platform


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info(device=None) -> dict:
    import numpy
    import pyopencl

    info = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "host_cpu": cpu_model(),
        "host_cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "pyopencl": pyopencl.VERSION_TEXT,
    }
    if device is not None:
        info.update(
            device=device.name.strip(),
            device_platform=device.platform.name.strip(),
            device_driver=device.driver_version,
            device_compute_units=device.max_compute_units,
            device_memory_mb=device.global_mem_size // 2**20,
        )
    return info


def load_average() -> list[float]:
    """The host's 1-, 5- and 15-minute load averages: other work on a shared host slows wall
    times, so a result records them ([] where the system has none)."""
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else []


def slug(text: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-")[:40]


def benchmark_arguments(doc: str, name: str, argv=None, *, repeats: int | None = 5, options=()):
    """``--device``, ``--repeats`` (``repeats`` its default; None leaves it out) and ``--out`` (the
    result folder, bench/results by default) of a benchmark whose result is ``<name>-<device>.json``,
    then the benchmark's own ``options``: ``(flag, add_argument keywords)`` pairs. ``doc`` is the
    help's description."""
    import argparse
    from pathlib import Path

    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", help="an OpenCL device spec (as for render's device=)")
    if repeats is not None:
        parser.add_argument("--repeats", type=int, default=repeats, help=f"timed repetitions (default {repeats})")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"),
                        help=f"folder of the result, {name}-<device>.json (default bench/results)")
    for flag, settings in options:
        parser.add_argument(flag, **settings)
    return parser.parse_args(argv)


def write_result(out_dir, name: str, record: dict):
    """Write ``record`` as ``out_dir/name.json`` atomically; returns the path."""
    import json
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, path)
    return path


TRANSFER_STAGES = ("read back",)


def kernel_ms(per_stage: dict) -> float:
    """Device time of a view: its kernels' durations, without the read-back copies
    (reported as a stage of their own), as in every table since the first."""
    return sum(v for k, v in per_stage.items() if k not in TRANSFER_STAGES)
