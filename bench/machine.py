"""The machine a benchmark runs on: CPU model, flags and clock, library versions, and its
int8 MAC/s peaks: theoretical ones from the flags and the clock, and measured ones from a tiny
C probe (peak_probe.c, shipped beside this module) compiled at run time when a C compiler is
present."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def machine_info(threads: int) -> dict:
    import platform
    import subprocess

    flags: list[str] = []
    model = ""
    mhz = []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "flags" and not flags:
                flags = value.split()
            elif key == "model name" and not model:
                model = value.strip()
            elif key == "cpu MHz":
                mhz.append(float(value))
    except (OSError, ValueError):
        pass
    max_mhz = None
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("CPU max MHz:"):
                max_mhz = float(line.split(":", 1)[1])
    except (OSError, ValueError, subprocess.SubprocessError):
        pass
    wanted = ("avx2", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "avx512_bf16",
              "amx_tile", "amx_int8", "amx_bf16")
    versions = {"python": platform.python_version()}
    for mod in ("torch", "onnxruntime", "onnx", "numpy", "opencv-python-headless", "openvino"):
        versions[mod] = _version_of(mod)
    return {
        "cpu": {"model": model, "logical_cpus": os.cpu_count() or 1,
                "flags": [f for f in wanted if f in flags],
                "cpuinfo_mhz": max(mhz) if mhz else None, "lscpu_max_mhz": max_mhz,
                "hypervisor": "hypervisor" in flags},
        "platform": platform.platform(),
        "versions": versions,
        "threads_max": threads,
        "load_average": list(os.getloadavg()),
    }


def _version_of(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def peak_probe_source() -> str:
    """The C source of the int8 peak probe: peak_probe.c, shipped as package data beside this
    module."""
    from importlib import resources

    return resources.files("bench").joinpath("peak_probe.c").read_text()


def compiled_peak_probe(work: Path, machine: dict, threads: int) -> dict:
    """Measure the clock and the VNNI/AMX int8 MAC rate per core with a tiny C loop.

    For n = 1 and `threads`: n copies run at once (one per core), so the totals include
    whatever the cores share. Needs a C compiler (`cc`); without one, returns why not.
    """
    import shutil
    import subprocess

    flags = set(machine["cpu"]["flags"])
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not cc:
        return {"skipped": "no C compiler (cc) found"}
    if "avx512_vnni" in flags:
        defs = ["-DVEC=__m512i", "-DSET1=_mm512_set1_epi8", "-DZERO=_mm512_setzero_si512()",
                "-DDPBUSD=_mm512_dpbusd_epi32", "-DADD=_mm512_add_epi32", "-DLANES_MACS=64"]
        isa, kind = ["-mavx512f", "-mavx512vnni"], "AVX-512 VNNI VPDPBUSD zmm"
    elif "avx_vnni" in flags:
        defs = ["-DVEC=__m256i", "-DSET1=_mm256_set1_epi8", "-DZERO=_mm256_setzero_si256()",
                "-DDPBUSD=_mm256_dpbusd_avx_epi32", "-DADD=_mm256_add_epi32", "-DLANES_MACS=32"]
        isa, kind = ["-mavx2", "-mavxvnni"], "AVX-VNNI VPDPBUSD ymm"
    else:
        return {"skipped": "no VNNI on this CPU (no avx512_vnni / avx_vnni flag)"}
    if "amx_int8" in flags:
        defs.append("-DWITH_AMX")
        isa += ["-mamx-tile", "-mamx-int8"]
    work.mkdir(parents=True, exist_ok=True)
    src, exe = work / "peak_probe.c", work / "peak_probe"
    src.write_text(peak_probe_source())
    build = subprocess.run([cc, "-O2", *isa, *defs, "-o", str(exe), str(src)],
                           capture_output=True, text=True)
    if build.returncode != 0:
        return {"skipped": f"{cc} could not build the probe: {build.stderr.strip()[-300:]}"}
    results = {}
    for n in sorted({1, threads}):
        procs = [subprocess.Popen([str(exe), "20000000", "5"], stdout=subprocess.PIPE, text=True)
                 for _ in range(n)]
        outs = [json.loads(p.communicate(timeout=300)[0]) for p in procs]
        r = {"copies": n, "clock_ghz": max(o["clock_ghz"] for o in outs),
             "vnni_gmacs_total": sum(o["vnni_gmacs"] for o in outs),
             "amx_gmacs_total": sum(o["amx_gmacs"] for o in outs) if outs[0]["amx_gmacs"] > 0 else None}
        r["vnni_macs_per_cycle_per_core"] = r["vnni_gmacs_total"] / n / r["clock_ghz"]
        if r["amx_gmacs_total"]:
            r["amx_macs_per_cycle_per_core"] = r["amx_gmacs_total"] / n / r["clock_ghz"]
        results[str(n)] = r
    return {"instruction": kind, "amx": "amx_int8" in flags, "by_copies": results,
            "note": "best of 5 repetitions per copy; copies run at once, one per core"}


def int8_peaks(machine: dict, probe: dict, cores: int) -> dict:
    """Theoretical int8 MAC/s peaks of `cores` cores, with where each number comes from."""
    flags = set(machine["cpu"]["flags"])
    comp = probe.get("compiled") if isinstance(probe, dict) else None
    measured = None
    if comp and "by_copies" in comp:
        measured = comp["by_copies"].get(str(cores))
    cpu = machine["cpu"]
    clocks = [r["clock_ghz"] for r in (comp or {}).get("by_copies", {}).values()]
    if clocks:
        ghz, clock_src = max(clocks), "measured: dependent imul chain in the probe (best repetition)"
    elif cpu.get("lscpu_max_mhz"):
        ghz, clock_src = cpu["lscpu_max_mhz"] / 1e3, "lscpu CPU max MHz"
    elif cpu.get("cpuinfo_mhz"):
        ghz, clock_src = cpu["cpuinfo_mhz"] / 1e3, "/proc/cpuinfo cpu MHz (nominal; turbo may be higher)"
    else:
        ghz, clock_src = None, "unknown"
    if "avx512_vnni" in flags:
        per_cycle, isa = 128, ("AVX-512 VNNI: VPDPBUSD zmm = 16 lanes x 4 u8*s8 = 64 MACs, on 2 "
                               "ports (p0+p5: Xeon Scalable with 2 FMA units; 1-FMA SKUs have 64)")
    elif "avx_vnni" in flags:
        per_cycle, isa = 64, "AVX-VNNI: VPDPBUSD ymm = 32 MACs, 2 ports"
    elif "avx512bw" in flags:
        # the same two-step sum as AVX2's, on 64-byte registers (Skylake/Cascade Lake-SP class)
        per_cycle, isa = 64, ("AVX-512BW, no VNNI: VPMADDUBSW + VPMADDWD zmm = 64 MACs per 2 "
                              "multiply-port slots, 2 ports (p0+p5: Xeon Scalable with 2 FMA units; "
                              "1-FMA SKUs have 32); u8s8 can saturate in the int16 step")
    elif "avx2" in flags:
        per_cycle, isa = 32, ("AVX2, no VNNI: VPMADDUBSW + VPMADDWD = 32 MACs per 2 multiply-port "
                              "slots, 2 ports; u8s8 can saturate in the int16 step")
    else:
        per_cycle, isa = None, "no AVX2: no int8 SIMD peak assumed"
    out: dict[str, Any] = {"cores": cores, "clock_ghz": ghz, "clock_source": clock_src,
                           "vnni": None, "amx": None, "measured": None}
    if per_cycle and ghz:
        out["vnni"] = {"macs_per_cycle_per_core": per_cycle, "source": isa,
                       "gmacs": per_cycle * cores * ghz, "gops": 2 * per_cycle * cores * ghz}
    if "amx_int8" in flags and ghz:
        out["amx"] = {"macs_per_cycle_per_core": 1024,
                      "source": "AMX TDPBUSD: 16x16x64 = 16384 MACs per 16 cycles per core",
                      "gmacs": 1024 * cores * ghz, "gops": 2 * 1024 * cores * ghz}
    if measured:
        out["measured"] = {"vnni_gmacs": measured["vnni_gmacs_total"],
                           "amx_gmacs": measured.get("amx_gmacs_total"),
                           "vnni_macs_per_cycle_per_core": measured["vnni_macs_per_cycle_per_core"],
                           "source": "probe: " + comp["instruction"] + f", {cores} copies at once"}
        v = out["vnni"]
        if v and out["measured"]["vnni_gmacs"] > v["gmacs"]:
            # a peak below what ran is no peak: the core issues more VNNI per cycle than the ISA
            # table assumes, or clocks higher under vector load than the imul chain saw (AMD Zen 5,
            # Dec 25: 191-193 MACs/cycle/core against the 128 assumed)
            m = out["measured"]["vnni_gmacs"]
            out["vnni"] = {"macs_per_cycle_per_core": m / (cores * ghz), "gmacs": m, "gops": 2 * m,
                           "source": f"the probe's measured rate, above the {v['gops']:.0f} GOPS assumed "
                                     f"({v['source']})"}
    return out
