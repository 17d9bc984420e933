#!/usr/bin/env bash
# Rebuilds a shipped demo map app/demo_maps/WORLD from scratch: record simulated mapping drives,
# build the room graph, train RoomNet (small backbone), export it into the map.
#   app/demo_maps/rebuild.sh [--world warehouse-4|warehouse-8] [WORK_DIR]
#     default world warehouse-4; default WORK_DIR out/demo-map (warehouse-4), out/demo-map-WORLD
#     (other worlds); needs ./setup.sh --train or --dev
# The map's site tuning (app/demo_maps/WORLD/roomnav.toml) is not built here: it is kept.
# Measured on the 2-core development machine (shared with other work):
#   warehouse-4: recordings ~3 min, map 15 s, training ~15 min.
#   warehouse-8 (ten drives of 540-630 s): recordings 14 min (two at a time), map 70 s, training
#                91 min (backbone ~40, heads ~50; CPU 92 min), export + evaluation 1 min:
#                about 106 min in all: the sum of these steps, each measured with the same commands
#                while two other jobs ran on the machine (nice 10), not one end-to-end run of this script.
set -euo pipefail
cd "$(dirname "$0")/../.."
world=warehouse-4
if [[ ${1:-} == --world ]]; then
    world=${2:?--world needs a name}
    shift 2
fi
rn=.venv/bin/roomnav

ship() {  # ship MAP_DIR: map, images and the exported model into app/demo_maps/$world
    local dest=app/demo_maps/$world site=""
    if [[ -f $dest/roomnav.toml ]]; then site=$(mktemp); cp "$dest/roomnav.toml" "$site"; fi
    rm -rf "$dest"
    mkdir -p "$dest/roomnet"
    cp -r "$1/map.json" "$1/images" "$dest/"
    cp "$1/roomnet/"*.onnx "$1/roomnet/meta.json" "$dest/roomnet/"
    cp "$1/roomnet/train/report.md" "$dest/roomnet/train-report.md"
    if [[ -n $site ]]; then mv "$site" "$dest/roomnav.toml"; fi
    $rn map check "$dest"
}

case $world in
warehouse-4)
    work=${1:-out/demo-map}
    mkdir -p "$work"
    # Coverage drives (every doorway both ways, look-arounds in each room), different starts and
    # seeds; two in changed scenes so RoomNet sees moved furniture and obstacles.
    $rn record sim --world warehouse-4 --seed 0 --start dock    --out "$work/w4-s0.mcap" --force --quiet
    $rn record sim --world warehouse-4 --seed 1 --start storage --out "$work/w4-s1.mcap" --force --quiet
    $rn record sim --world warehouse-4 --seed 2 --start office  --out "$work/w4-s2.mcap" --force --quiet
    $rn record sim --world warehouse-4 --seed 3 --start packing --variant moved --out "$work/w4-s3-moved.mcap" --force --quiet
    $rn record sim --world warehouse-4 --seed 4 --start dock --variant obstacles --out "$work/w4-s4-obstacles.mcap" --force --quiet
    # The graph from the unchanged-scene drives.
    $rn map build "$work/w4-s0.mcap" "$work/w4-s1.mcap" "$work/w4-s2.mcap" --out "$work/map" --force
    # RoomNet: trained on three drives, seed-2 drive held out for checkpoint selection.
    $rn train "$work/map" "$work/w4-s0.mcap" "$work/w4-s1.mcap" "$work/w4-s3-moved.mcap" \
        --val "$work/w4-s2.mcap" --epochs 8 --head-epochs 10 --threads 2 --seed 0
    $rn export "$work/map" --recordings "$work/w4-s2.mcap"
    $rn eval rooms "$work/map" "$work/w4-s2.mcap" "$work/w4-s4-obstacles.mcap"
    $rn map check "$work/map"
    ship "$work/map"
    ;;
warehouse-8)
    work=${1:-out/demo-map-warehouse-8}
    mkdir -p "$work"
    rec() {  # rec SEED START VARIANT NAME
        local v=()
        [[ $3 != base ]] && v=(--variant "$3")
        $rn record sim --world warehouse-8 --seed "$1" --start "$2" "${v[@]}" --out "$work/$4.mcap" --force --quiet
    }
    # Training: two unchanged coverage drives and two in changed scenes (moved, covered), from four
    # starts. Checkpoint selection: an unchanged drive from a fifth start. Evaluation only (never
    # trained on, never used for selection): other seeds from the three remaining starts, one
    # unchanged and one per variant. Two drives at a time (each is single-threaded).
    { rec 1 dock-a base w8-s1-dock-a; rec 3 yard moved w8-s3-yard-moved; rec 10 archive base w8-s10-archive-val
      rec 12 wash moved w8-s12-wash-moved; rec 14 aisle covered w8-s14-aisle-covered; } &
    lane=$!
    rec 2 storage base w8-s2-storage; rec 4 office covered w8-s4-office-covered; rec 11 dock-b base w8-s11-dock-b
    rec 13 archive obstacles w8-s13-archive-obstacles; rec 15 wash dim w8-s15-wash-dim
    wait "$lane"
    $rn map build "$work/w8-s1-dock-a.mcap" "$work/w8-s2-storage.mcap" --out "$work/map" --force
    $rn train "$work/map" "$work/w8-s1-dock-a.mcap" "$work/w8-s2-storage.mcap" \
        "$work/w8-s3-yard-moved.mcap" "$work/w8-s4-office-covered.mcap" \
        --val "$work/w8-s10-archive-val.mcap" --epochs 6 --head-epochs 10 --threads 2 --seed 0
    $rn export "$work/map" --recordings "$work/w8-s10-archive-val.mcap"
    $rn eval rooms "$work/map" "$work/w8-s11-dock-b.mcap" "$work/w8-s12-wash-moved.mcap" \
        "$work/w8-s13-archive-obstacles.mcap" "$work/w8-s14-aisle-covered.mcap" "$work/w8-s15-wash-dim.mcap"
    $rn map check "$work/map"
    ship "$work/map"
    ;;
*)
    echo "rebuild.sh: no demo map recipe for world '$world' (warehouse-4, warehouse-8)" >&2
    exit 2
    ;;
esac
