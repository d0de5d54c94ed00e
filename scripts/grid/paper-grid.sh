#!/usr/bin/env bash
# The paper's grid (configs/experiments/paper-table2.toml, paper-fig9-dt.toml,
# paper-fig8-drqv2.toml and paper-fig8-qtopt.toml) on one machine, as background workers that commit each cell's
# record as it finishes and resume from checkpoints after a stop.
#
#   scripts/grid/paper-grid.sh setup [--learned]  # freeze the release binary, make the datasets
#                                                 # (--learned: this kind's own, by online runs)
#   scripts/grid/paper-grid.sh start [WORKERS]    # WORKERS (default 2) workers, one core each
#   scripts/grid/paper-grid.sh status             # workers, running cells, records, usable data
#   scripts/grid/paper-grid.sh stop
#   scripts/grid/paper-grid.sh collection-record COMMIT  # the record setup --learned writes
#
# Run from anywhere; it works in the repository root. State (the frozen binary, its commit,
# the workers' logs) is in $GRID_DIR (default /var/tmp/grasplab-grid), outside the checkout,
# so a rebuild of the working tree does not change what the workers run.
#
# Which cells run where. The learned-policy datasets (replay, drqv2) come out of an online
# DrQ-v2 run whose float rounding depends on the CPU's vector instructions, so each kind of
# CPU collects its own (docs/results.md, the datasets); the behaviour-policy ones (random,
# expert, mixed) are byte-identical on every kind. Each record names its dataset manifest's
# CRC-32 and `experiment run` refuses data that differ from the records it reads. So each
# stage runs with `--datasets` set to the plan's datasets that are under data32/ here with
# the data its records name (usable_datasets). `setup` makes the behaviour-policy datasets
# and remakes the learned-policy ones Table 2's records name from their committed action
# logs (from_logs: a log is each trajectory's episode key and actions, from which the
# simulator re-simulates the dataset bit for bit on any kind). `setup --learned` also runs
# the two online DrQ-v2 runs and collects this kind's own learned-policy datasets, and
# commits their action logs (log_learned). The stages follow the collection data32/ holds:
# on the AVX-512 one, Table 2's and Figure 9's data, the learned-policy cells run first;
# Figure 8 is run into the records folder of that collection: results/paper-fig8-drqv2
# (AVX2) or results/paper-fig8-drqv2-x86_64-avx512.
#
# A worker is `experiment run --order seed --shard K/WORKERS` over each plan in turn, at
# nice 19 with RAYON_NUM_THREADS=1; it reads the frozen commit before each plan
# (GRASPLAB_COMMIT), so replacing $GRID_DIR/grasplab and $GRID_DIR/commit (copy, then mv)
# reaches a worker at its next plan, or at once after `stop` + `start` (a cell resumes from
# its last checkpoint, every 1,000 iterations).
set -euo pipefail
SELF="$(cd "$(dirname "$0")" && pwd)/$(basename "$0")"
cd "$(dirname "$SELF")/../.."
GRID_DIR=${GRID_DIR:-/var/tmp/grasplab-grid}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-/var/tmp/grasplab-target}
DATA=data32

die() {
  echo "paper-grid: $*" >&2
  exit 1
}

# The kind of CPU, as the collections are named.
cpu_kind() {
  if grep -qw avx512f /proc/cpuinfo; then echo x86_64-avx512; else echo x86_64-avx2; fi
}

# The learned-policy datasets, whose actions follow the CPU that trained their policy.
LEARNED="single_replay single_drqv2 multi_replay multi_drqv2"

# The records folder of this CPU kind's collection of the datasets (results/datasets32 is
# the AVX2 one).
kind_folder() {
  if [ "$(cpu_kind)" = x86_64-avx512 ]; then echo results/datasets32-x86_64-avx512; else echo results/datasets32; fi
}

# CRC-32 of a file, as the records write it.
crc_of() {
  python3 -c 'import sys, zlib; print("%08x" % zlib.crc32(open(sys.argv[1], "rb").read()))' "$1"
}

# The manifest CRC-32 a dataset record (results/datasets32*/<name>.json) names.
recorded_crc() {
  python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["manifest_crc32"])' "$1"
}

# Which kind's collection of the learned-policy datasets data32/ holds: the kind whose
# record of single_replay names its manifest's CRC-32, else this CPU's kind. A collection
# rebuilt from another kind's action logs is that kind's collection.
collection() {
  local m=$DATA/single_replay/manifest.json crc
  if [ -f "$m" ]; then
    crc=$(crc_of "$m")
    if [ "$crc" = "$(recorded_crc results/datasets32-x86_64-avx512/single_replay.json)" ]; then
      echo x86_64-avx512
      return
    elif [ "$crc" = "$(recorded_crc results/datasets32/single_replay.json)" ]; then
      echo x86_64-avx2
      return
    fi
  fi
  cpu_kind
}

# The plan's dataset names (comma-separated) that a stage can train on here: the directory
# the plan names holds a manifest, and its CRC-32 is the one every record of that dataset in
# the given records folders names (a dataset without records yet is usable). A learned-policy
# dataset of another CPU kind's collection is left out, so it neither trains a cell against
# the wrong data nor stops the stage (`experiment run` refuses data that differ from the
# records it reads).
usable_datasets() {
  python3 - "$@" <<'PY'
import glob, json, os, re, sys, zlib
plan, refs = sys.argv[1], sys.argv[2:]
text = open(plan).read()
table = re.search(r"^\[datasets\]\n(.*?)(?=^\[|\Z)", text, re.S | re.M).group(1)
out = []
for name, d in re.findall(r'^([a-z_0-9]+)\s*=\s*"([^"]+)"', table, re.M):
    m = os.path.join(d, "manifest.json")
    if not os.path.isfile(m):
        continue
    crc = "%08x" % zlib.crc32(open(m, "rb").read())
    recorded = {
        json.load(open(r))["dataset_manifest_crc32"]
        for ref in refs
        for r in glob.glob(os.path.join(ref, "*", name, "*", "record.json"))
    }
    if recorded <= {crc}:
        out.append(name)
    else:
        print(f"paper-grid: {plan}: {name} left out: its data here ({crc}) are not the records' "
              f"({', '.join(sorted(recorded))}, in {' '.join(refs)})", file=sys.stderr)
print(",".join(out))
PY
}

# Each stage, in the order a worker runs it: plan file, out folder, records folder, the
# records folders whose data it must train on (its own, and for Figure 9 Table 2's, since its
# DT cells stand beside Table 2's QT-Opt cells), and which of the plan's datasets it runs
# (`learned`: the learned-policy ones, replay and drqv2; `all`). Figure 8 is run into the
# records folder of this CPU kind's collection. Each kind runs first the cells only it can
# run. On AVX2 machines that is QT-Opt(PSO)+Regular at Figure 8's length on Figure 8's
# collection (paper-fig8-qtopt.toml; on an AVX-512 machine Table 2's own cells give that
# comparison); on AVX-512 machines, Table 2's and Figure 9's learned-policy cells. The random
# datasets' cells run on any kind, so they come after.
stages() {
  local t2 f9 f8 f8_filter=all
  t2="configs/experiments/paper-table2.toml exp/paper-table2 results/paper-table2 results/paper-table2"
  f9="configs/experiments/paper-fig9-dt.toml exp/paper-fig9-dt results/paper-fig9-dt results/paper-fig9-dt,results/paper-table2"
  if [ "$(collection)" = x86_64-avx512 ]; then
    echo "$t2 learned"
    echo "$f9 learned"
    f8=paper-fig8-drqv2-x86_64-avx512
    # the random datasets are byte-identical on both kinds, so results/paper-fig8-drqv2's
    # random cells already compare the same data (docs/results.md, Figure 8)
    f8_filter=learned
  else
    echo "configs/experiments/paper-fig8-qtopt.toml exp/paper-fig8-qtopt results/paper-fig8-qtopt results/paper-fig8-qtopt,results/paper-fig8-drqv2 all"
    f8=paper-fig8-drqv2
  fi
  echo "$t2 all"
  echo "$f9 all"
  echo "configs/experiments/paper-fig8-drqv2.toml exp/$f8 results/$f8 results/$f8 $f8_filter"
}

# The comma-separated dataset names of $1 that stage filter $2 keeps.
select_datasets() {
  if [ "$2" = learned ]; then
    tr ',' '\n' <<< "$1" | grep -E '_(replay|drqv2)$' | paste -sd, - || true
  else
    echo "$1"
  fi
}

setup() {
  local learned=0
  [ "${1:-}" = "--learned" ] && learned=1
  if [ -n "$(git status --porcelain -- src shaders Cargo.toml Cargo.lock)" ]; then
    die "the working tree's code differs from its commit; a record names the commit, so commit first"
  fi
  # Rebuild the crate whatever its fingerprint says: a target folder shared with another
  # checkout at another path (a CI clone) can hold that checkout's build, which cargo then
  # takes as fresh here when its sources are newer than ours, and the frozen binary would
  # not be the commit it is labelled with.
  touch src/lib.rs src/main.rs
  cargo build --release --bin grasplab
  mkdir -p "$GRID_DIR"
  cp "$CARGO_TARGET_DIR/release/grasplab" "$GRID_DIR/grasplab.tmp"
  mv "$GRID_DIR/grasplab.tmp" "$GRID_DIR/grasplab"
  git rev-parse HEAD > "$GRID_DIR/commit.tmp"
  mv "$GRID_DIR/commit.tmp" "$GRID_DIR/commit"
  local bin=$GRID_DIR/grasplab
  local extra=()
  if [ $learned = 1 ]; then
    # the commands of paper-table2.toml's header
    for scene in single multi; do
      local iters=7000
      [ $scene = multi ] && iters=7500
      if [ ! -f runs/drq_$scene/summary.json ]; then
        "$bin" --device cpu --config configs/drqv2_online.toml drqv2 train --scene $scene \
          --iterations $iters --out runs/drq_$scene --resume
      fi
    done
    extra=(--drqv2-single runs/drq_single --drqv2-multi runs/drq_multi)
  fi
  "$bin" --device cpu dataset make-all --out $DATA --resolution 32 --action-frame gripper "${extra[@]}"
  if [ $learned = 1 ]; then
    log_learned "$bin"
    collection_record "$(cat "$GRID_DIR/commit")"
  fi
  from_logs "$bin"
  # each dataset's manifest CRC-32 against the recorded collections (results/datasets32*)
  python3 - "$DATA" <<'PY'
import glob, json, os, sys, zlib
known = {}
for f in glob.glob("results/datasets32*/*.json"):
    known.setdefault(json.load(open(f))["manifest_crc32"], []).append(f)
for m in sorted(glob.glob(os.path.join(sys.argv[1], "*", "manifest.json"))):
    crc = "%08x" % zlib.crc32(open(m, "rb").read())
    print(f"{os.path.dirname(m)}: manifest CRC-32 {crc}, as in {', '.join(known.get(crc, ['no recorded collection']))}")
PY
  echo "paper-grid: binary of $(cat "$GRID_DIR/commit") in $GRID_DIR; CPU kind $(cpu_kind)"
}

# The action logs (`dataset log-actions`) of this kind's learned-policy datasets, next to
# their records in kind_folder, committed: with them any machine remakes the datasets
# (from_logs). Only data whose manifest is the kind's record is logged.
log_learned() {
  local bin=$1 folder name logs=()
  folder=$(kind_folder)
  for name in $LEARNED; do
    [ -f "$DATA/$name/manifest.json" ] && [ -f "$folder/$name.json" ] || continue
    if [ "$(crc_of "$DATA/$name/manifest.json")" != "$(recorded_crc "$folder/$name.json")" ]; then
      echo "paper-grid: $DATA/$name is not the data of $folder/$name.json; not logged" >&2
      continue
    fi
    [ -f "$folder/$name.actions.safetensors" ] && continue
    "$bin" dataset log-actions "$DATA/$name" --out "$folder/$name.actions.safetensors"
    logs+=("$folder/$name.actions.safetensors")
  done
  if [ ${#logs[@]} -gt 0 ]; then
    git add -- "${logs[@]}"
    # a log is a function of its dataset: one committed before is the same file
    git diff --cached --quiet -- "${logs[@]}" ||
      git commit -q -m "results: the action logs of the $(cpu_kind) collection's learned-policy datasets, from which dataset rebuild remakes them on any machine" -- "${logs[@]}"
  fi
}

# What `setup --learned` made on this machine, as a record committed under
# results/collections/: the machine (model, family and model numbers, kind), the commit of
# the binary, each online DrQ-v2 run's config CRC-32, summary and evaluation points, and each
# learned-policy dataset's manifest CRC-32 beside the one its kind's collection record names
# (kind_folder). A second machine of a kind whose CRC-32s equal the record's shows that the
# kind, not the vendor or the model, fixes the bits (docs/results.md, the datasets).
collection_record() {
  local commit=$1 out
  mkdir -p results/collections
  out=$(python3 - "$commit" "$(cpu_kind)" "$(kind_folder)" "$DATA" $LEARNED <<'PY'
import json, os, re, sys, zlib
commit, kind, folder, data, names = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5:]
info = open("/proc/cpuinfo").read()
field = lambda k: re.search(rf"^{k}\s*: (.*)$", info, re.M).group(1).strip()
crc = lambda p: "%08x" % zlib.crc32(open(p, "rb").read())
host = open("/etc/hostname").read().strip()
machine = {"hostname": host, "cpu": field("model name"), "cpu_family": int(field("cpu family")),
           "cpu_model": int(field("model")), "cpu_kind": kind, "threads": os.cpu_count()}
runs = {}
for r in ("drq_single", "drq_multi"):
    d = os.path.join("runs", r)
    runs[r] = {"config_crc32": crc(os.path.join(d, "config.toml")),
               "summary": json.load(open(os.path.join(d, "summary.json"))),
               "evaluations": [json.loads(l) for l in open(os.path.join(d, "eval_log.jsonl")) if l.strip()]}
datasets = {}
for n in names:
    m, rec = os.path.join(data, n, "manifest.json"), os.path.join(folder, n + ".json")
    datasets[n] = {"manifest_crc32": crc(m) if os.path.isfile(m) else None,
                   "recorded": json.load(open(rec))["manifest_crc32"] if os.path.isfile(rec) else None}
slug = "-".join(w for w in re.split(r"[^a-z0-9]+", f"{kind}-{machine['cpu']}-f{machine['cpu_family']}m{machine['cpu_model']}".lower()) if w)
path = f"results/collections/{slug}.json"
json.dump({"format": "grasplab/collection-record/1", "collection": folder, "commit": commit,
           "machine": machine, "online_runs": runs, "datasets": datasets},
          open(path, "w"), indent=1)
print(path)
PY
)
  git add -- "$out"
  git diff --cached --quiet -- "$out" ||
    git commit -q -m "results: what setup --learned made on a $(cpu_kind) machine ($out): its online runs and its learned-policy datasets' CRC-32s against the collection's records" -- "$out"
  echo "paper-grid: $out"
}

# Each committed action log (results/datasets32*/<name>.actions.safetensors) is rebuilt
# here (`dataset rebuild`, which checks that the bits are the logged ones): into data32/
# where Table 2's records name its data and data32/ holds other data, else into a scratch
# folder, as the check that this machine's simulator computes every logged episode's bits.
from_logs() {
  local bin=$1 log name want need have
  for log in results/datasets32*/*.actions.safetensors; do
    [ -f "$log" ] || continue
    name=$(basename "$log" .actions.safetensors)
    want=$(recorded_crc "$(dirname "$log")/$name.json")
    need=$(python3 - "$name" <<'PY'
import glob, json, sys
print(" ".join(sorted({json.load(open(r))["dataset_manifest_crc32"]
                       for r in glob.glob(f"results/paper-table2/*/{sys.argv[1]}/*/record.json")})))
PY
)
    have=none
    [ -f "$DATA/$name/manifest.json" ] && have=$(crc_of "$DATA/$name/manifest.json")
    if [ "$need" = "$want" ] && [ "$have" != "$want" ]; then
      echo "paper-grid: $DATA/$name ($have) rebuilt from $log ($want, the data of Table 2's records)"
      "$bin" dataset rebuild "$log" --out "$DATA/$name" --force ||
        echo "paper-grid: $log does not rebuild on this $(cpu_kind) machine; $DATA/$name is left as it was, and the stages leave it out" >&2
    elif ! "$bin" dataset rebuild "$log" --out "$GRID_DIR/check/$name" --force; then
      # a finding about the simulator on this CPU, not a reason to stop the grid: the
      # stages train only on data whose manifests their records name
      echo "paper-grid: $log does not rebuild on this $(cpu_kind) machine: its simulator computes other bits" >&2
    fi
    rm -rf "$GRID_DIR/check"
  done
}

worker() {
  local k=$1 n=$2 log=$GRID_DIR/shard$1.log rc
  stages | while read -r plan out rec refs filter; do
    local ds
    # shellcheck disable=SC2086 # refs: comma-separated folders, one argument each
    ds=$(select_datasets "$(usable_datasets "$plan" ${refs//,/ } 2>> "$log")" "$filter")
    if [ -z "$ds" ]; then
      echo "[$(date -u +%FT%TZ)] $plan ($filter): none of its datasets is here with its records' data; skipped" >> "$log"
      continue
    fi
    echo "[$(date -u +%FT%TZ)] $plan --datasets $ds (shard $k/$n, $(cat "$GRID_DIR/commit"))" >> "$log"
    GRASPLAB_COMMIT=$(cat "$GRID_DIR/commit") RAYON_NUM_THREADS=1 nice -n 19 \
      "$GRID_DIR/grasplab" --device cpu experiment run "$plan" --out "$out" --records "$rec" \
      --commit-records --order seed --shard "$k/$n" --datasets "$ds" >> "$log" 2>&1 &&
      rc=0 || rc=$?
    echo "[$(date -u +%FT%TZ)] $plan: exit $rc" >> "$log"
  done
  echo "[$(date -u +%FT%TZ)] worker $k/$n: every stage done" >> "$log"
}

start() {
  local n=${1:-2}
  [ -x "$GRID_DIR/grasplab" ] || die "no frozen binary in $GRID_DIR: run setup first"
  if pgrep -f "$GRID_DIR/grasplab" >/dev/null; then die "workers are running already (status)"; fi
  for ((k = 0; k < n; k++)); do
    nohup setsid "$SELF" worker "$k" "$n" > /dev/null 2>&1 < /dev/null &
  done
  sleep 1
  echo "paper-grid: $n workers; logs $GRID_DIR/shard*.log"
}

status() {
  echo "CPU kind: $(cpu_kind); binary of $(cat "$GRID_DIR/commit" 2>/dev/null || echo none); learned-policy data in $DATA: the $(collection) collection"
  pgrep -af "$GRID_DIR/grasplab" | sed 's/^/  /' || echo "  no worker running"
  for f in "$GRID_DIR"/shard*.log; do
    [ -f "$f" ] || continue
    echo "$f:"
    grep -E '^\[' "$f" | tail -n 2 | sed 's/^/  /'
  done
  for rec in results/paper-table2 results/paper-fig9-dt results/paper-fig8-drqv2 \
    results/paper-fig8-drqv2-x86_64-avx512 results/paper-fig8-qtopt; do
    echo "$rec: $(find "$rec" -name record.json 2>/dev/null | wc -l) records"
  done
  stages | while read -r plan _ _ refs filter; do
    # shellcheck disable=SC2086
    echo "$plan ($filter) trains here on: $(select_datasets "$(usable_datasets "$plan" ${refs//,/ } 2>/dev/null)" "$filter")"
    # shellcheck disable=SC2086
    usable_datasets "$plan" ${refs//,/ } 2>&1 >/dev/null | sed "s|^paper-grid: $plan: |  |"
  done
}

stop() {
  pkill -f "paper-grid.sh worker" || true
  pkill -f "$GRID_DIR/grasplab" || true
}

case "${1:-}" in
  setup) shift; setup "$@" ;;
  start) shift; start "$@" ;;
  worker) shift; worker "$@" ;;
  status) status ;;
  collection-record)
    # the commit of the binary that made runs/drq_* and data32/: $GRID_DIR/commit names the
    # binary frozen now, which a later setup may have replaced, and the runs do not say
    [ $# -ge 2 ] || die "collection-record needs the commit of the binary that made the runs and data (setup froze it)"
    collection_record "$2" ;;
  stop) stop ;;
  *) sed -n '2,11p' "$SELF"; exit 2 ;;
esac
