#!/usr/bin/env bash
# The workspace of the headline (docs/results.md §23–§24): scripted originals of the training mix
# and the reference compositions, recorded state-only with DART noise (σ 0.15, held 5 steps).
#
#   bench/headline_workspace.sh WORKSPACE        # ~25 min on the 2-core machine, two processes
#
# libero_goal 6 × 40; libero_spatial 10 × 40, "next to the plate" to 50 and 40 more from sampled
# placements; libero_object 10 × 30; the libero_90 kitchen / living-room subset of §3 10 × 20
# wanted. Every stage is resumable, so a rerun records only what is missing. Then:
#   .venv/bin/python bench/headline.py WORKSPACE --mix libero_object --mix libero_90_kitchen ...
set -euo pipefail
WS=$(realpath -m "${1:?usage: bench/headline_workspace.sh WORKSPACE}")  # before the cd below
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=1
A=(.venv/bin/actvla --workspace "$WS")
DART=(--no-cameras --noise-std 0.15 --noise-hold 5)
NEXT_TO_PLATE="pick up the black bowl next to the plate and place it on the plate"
KITCHEN="$WS/suites/libero_90_kitchen"

"${A[@]}" compose --suite libero_goal --suite libero_spatial --from-table ../shared/reference/libero_ood/pairs.csv
.venv/bin/actvla subset --from libero_90 --out "$KITCHEN" \
    --task KITCHEN_SCENE1_put_the_black_bowl_on_the_plate --task KITCHEN_SCENE1_put_the_black_bowl_on_top_of_the_cabinet \
    --task KITCHEN_SCENE2_put_the_middle_black_bowl_on_the_plate --task KITCHEN_SCENE4_put_the_wine_bottle_on_the_wine_rack \
    --task KITCHEN_SCENE7_put_the_white_bowl_on_the_plate --task KITCHEN_SCENE9_put_the_white_bowl_on_top_of_the_cabinet \
    --task LIVING_ROOM_SCENE5_put_the_red_mug_on_the_left_plate --task LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate \
    --task LIVING_ROOM_SCENE6_put_the_red_mug_on_the_plate --task LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate
(
    "${A[@]}" originals --suite libero_goal --episodes 40 "${DART[@]}"
    "${A[@]}" originals --suite libero_object --episodes 30 "${DART[@]}"
    "${A[@]}" originals --suite "$KITCHEN" --episodes 20 "${DART[@]}"
) &
others=$!
"${A[@]}" originals --suite libero_spatial --episodes 40 "${DART[@]}"
"${A[@]}" originals --suite libero_spatial --task "$NEXT_TO_PLATE" --episodes 50 "${DART[@]}"
"${A[@]}" originals --suite libero_spatial --task "$NEXT_TO_PLATE" --episodes 90 --placements sampled "${DART[@]}"
wait "$others"
"${A[@]}" audit
