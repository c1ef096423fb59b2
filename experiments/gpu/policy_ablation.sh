# Policy rebuilds side by side on one GPU, from the same demonstrations (same seed), each with its
# own config overrides. Each variant: build (policy only, other components from $BASE) ->
# policy_fit -> policy_quality. Variants are "tag:override,override,..." (default: the preset's
# policy, co-trained on label-only scenes through its localisation head, and one without them):
#
#   BASE=dreamsteer_jax/checkpoints/sim bash experiments/gpu/policy_ablation.sh    # carry .whl
#   BASE=... bash experiments/gpu/policy_ablation.sh pooled: grid:policy.view_tokens=grid
#
# Leaves in $OUT/<tag>/: the results files, logs, and policy.tar (the trained policy + bundle.json;
# unpack over a copy of $BASE to get the bundle). Knobs: EPISODES, STEPS, BATCH, BUDGET (s of each
# build), T_FIT, T_QUALITY, TRIALS.
set -o pipefail
. experiments/gpu/setup.sh || exit 1
BASE=$(realpath "${BASE:?bundle the other components come from}")
run() {
  local tag=$1; shift
  local R="$OUT/$tag" B="/tmp/bundle_$tag"
  mkdir -p "$R"
  python3 experiments/build_sim_bundle.py --out "$B" --data "/tmp/data_$tag" --results "$R" --gen-batch 256 \
    --check-trials 0 --components policy --base "$BASE" --policy-episodes "${EPISODES:-1024}" \
    --policy-episode-steps 64 --policy-steps "${STEPS:-6000}" --policy-batch-size "${BATCH:-128}" \
    --budget-s "${BUDGET:-330}" "$@" 2>&1 | grep -v -e warp -e 'it/s]' -e 's/it]' > "$R/build.log"
  tar -C "$B" -cf "$R/policy.tar" policy bundle.json
  rm -rf "/tmp/data_$tag"
  timeout "${T_FIT:-45}" python3 experiments/policy_fit.py --checkpoints "$B" --results "$R" > "$R/fit.log" 2>&1
  timeout "${T_QUALITY:-110}" python3 experiments/policy_quality.py --checkpoints "$B" --trials "${TRIALS:-200}" \
    --results "$R" 2>&1 | grep -v -e warp -e 'it/s]' -e 's/it]' > "$R/quality.log"
}
specs=("$@")
[ ${#specs[@]} -eq 0 ] && specs=(scenes: plain:policy.target_loss_weight=0.0,train.policy_scenes=0)
for spec in "${specs[@]}"; do
  overrides=${spec#*:}
  run "${spec%%:*}" ${overrides:+--override ${overrides//,/ }} &
done
wait
ls -laR "$OUT" | head -40
