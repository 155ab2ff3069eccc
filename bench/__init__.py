"""`poselectr bench`: latency, throughput, size, memory, accuracy and efficiency per backend.

Everything is measured in one run on the machine it runs on, and comparisons are ratios
against PyTorch eager fp32 from that same run: the machines this project runs on are shared and
noisy, so absolute numbers from different runs are not comparable; ratios from one run are.

How it measures. Every backend configuration (backend x threads x batch, each end-to-end
pipeline, each scaling point) runs in its own fresh process
(``python -m bench.workers --serve``), which loads the model and then answers
"time N runs" requests over a pipe. So that a burst of background load on a shared machine hits
every backend alike instead of whichever happened to be running, the parent interleaves them:
`--rounds` rounds, each giving every live process one burst of runs in a rotating order, with a
pause between bursts for any spinning thread pool to go to sleep. Percentiles are over all
runs; the ratios are paired: the median over rounds of (this backend's round median / the
baseline's round median). The processes wait on the pipe, idle, while another one runs. Peak RSS
is VmHWM read inside the process (not wait4's ru_maxrss, which also counts the parent's pages
carried between fork and exec), so it belongs to that one configuration. The runtime backends
import only numpy, opencv and onnxruntime (or openvino), as on a device.

What is reported (bench.json has every field, bench.md the tables):

* backends: PyTorch eager fp32 (the baseline), ONNX Runtime fp32 and int8 through the runtime's
  `PoseSession`, and, where the ``openvino`` package is installed, OpenVINO fp32, int8 (the
  same QDQ file) and bf16 (the fp32 file with a bf16 inference hint, on CPUs with AMX/AVX-512
  BF16); per (backend, threads, batch): latency p50/p90/p99/mean/min, throughput, file size,
  peak RSS, ADD(-S) 0.1d with `--data`, ratios vs PyTorch and vs ORT fp32;
* end to end: the runtime pipeline on synthetic 640x480 frames with one box (undistortion,
  crop, normalization, inference, SO(3) projection and translation decoding), time per stage,
  on ONNX Runtime, and on OpenVINO int8 and bf16 (tracked) when openvino-int8 or openvino-bf16
  is among the backends;
* efficiency: executed int8 MACs (from ORT's optimized graph, so quantized ops that ORT left in
  float are not counted as int8) x 2 / p50 latency against the CPU's int8 peaks: VNNI and AMX
  from the CPU flags and clock, the same measured by a tiny VPDPBUSD/TDPBUSD loop when a C
  compiler is present, and what ORT's own int8 GEMM reaches on a 1024^3 product;
* scaling: latency against input size, graph nodes N (the dense (K+1)N x N Legendre product)
  and polynomial order K, on random-weight models of the checkpoint's shape.

Where it lives (this package sits on top of runtime, poselectr and export and may import them
all; none of them imports it; heavy libraries are imported inside functions):

* commands/bench.py: the command line (HELP, add_arguments, run);
* runner.py: `Bench`, one run: models, every table, bench.json and bench.md;
* workers.py: the measurement processes, both ends of their protocol (`Worker`, `interleave`,
  the child's `serve_main`);
* setups.py: what a measurement process loads and times, per kind of spec (`SETUPS`);
* backends.py: the backend names, their specs, model files, availability and predictors;
* inputs.py: runtime metadata of a checkpoint, random crops, the held-out evaluation set;
* stats.py: latency percentiles, paired ratios, background CPU load;
* machine.py and peak_probe.c: the CPU, the versions and the int8 peaks;
* macs.py: MAC counts and the int8 efficiency table;
* report.py: the targets, the markdown report and the JSON encoder.
"""
