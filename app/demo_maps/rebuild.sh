#!/usr/bin/env bash
# Rebuilds the shipped demo map app/demo_maps/warehouse-4 from scratch: record simulated mapping
# drives, build the room graph, train RoomNet (small backbone), export it into the map.
#   app/demo_maps/rebuild.sh [WORK_DIR]      (default out/demo-map; needs ./setup.sh --train or --dev)
# Measured on the 2-core development machine: recordings ~3 min, map 15 s, training ~15 min.
set -euo pipefail
cd "$(dirname "$0")/../.."
work=${1:-out/demo-map}
rn=.venv/bin/roomnav
mkdir -p "$work"
# Coverage drives (every doorway both ways, look-arounds in each room), different starts and seeds;
# two in changed scenes so RoomNet sees moved furniture and obstacles.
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
# Ship it (the training run folder stays behind: it is not needed on the robot).
rm -rf app/demo_maps/warehouse-4
mkdir -p app/demo_maps/warehouse-4
cp -r "$work/map/map.json" "$work/map/images" app/demo_maps/warehouse-4/
mkdir -p app/demo_maps/warehouse-4/roomnet
cp "$work/map/roomnet/"*.onnx "$work/map/roomnet/meta.json" app/demo_maps/warehouse-4/roomnet/
$rn map check app/demo_maps/warehouse-4
