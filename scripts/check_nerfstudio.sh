#!/usr/bin/env bash
# rayinit against the real nerfstudio 1.1.5 (slow; not part of the default test suite).
#
#   bash scripts/check_nerfstudio.sh
#
# Makes (once) a separate venv with `pip install -e .[nerfstudio]` (nerfstudio 1.1.5, gsplat 1.4.0 and their
# CUDA torch: ~8 GB, ~4 min here; later runs reuse it), checks that `ns-train splatfacto --help` lists the
# rayinit-data dataparser, then runs scripts/check_nerfstudio.py on 8 fox photos: the plugin's cameras
# against report.json, the cache, loading an output folder without running, and nerfstudio's own
# nerfstudio-data and colmap parsers on rayinit's output folder.
#   RAYINIT_NS_VENV  the venv (default ~/.cache/rayinit-nerfstudio-venv; outside the repo)
#   RAYINIT_FOX      the fox scene (default ../shared/data/fox beside the repo)
#   RAYINIT_NS_JSON  also write the measured numbers to this file
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${RAYINIT_NS_VENV:-$HOME/.cache/rayinit-nerfstudio-venv}
FOX=${RAYINIT_FOX:-../shared/data/fox}
if [ ! -d "$FOX/images" ]; then
  echo "check_nerfstudio: fox photos not found at $FOX/images (set RAYINIT_FOX)" >&2
  exit 2
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[check] creating $VENV" >&2
  python3.11 -m venv "$VENV"
fi
stamp="$VENV/.rayinit-installed"
want="$(pwd) $(sha1sum pyproject.toml | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[check] installing rayinit[nerfstudio] into $VENV (first run: ~4 min, ~8 GB)" >&2
  start=$(date +%s)
  # pip warns once per package about this machine's extra local index folders: drop only those lines
  "$VENV/bin/python" -m pip install -q -e ".[nerfstudio]" 2> >(grep -v "is ignored: it is neither a file" >&2)
  echo "[check] installed in $(( $(date +%s) - start )) s" >&2
  echo "$want" > "$stamp"
fi

echo "[check] ns-train splatfacto --help lists rayinit-data" >&2
help=$("$VENV/bin/ns-train" splatfacto --help 2>/dev/null)
grep -q "rayinit-data" <<< "$help" || { echo "check_nerfstudio: rayinit-data not in ns-train's dataparsers" >&2; exit 1; }
help=$("$VENV/bin/ns-train" splatfacto rayinit-data --help 2>/dev/null)
grep -q -- "--keep-unsupported" <<< "$help" || { echo "check_nerfstudio: ns-train splatfacto rayinit-data --help lacks the plugin's options" >&2; exit 1; }
echo "  ok    ns-train lists rayinit-data and its options"

OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} "$VENV/bin/python" -W ignore scripts/check_nerfstudio.py --fox "$FOX" \
  ${RAYINIT_NS_JSON:+--json "$RAYINIT_NS_JSON"}
