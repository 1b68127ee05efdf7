#!/usr/bin/env bash
# Regenerate the pictures of docs/img/ from the shipped cases with `fem-contact show` and
# `fem-contact plot` (run from anywhere in the checkout; about half a minute on 2 cores).
# The PNGs are then reduced to a 256-colour palette (pillow) to stay small.
set -euo pipefail
cd "$(dirname "$0")/../.."
runs=$(mktemp -d)
trap 'rm -rf "$runs"' EXIT
fc() { python -m fem_contact.interfaces.cli "$@"; }
img=docs/img
for c in hertz_disk_on_block tuff_micro_compression tuff_micro_tension disk_drag; do
    fc run "cases/$c.toml" --out "$runs/$c" --quiet
done
fc show "$runs/hertz_disk_on_block" --out "$img/hertz_contact_zone.png" \
    --region=-6e-4,6e-4,-4e-4,4e-4 --size 720 480
fc show "$runs/hertz_disk_on_block" --out "$img/hertz_whole.png" --size 560 480
fc show "$runs/tuff_micro_compression" --step 13 --field stress_yy \
    --out "$img/tuff_compression_bond.png" --region=-2.5e-4,2.5e-4,-1.5e-4,1.5e-4 --size 720 480
fc show "$runs/tuff_micro_tension" --field displacement_y --scale auto \
    --out "$img/tuff_tension_broken.png" --region=-2.5e-4,2.5e-4,-1.5e-4,1.5e-4 --size 720 480
fc show "$runs/disk_drag" --out "$img/disk_drag_slip.png" \
    --region=-5e-4,5e-4,-3e-4,3e-4 --size 720 480
fc plot "$runs/tuff_micro_compression" --out "$img/tuff_compression_plot.png"
python - "$img"/*.png <<'PY'
import sys

from PIL import Image

for p in sys.argv[1:]:
    Image.open(p).convert("RGB").quantize(256).save(p, optimize=True)
PY
ls -l "$img"/*.png
