# Sourced by the training benchmarks (reproduce_tables.sh, paper_schedule.sh,
# train_collection.sh) after they set DATA, RUNS and T: the default benchmark simulated where it
# is missing, and `train BACKEND NAME [ARGS...]`, resumable — a finished checkpoint
# (RUNS/NAME/config.json) is kept, an unfinished training continues from its last finished
# epoch; the log goes to RUNS/NAME.log.
mkdir -p "$RUNS"
[ -f "$DATA/dataset.json" ] || $T simulate --preset default --out "$DATA" --seed 0

train() {  # backend, out name, extra arguments
  local backend=$1 out=$2; shift 2
  if [ ! -f "$RUNS/$out/config.json" ]; then
    $T train --backend "$backend" "$DATA" --out "$RUNS/$out" "$@" 2>&1 | tee -a "$RUNS/$out.log"
  fi
}
