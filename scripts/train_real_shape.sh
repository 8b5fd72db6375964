#!/usr/bin/env bash
# How the real-frame shape model in progress was made (docs/results.md 2a): the data, then its tip CNN in three runs.
# Usage: scripts/train_real_shape.sh WORK_DIR   (about 2.5 h on 2 CPU cores; a CUDA GPU is used when present)
# Every dataset is seeded; the first two were drawn before the renderer learnt dashed wires, burned-in
# graphics and the noise filter, and their JSON files switch those off again so the data comes out the same.
set -euo pipefail
work="${1:?usage: $0 WORK_DIR}"
here="$(cd "$(dirname "$0")/.." && pwd)"
mkdir -p "$work"
cd "$work"
run() { "$here/.venv/bin/splineformer" "$@"; }

cat > realism_a.json <<'EOF'
{"wire_gap_probability": 0.0, "overlay_probability": 0.0, "noise_reduction_probability": 0.0, "dose_photons": [80, 2500]}
EOF
cat > realism_c.json <<'EOF'
{"noise_reduction_probability": 0.0, "dose_photons": [80, 2500]}
EOF
[ -d real_a ] || run simulate --out real_a --episodes 48 --seed 2000 --every 3 --size 512 --realism realism_a.json --workers 2
[ -d real_c ] || run simulate --out real_c --episodes 32 --seed 4000 --every 3 --size 512 --realism realism_c.json --workers 2
[ -d real_d ] || run simulate --out real_d --episodes 24 --seed 5000 --every 3 --size 512 --realism default --workers 2
[ -d sim_b ] || run simulate --out sim_b --episodes 24 --seed 3000 --every 4 --size 256 --workers 2

# Run 1: the tip CNN alone on the first realistic set, 3 epochs of a 10-epoch schedule.
[ -f wire1/last.safetensors ] || run train --data real_a --out wire1 --config real --parts wire \
    --set tip_channels=24 --epochs 10 --stop-after 3 --batch-size 8 --lr 2e-3 --warmup-steps 300 --grad-clip 5 \
    --loss lambda_wire=4 --loss lambda_tip=0.5 --no-progress
# Run 2: from run 1, on every set (the simulator's own frames too), with zoomed crops; 3 epochs of a 4-epoch schedule.
[ -f wire2/last.safetensors ] || run train --init wire1/last.safetensors --data real_a real_c real_d sim_b --out wire2 \
    --config real --parts wire --epochs 4 --stop-after 3 --batch-size 8 --lr 1e-3 --warmup-steps 200 --grad-clip 5 \
    --loss lambda_wire=4 --loss lambda_tip=0.5 --no-progress
# Run 3: from run 2, one epoch on the same sets at a lower rate, annealed to zero (the checkpoint of docs/results.md).
run train --init wire2/last.safetensors --data real_a real_c real_d sim_b --out wire3 --config real --parts wire \
    --set tip_channels=24 --epochs 1 --batch-size 8 --lr 3e-4 --warmup-steps 50 --grad-clip 5 \
    --loss lambda_wire=4 --loss lambda_tip=0.5 --no-progress
