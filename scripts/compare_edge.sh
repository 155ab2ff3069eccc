#!/usr/bin/env bash
# Same-budget comparisons that chose the edge preset's backbone and the default loss (docs/RESULTS.md):
# each run trains for MINUTES of wall clock on online-rendered benchmark crops with one schedule,
# validating on 300 crops of data/synth's train split (held out: online training never reads
# it), and the table prints each run's best validation ADD(-S) 0.1d. Nothing reads the test split.
set -euo pipefail
cd "$(dirname "$0")/.."
P=.venv/bin/poselectr
MINUTES=${MINUTES:-8}
OUT=${OUT:-runs/compare}
[ -f data/synth/synth_info.json ] || $P synth --preset benchmark --train-images 400 --test-images 800 --out data/synth --workers 2
COMMON=(--data data/synth --online 6400 --epochs 100 --steps-per-epoch 200 --lr 5e-4 --lr-decay 0.85
        --patience 0 --workers 1 --threads 2 --val-limit 300 --time-budget "$MINUTES" --no-progress)
run() {  # name, flags...
  local name=$1; shift
  [ -f "$OUT/$name/metrics.jsonl" ] || $P train "${COMMON[@]}" --out "$OUT/$name" "$@"
}
run lite0-pm --backbone efficientnet_lite0 --no-bf16 --loss pm
run lite0-paper --backbone efficientnet_lite0 --no-bf16 --loss paper
run resnet18-pm --backbone resnet18 --loss pm
.venv/bin/python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
print("| run | epochs | crops seen | crops/s | best val ADD(-S) 0.1d [%] | rot err med [deg] | trans err med [mm] |")
print("|---|---:|---:|---:|---:|---:|---:|")
for d in sorted(Path(sys.argv[1]).iterdir()):
    h = [json.loads(l) for l in (d / "metrics.jsonl").read_text().splitlines()]
    b = max(h, key=lambda e: e["val_add_or_adds"])
    seen = sum(e["crops_per_s"] * e["train_time_s"] for e in h)
    rate = seen / sum(e["train_time_s"] for e in h)
    print(f"| {d.name} | {len(h)} | {seen:,.0f} | {rate:.0f} | {b['val_add_or_adds']:.1f} | "
          f"{b['val_rot_err_deg']:.1f} | {b['val_trans_err_mm']:.1f} |")
PY
