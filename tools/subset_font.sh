#!/bin/bash
# Makes src/plot/DejaVuSans-subset.ttf, the font odgpu's plots carry (so they have text on a
# machine without fonts): DejaVu Sans (Debian's fonts-dejavu-core) cut to Latin-1 and a few
# punctuation marks, without hinting, with fontTools' pyftsubset (pip install fonttools).
# The font's licence is in src/plot/DejaVuSans-LICENSE.
set -euo pipefail
cd "$(dirname "$0")/.."
pyftsubset "${1:-/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf}" \
  --unicodes="U+0020-007E,U+00A0-00FF,U+2013,U+2014,U+2026,U+2212" \
  --layout-features='kern' --no-hinting --output-file=src/plot/DejaVuSans-subset.ttf
ls -l src/plot/DejaVuSans-subset.ttf
