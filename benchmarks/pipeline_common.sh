# Shared by benchmarks/*_pipeline.sh (sourced): a stage's time stamp, committing only named paths, and collecting a
# dataset once (a marker in $BUILD makes a rerun skip it). Needs BUILD, WP and COMMIT set by the caller.
stage() { echo "[$(date -u +%H:%M:%S)] $*"; }
commit_paths() {  # commit only the named paths; retry while another commit holds the index
  [ "$COMMIT" = 1 ] || return 0
  local msg=$1; shift
  git add -- "$@"
  for _ in 1 2 3 4 5; do git commit -q -m "$msg" -- "$@" && return 0; sleep 5; done
}
collect() {  # name episodes seed [more]
  local name=$1 n=$2 seed=$3; shift 3
  if [ ! -f "$BUILD/$name.done" ]; then
    stage "collect $name"
    $WP collect --suite tabletop --episodes "$n" --out "$BUILD/$name" --seed "$seed" --kick 0.5 --workers 2 \
      --no-progress "$@"
    touch "$BUILD/$name.done"
  fi
}
demo_and_fight() {  # DEMO [fair_fight.py flags...]: `make demo`'s run into DEMO, then the fair fight's arms beside it
  local demo=$1; shift
  if [ ! -f "$demo.done" ]; then
    stage "demo"
    /usr/bin/time -v $WP demo --recipe default --out "$demo" 2> "$BUILD/demo.time"
    touch "$demo.done"
  fi
  if [ ! -f "$demo.fair.done" ]; then
    stage "fair fight"
    .venv/bin/python benchmarks/fair_fight.py --demo "$demo" --wam-data "$BUILD" "$@"
    touch "$demo.fair.done"
  fi
}
recipe_train() {  # PRESET DATA OUT SEED PRIORS WAM [flags...]: `worldpilot train` as `make demo` trains (needs PY, WP)
  # the demo's recipe through experiments/recipe.train_command (its steps, batch, lr, lead weight, one thread, the
  # policy's shipped encoder, a save every tenth of the steps); PRIORS and WAM empty for an unsteered preset; the
  # flags appended as given
  local argv
  mapfile -t argv < <($PY - "$@" <<'PYEOF'
import sys
from worldpilot.experiments.demo import preset_for
from worldpilot.experiments.recipe import PRETRAINED, train_command
preset, data, out, seed, priors, wam, *more = sys.argv[1:]
r = preset_for("tabletop", "default")
print("\n".join(train_command(r, preset, data, out, int(seed), priors=priors or None, wam=wam or None,
                              encoder=PRETRAINED / "tabletop_encoder",
                              more=["--save-every", str(max(50, r.policy_steps // 10)), *more])))
PYEOF
)
  [ ${#argv[@]} -gt 0 ] || { echo "recipe_train: no command for $*" >&2; return 2; }
  $WP "${argv[@]}"
}
