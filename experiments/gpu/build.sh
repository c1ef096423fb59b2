# One GPU job, in stages: the sim bundle (data -> models -> bundle), the imagination probes, the
# base policy's open-loop fit and closed-loop report, the steering tables and the speed
# benchmarks. Each stage has its own time limit and results are re-packed after each stage, so a
# stage that runs out of time costs only itself. Pick stages with STAGES (default: all, in this order):
#
#   STAGES="build probe" T_BUILD=440 bash experiments/gpu/build.sh            # carry .whl
#   STAGES="policy ood" BUNDLE=runs/sim_bundle bash experiments/gpu/build.sh  # carry .whl runs/sim_bundle
#   STAGES="ood" BUNDLE=runs/sim_bundle PRIOR=runs/prior bash experiments/gpu/build.sh  # continue cut tables
#   STAGES="build contrast" BUILD_ARGS="--components value ..." bash experiments/gpu/build.sh  # screen a new critic
#   STAGES="build contrast instruction" CONTRAST_GATE=0 ... # its Table 3 only if the screen beats the shipped critic
#   STAGES="contrast" BUNDLE=runs/s2 CONTRAST_EXTRA="runs/s3" CONTRAST_ENSEMBLE=1 ...  # several critics, one clip set
#   STAGES="ood" BUNDLE=runs/b2 PRIOR=runs/prior REUSE_FROM=runs/b1 bash experiments/gpu/build.sh  # b2 retrains
#     b1's value only: keep PRIOR's (b1's) rows of the methods that read no changed component, rerun the rest
#
# Without "build", BUNDLE names a bundle folder carried to the machine. Everything lands in $OUT:
# results.tar (the results/ files), log.txt, and for "build" the bundle as sim_bundle.tar.part-*
# (15 MB pieces: `cat sim_bundle.tar.part-* | tar -x -C runs`).
# Knobs: T_<STAGE> limits (s), TRIALS / ORACLE_TRIALS / POLICY_TRIALS / PROBE_STATES, TABLE_BATCH
# (closed-loop environments per compiled batch of the tables, default 256; steering_tables.py lowers it
# to keep batch x candidate slots <= --max-lanes 2600, which the H100's memory holds), and gpu_bench.sh's
# (T_SIM, SIM_BATCHES, ...) for the bench stage.
set -o pipefail
. experiments/gpu/setup.sh || exit 1
R=/tmp/results; mkdir -p $R
STAGES=${STAGES:-"build contrast probe fit policy ood instruction proposal latency bench"}
BUNDLE=${BUNDLE:-/tmp/sim_bundle}
pack() { local t="$OUT/results.tar.$BASHPID"; tar -C /tmp -cf "$t" results && mv "$t" "$OUT/results.tar"; }
# also every 30 s: a call cut by the device's own time limit (not a stage's) still returns the rows
# written so far (the table scripts rewrite their files after every method)
( while sleep 30; do pack; done ) & PACKER=$!
trap 'kill $PACKER 2>/dev/null' EXIT
stage() { local limit=$1; shift; echo "== $(date +%T) $*" | tee -a "$OUT/log.txt"
  # progress bars redraw with \r: split them into lines first, so the bar lines are dropped and a
  # message printed while a bar was drawn (e.g. fit's schedule cut) is kept
  timeout "$limit" "$@" 2>&1 | stdbuf -oL tr '\r' '\n' | grep --line-buffered -v -e warp -e 'it/s]' -e 's/it]' -e '[0-9]%|' \
    | tee -a "$OUT/log.txt"; pack; }
has() { [[ " $STAGES " == *" $1 "* ]]; }
# BUILD_OUT / DATA: where the build writes its bundle and its data (default /tmp, and the data is
# deleted after the build). A warm machine keeps the repository's git-ignored files between calls,
# so with both under runs/ (e.g. BUILD_OUT=runs/b1 DATA=runs/sim_data, kept) the next call on the
# same machine trains on from them without generating again:
#   STAGES="build" BUILD_OUT=runs/b2 BUILD_ARGS="--components world-model --base runs/b1 --warm-start
#     --world-data runs/sim_data/world_world_train runs/sim_data/world_world_named
#     --policy-data runs/sim_data/policy_policy_train ..." bash experiments/gpu/build.sh
BUILD_OUT=${BUILD_OUT:-/tmp/sim_bundle}; DATA=${DATA:-/tmp/sim_data}
if has build; then
  stage ${T_BUILD:-440} python3 experiments/build_sim_bundle.py --out "$BUILD_OUT" --data "$DATA" \
    --results $R --gen-batch 256 --check-trials 0 ${BUILD_ARGS:-}
  [ -f "$BUILD_OUT/bundle.json" ] && tar -C "$(dirname "$BUILD_OUT")" -cf - "$(basename "$BUILD_OUT")" \
    | split -b 15M - "$OUT/sim_bundle.tar.part-"
  [ "$DATA" = /tmp/sim_data ] && rm -rf /tmp/sim_data
  BUNDLE=$BUILD_OUT
fi
# PRIOR: a carried folder of table files from an earlier, cut call with the same bundle; the tables
# then --resume from them (only the methods / K they lack are run; with a larger ORACLE_TRIALS than
# PRIOR's, the oracle rows get the missing episodes), e.g. Table 2's and 3's oracles from 50 to 100:
#   mkdir -p runs/prior && cp results/ood_objects.json results/instruction_following.json runs/prior/ &&
#   STAGES="ood instruction" BUNDLE=dreamsteer_jax/checkpoints/sim PRIOR=runs/prior ORACLE_TRIALS=100 \
#   TABLE_METHODS="oracle_world oracle_all" bash experiments/gpu/build.sh
[ -n "${PRIOR:-}" ] && cp "$PRIOR"/*.json $R/
# TABLE_METHODS: only these methods of Tables 2 and 3 (e.g. "full policy+steer" after retraining the world model)
TABLES="python3 experiments/steering_tables.py --checkpoints $BUNDLE --results $R --batch ${TABLE_BATCH:-256}"
# REUSE_FROM: a carried bundle folder PRIOR's files were measured with (steering_tables.py --reuse-from)
TABLES="$TABLES ${PRIOR:+--resume} ${REUSE_FROM:+--reuse-from $REUSE_FROM} ${TABLE_METHODS:+--methods $TABLE_METHODS}"
# contrast: the critic's instruction probe (experiments/instruction_contrast.py) on BUNDLE paired with CONTRAST_BASE's
# (default: the shipped bundle) over one set of expert clips generated here, a screen of a critic before its Table 3;
# -> $R/instruction_contrast.{json,md} (summary.paired_vs) and the base's as instruction_contrast_base.json
C=/tmp/contrast
# (the earlier probe files go first: a warm machine keeps /tmp/results, and the gate below must not read a stale one)
has contrast && rm -rf $C $R/instruction_contrast.json $R/instruction_contrast_*.json $R/instruction_contrast_*.md && stage ${T_CONTRAST:-240} bash -c "python3 -m dreamsteer_jax.cli generate --kind expert \
  --split instruction_following --episodes 32 --preset sim --seed 0 --batch 32 --out $C/clips \
  && python3 experiments/instruction_contrast.py --data $C/clips --checkpoints ${CONTRAST_BASE:-dreamsteer_jax/checkpoints/sim} \
     --results $C/base && cp $C/base/instruction_contrast.json $R/instruction_contrast_base.json \
  && python3 experiments/instruction_contrast.py --data $C/clips --checkpoints $BUNDLE --results $R \
     --paired-with $C/base/instruction_contrast.json"
# CONTRAST_EXTRA: more bundle folders probed on the same clips, each paired with the base
# (-> $R/instruction_contrast_<folder name>.json); CONTRAST_ENSEMBLE=1 adds BUNDLE + CONTRAST_EXTRA as one
# score-averaged critic (-> $R/instruction_contrast_ensemble.json), e.g. seeds of one recipe
# probe_vs_base NAME ARGS...: instruction_contrast.py ARGS on the clips, paired with the base -> $R/instruction_contrast_NAME.*
probe_vs_base() { local n=$1; shift
  stage ${T_CONTRAST_EXTRA:-120} python3 experiments/instruction_contrast.py --data $C/clips "$@" --results $C/$n \
    --paired-with $C/base/instruction_contrast.json \
    && for f in json md; do cp $C/$n/instruction_contrast.$f $R/instruction_contrast_$n.$f; done; }
if has contrast && [ -f $C/base/instruction_contrast.json ]; then
  for b in ${CONTRAST_EXTRA:-}; do probe_vs_base "$(basename "$b")" --checkpoints "$b"; done
  [ "${CONTRAST_ENSEMBLE:-0}" = 1 ] && [ -n "${CONTRAST_EXTRA:-}" ] \
    && probe_vs_base ensemble --checkpoints $BUNDLE --ensemble-with $CONTRAST_EXTRA
  pack
fi
# CONTRAST_GATE=D: with "contrast", the table stages (ood instruction proposal) run only if the built critic's probe
# beats CONTRAST_BASE's by more than D (paired accuracy difference, e.g. 0); a missing or failed probe closes the gate too
if has contrast && [ -n "${CONTRAST_GATE:-}" ] && ! python3 -c "import json, sys
d = json.load(open(sys.argv[1]))['summary']['paired_vs']['all']
print('contrast gate: paired diff', round(d['diff'], 4), 'ci95', [round(x, 4) for x in d['ci95']], 'threshold', sys.argv[2])
sys.exit(0 if d['diff'] > float(sys.argv[2]) else 1)" "$R/instruction_contrast.json" "$CONTRAST_GATE" 2>&1 | tee -a "$OUT/log.txt"
then
  STAGES=$(echo " $STAGES " | sed 's/ ood / /; s/ instruction / /; s/ proposal / /')
  echo "contrast gate closed: skipping ood instruction proposal; stages left: $STAGES" | tee -a "$OUT/log.txt"
fi
# T_PROBE: on an H200 (2026-12-19) the first 64-state batch (two compiles) had not finished after 95 s
has probe && stage ${T_PROBE:-200} python3 experiments/imagination_quality.py --checkpoints $BUNDLE \
  --states ${PROBE_STATES:-256} --results $R
has fit && stage ${T_FIT:-60} python3 experiments/policy_fit.py --checkpoints $BUNDLE --results $R
has policy && stage ${T_POLICY:-120} python3 experiments/policy_quality.py --checkpoints $BUNDLE \
  --trials ${POLICY_TRIALS:-200} --results $R
has ood && stage ${T_OOD:-300} $TABLES --tables ood_objects --trials ${TRIALS:-100} --oracle-trials ${ORACLE_TRIALS:-50}
has instruction && stage ${T_INSTR:-200} $TABLES --tables instruction_following --trials ${TRIALS:-100} \
  --oracle-trials ${ORACLE_TRIALS:-50}
# K_OBJECT: the held-out object of the K sweep (steering_tables.py --k-object; default mustard)
has proposal && stage ${T_PROP:-200} $TABLES --tables proposal_count --k-trials ${TRIALS:-100} ${K_OBJECT:+--k-object $K_OBJECT}
has latency && stage ${T_LAT:-120} python3 experiments/latency.py --checkpoints $BUNDLE --results $R
has bench && stage ${T_BENCH:-580} bash benchmarks/gpu_bench.sh $R  # sim_throughput first, then the speed benchmarks
ls -la "$OUT"
