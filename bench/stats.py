"""Statistics of the measurements: latency percentiles and per-round medians, paired ratios
between backends, and the background CPU load (other processes, steal) while a group of
measurement processes ran, with the report's verdict on it (`contention`)."""

from __future__ import annotations

import os
import time
from pathlib import Path


def latency_stats(rounds: list[list[float]]) -> dict:
    """Percentiles [ms] over every run, and the per-round medians the paired ratios use."""
    import numpy as np

    lat = np.concatenate([np.asarray(r, float) for r in rounds if r])
    out = {f"p{q}": float(np.percentile(lat, q)) for q in (10, 50, 90, 99)}
    out.update(mean=float(lat.mean()), min=float(lat.min()), runs=int(lat.size),
               round_medians=[float(np.median(r)) for r in rounds if r])
    return out


def paired_ratio(a: dict, b: dict) -> float | None:
    """Median over rounds of a's round median / b's round median (same round index)."""
    import numpy as np

    n = min(len(a["round_medians"]), len(b["round_medians"]))
    if n == 0:
        return None
    return float(np.median([a["round_medians"][i] / b["round_medians"][i] for i in range(n)]))


def cpu_snapshot(pids: list[int]) -> dict:
    """Machine-wide busy and steal CPU time (/proc/stat) and that of our processes [s]."""
    tick = os.sysconf("SC_CLK_TCK")
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return {}
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
    steal = fields[7] if len(fields) > 7 else 0
    ours = 0
    for pid in [os.getpid(), *pids]:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            after = stat[stat.rindex(")") + 2:].split()
            ours += int(after[11]) + int(after[12])  # utime, stime
        except (OSError, ValueError, IndexError):
            pass
    return {"t": time.monotonic(), "busy": (sum(fields[:7]) - idle) / tick, "steal": steal / tick,
            "ours": ours / tick}


def background_load(a: dict, b: dict) -> dict | None:
    """Share of the machine's CPUs that other processes (and, as steal, other virtual machines)
    used while we measured: a contended measurement says so instead of passing as clean."""
    if not a or not b or b["t"] <= a["t"]:
        return None
    capacity = (b["t"] - a["t"]) * (os.cpu_count() or 1)
    other = (b["busy"] - a["busy"]) - (b["ours"] - a["ours"])
    return {"other_processes": max(other, 0.0) / capacity, "steal": (b["steal"] - a["steal"]) / capacity,
            "seconds": b["t"] - a["t"]}


CONTENDED = 0.10  # other processes' share of the CPUs above which a measurement is flagged


def contention(report: dict) -> dict:
    """The worst background CPU share seen by any measurement group, and whether to distrust."""
    loads = [r.get("background_cpu") for r in report["backends"] + report["e2e"]]
    sc = report.get("scaling") or {}
    loads += [r.get("background_cpu") for k in ("input_size", "order") for r in sc.get(k, [])]
    loads += [r.get("background_cpu") for r in (sc.get("nodes") or {}).get("rows", [])]
    loads = [x for x in loads if x]
    worst = max((x["other_processes"] for x in loads), default=None)
    steal = max((x["steal"] for x in loads), default=None)
    return {"max_other_processes": worst, "max_steal": steal, "threshold": CONTENDED,
            "contended": bool(worst is not None and (worst > CONTENDED or (steal or 0) > CONTENDED))}
