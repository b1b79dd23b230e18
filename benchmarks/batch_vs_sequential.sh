#!/usr/bin/env bash
# The same eight runs one at a time (Ray with 1 CPU) and two at a time (2 CPUs), wall times, the
# load average around each, and every run's metrics compared between the two tables.
#   bash benchmarks/batch_vs_sequential.sh [OUT]      (from the repository root)
set -euo pipefail
out=${1:-results/batch/compare}
spec=benchmarks/batch_short.yaml
rm -rf "$out/seq" "$out/par"
for mode in seq par; do
  workers=$([ $mode = seq ] && echo 1 || echo 2)
  echo "$mode (--workers $workers): before: $(uptime)"
  t0=$(date +%s.%N)
  .venv/bin/semslam batch "$spec" --workers "$workers" -o "$out/$mode" --no-progress > "$out.$mode.log" 2>&1 || true
  t1=$(date +%s.%N)
  echo "$mode: wall $(echo "$t1 - $t0" | bc) s; after: $(uptime)"
done
.venv/bin/python - "$out" <<'PY'
import csv, sys
out = sys.argv[1]
read = lambda m: {r["run_id"]: r for r in csv.DictReader(open(f"{out}/{m}/table.csv"))}
seq, par = read("seq"), read("par")
cols = ["status", "frames", "ate_se3_m", "ate_sim3_m", "rpe_trans_m", "rpe_rot_deg", "t_rel_short_percent",
        "lost_frames", "keyframes", "loops_accepted", "objects"]
same = 0
for k in sorted(seq):
    diff = [c for c in cols if seq[k][c] != par.get(k, {}).get(c)]
    same += not diff
    print(f"{k:24s} ATE SE(3) {seq[k]['ate_se3_m'][:8]:>8s} / {par[k]['ate_se3_m'][:8]:>8s}  fps {float(seq[k]['fps']):.2f} / {float(par[k]['fps']):.2f}  "
          + ("same metrics" if not diff else f"DIFFER: {diff}"))
print(f"{same} of {len(seq)} runs with identical metrics (sequential / batch)")
for m, t in (("sequential", seq), ("batch", par)):
    print(f"{m}: sum of run wall times {sum(float(r['wall_s']) for r in t.values()):.1f} s, "
          f"sum of run CPU times {sum(float(r['cpu_s']) for r in t.values()):.1f} s")
PY
