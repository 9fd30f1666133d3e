#!/usr/bin/env bash
# One GPU-machine call of `stars-gs benchmark --stage gpu` for one carried scene: every method trains
# at the same time on the one GPU (the steps are launch-bound, so sharing the card raises
# throughput), then the cells (train.json, logs, depth view archives) are packed into $OUT for
# `--stage mesh` at home.
#
#   bash benchmarks/device_benchmark.sh CARRIED_DIR PRESET:SEED ITERATIONS REGION_ITERATIONS REFINE_ITERATIONS [METHODS]
#
# At most JOBS (default 4) trainings share the card at once: more only add context switching.
# A METHOD+export.OPTION=VALUE variant (e.g. stars-gs+export.median_threshold=0.7) trains nothing: it
# renders its base cell's model again, after all trainings; it packs as a cell of its own (views only).
# REGION_PARALLEL (default: one per GPU) is the benchmark's --region-parallel: 4 trains a 2x2 partition's regions side by side.
# MAX_GAUSSIANS (default none) is the benchmark's --max-gaussians: every model's and region's budget
# (a variant stars-gs+max_gaussians=N keeps its own, e.g. the single model at 4N).
# DOWNSCALE (default 1) is the benchmark's --downscale: 2 packs 4x smaller view archives, but meshes
# from half-resolution depth rank methods differently (benchmarks/RESULTS.md); give the mesh stage the same value.
#
# CARRIED_DIR holds PRESET_SEED/{images,gt/meta.json} and sparse.tar.xz (the COLMAP model, packed
# to fit the carry limit); for a real scene give NAME=PATH as the spec (CARRIED_DIR is then unused; a PATH with images*/ and
# sparse.tar.xz instead of sparse/ is unpacked to /tmp/hbench/scenes/NAME). The scene lands in /tmp/hbench/scenes/PRESET_SEED, the same path as at home,
# so the cells' recorded paths stay valid there. BUDGET_S (default 420) is the deadline of all trainings, so
# the packing at the end always runs inside the call's limit; a cell cut off is reported as failed.
#
# Packing: one file per cell, NAME__METHOD.tar.xz; a file over SPLIT_BYTES (default 15 MiB: the return
# limit drops any file over 16 MiB) is split into NAME__METHOD.tar.xz.part00, .part01, ... At home,
# `python benchmarks/offline.py unpack FILES_DIR /tmp/hbench` joins the parts and unpacks every file.
#   bash benchmarks/device_benchmark.sh --pack ROOT NAME METHODS   only packs the cells under ROOT into $OUT
set -u

# pack_cells ROOT NAME METHODS: the logs and each cell of METHODS into $OUT, within the return limits
# (8 files, 62 MiB in all); a cell that does not fit is left on the machine, with a line saying so.
# The cells are compressed side by side (one xz each: a cell's stream is too short for xz's own threads),
# then kept in the order of METHODS while the limits allow. DEPTH_STEP (metres, default: as exported,
# 5 mm) re-quantizes the views' depth first: 0.01 packs a 480x360 cell in ~8.9 MiB instead of ~9.7.
pack_cells() {
  local root=$1 name=$2 methods=$3 split_bytes=${SPLIT_BYTES:-$((15 * 1024 * 1024))}
  cd "$root" || return 1
  python3 - ${DEPTH_STEP:-none} cells/$name/*/views <<'PY'
import sys
from stars_gs_ns.export.view_archive import repack_for_transport
step = None if sys.argv[1] == "none" else float(sys.argv[1])
for d in sys.argv[2:]:
    repack_for_transport(d, step)
PY
  tar -c logs | xz -T0 -6 > "$OUT/${name}__logs.tar.xz"
  local total files=1 m f size parts
  for m in ${methods//,/ }; do
    [ -f "cells/$name/$m/train.json" ] || continue
    f="$OUT/${name}__$(echo "$m" | tr -c 'A-Za-z0-9._\n-' '_').tar.xz"
    tar -c cells/$name/$m/train.json cells/$name/$m/views cells/$name/$m/run/run.json \
      cells/$name/$m/run/regions/*/done.json 2>/dev/null | xz -T1 --delta=dist=2 --lzma2=preset=6 > "$f" &
  done
  wait
  total=$(stat -c %s "$OUT/${name}__logs.tar.xz")
  for m in ${methods//,/ }; do
    f="$OUT/${name}__$(echo "$m" | tr -c 'A-Za-z0-9._\n-' '_').tar.xz"
    [ -f "$f" ] || continue
    size=$(stat -c %s "$f")
    parts=$(( (size + split_bytes - 1) / split_bytes ))
    if [ $((total + size)) -gt $((62 * 1024 * 1024)) ] || [ $((files + parts)) -gt 8 ]; then
      echo "  $m: $((size / 1048576)) MiB packed ($parts file(s)), over the return limits: left on the machine"; rm -f "$f"
      continue
    fi
    if [ "$parts" -gt 1 ]; then
      split -b "$split_bytes" -d -a 2 "$f" "$f.part" && rm -f "$f" || return 1
      echo "  $m: $((size / 1048576)) MiB packed, split into $parts parts"
    fi
    total=$((total + size)) files=$((files + parts))
  done
}

if [ "${1:-}" = "--pack" ]; then
  pack_cells "$2" "$3" "$4"
  exit $?
fi

carried=$1 spec=$2 iters=$3 region_iters=$4 refine=$5
# region methods first: they take longest
methods=${6:-full,grid,density,no-refine,splatfacto,stars-gs,no-neighbourhood,depth-normal,no-surface,uniform-surface}
root=${ROOT:-/tmp/hbench}  # ROOT: elsewhere for tests; the cells record their paths under it
mkdir -p "$root/scenes" "$root/logs"
if [[ $spec == *=* ]]; then  # a real scene, NAME=PATH (e.g. caliterra=.bench/device_data/caliterra): used in place
  name=${spec%%=*} path=${spec#*=}
  if [ -f "$path/sparse.tar.xz" ] && [ ! -d "$path/sparse" ]; then  # model packed to fit the carry limit
    [ -d "$root/scenes/$name/sparse" ] || { mkdir -p "$root/scenes/$name" && cp -r "$path"/images* "$root/scenes/$name/" \
      && tar -xJf "$path/sparse.tar.xz" -C "$root/scenes/$name"; } || exit 1
    spec=$name=$root/scenes/$name
  fi
else
  name=${spec/:/_}
  if [ ! -d "$root/scenes/$name/sparse" ]; then
    cp -r "$carried/$name" "$root/scenes/" && tar -xJf "$carried/sparse.tar.xz" -C "$root/scenes/$name" || exit 1
  fi
fi
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv,noheader -l 5 > "$root/logs/gpu_$name.csv" &
smi=$!
t0=$(date +%s)
# Trainings first, side by side; then the export variants (METHOD+export.OPTION=VALUE: views of an
# already trained model, rendered again), so none trains its base model a second time beside it.
for phase in trainings exports; do
  if [ $phase = trainings ]; then sel='/+export\./d'; else sel='/+export\./!d'; fi
  echo "${methods//,/ }" | tr ' ' '\n' | sed "$sel" | OMP_NUM_THREADS=2 xargs -r -P "${JOBS:-4}" -I{} sh -c \
    "left=\$(( $t0 + ${BUDGET_S:-420} - \$(date +%s) )); [ \$left -gt 30 ] || exit 0; timeout \$left python3 -m stars_gs_ns.cli benchmark --stage gpu --scenes $spec --methods {} --out $root \
     --iterations $iters --region-iterations $region_iters --refine-iterations $refine --downscale ${DOWNSCALE:-1} ${REGION_PARALLEL:+--region-parallel $REGION_PARALLEL} ${MAX_GAUSSIANS:+--max-gaussians $MAX_GAUSSIANS} > $root/logs/${name}__{}.txt 2>&1"
  [ $phase = trainings ] && echo "$name: trainings done in $(( $(date +%s) - t0 )) s"
done
kill $smi
echo "$name: all methods in $(( $(date +%s) - t0 )) s"
for m in ${methods//,/ }; do
  if [ -f "$root/cells/$name/$m/train.json" ]; then
    python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(f\"  {r['method']:<17} train {r['train_s']:7.1f} s  PSNR {r['psnr']:.2f}  #G {r['gaussians']:>8}  peak {r['peak_gpu_gib']} GiB\" + (f\"  (views of {r['trained_in']}: {r['export_s']} s)\" if 'export' in r else ''))" \
      "$root/cells/$name/$m/train.json"
  else
    echo "  $m FAILED: tail of its log"; tail -5 "$root/logs/${name}__$m.txt"
  fi
done
# One file (or its parts) per cell, in the order of METHODS, while the return limits allow.
pack_cells "$root" "$name" "$methods" || exit 1
ls -la "$OUT"
