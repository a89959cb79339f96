#!/usr/bin/env bash
# Turn what a GPU window returned (scripts/gpu_mpm.sh collect: mpm-partial-wNN.tar.gz.000.. and
# mpm-partial-wNN.json) into the committed partial collection under data/ (docs/mpm.md):
#
#   data/mpm-partial-wNN.tar.gz   the store and its unit checkpoints (<= 50 MB)
#   data/mpm-partial-wNN.json     its manifest: sha256, content hash, counts, window, GPU, checkpoints
#   data/mpm-partial-wNN.txt      `pbdata validate` and `pbdata info` of the store
#
# It checks every piece, unpacks into a temporary folder, requires `pbdata validate` to say
# whole (0) or partial (3), extracts the store to data/mpm-partial.zarr (git-ignored; for
# `pbbench run table4 --mpm-store data/mpm-partial.zarr`), and removes the older
# data/mpm-partial-w* files from the working tree (git history keeps them). It commits nothing:
# it prints the git commands. Usage: scripts/mpm_partial.sh RETURNED_DIR [DATA_DIR]
set -euo pipefail
SRC=${1:?usage: scripts/mpm_partial.sh RETURNED_DIR [DATA_DIR]}
DATA=${2:-data}
PY=${PB_PYTHON:-python}
manifest=$(ls "$SRC"/mpm-partial-w*.json | sort | tail -1)
name=$(basename "$manifest" .json)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
archive=$("$PY" -m pbdata.generators.mpm.archive join "$manifest" --out "$tmp/$name.tar.gz")
"$PY" -m pbdata.generators.mpm.archive unpack "$archive" "$tmp/x" > /dev/null
store=$("$PY" -c "import json, sys; print(json.load(open(sys.argv[1]))['store'])" "$manifest")
set +e
"$PY" -m pbdata.cli validate "$tmp/x/$store" > "$tmp/$name.txt" 2>&1
rc=$?
set -e
if [ "$rc" -ne 0 ] && [ "$rc" -ne 3 ]; then
  cat "$tmp/$name.txt" >&2
  echo "mpm_partial: $store does not validate (exit $rc); nothing written" >&2
  exit 1
fi
"$PY" -m pbdata.cli info "$tmp/x/$store" >> "$tmp/$name.txt"
sed -i "s|$tmp/x/|$name.tar.gz:|g" "$tmp/$name.txt"
size=$(stat -c %s "$archive")
if [ "$size" -gt 50000000 ]; then
  echo "mpm_partial: $name.tar.gz is $size bytes, over the 50 MB a committed archive may hold" >&2
  exit 1
fi
mkdir -p "$DATA"
old=$(ls "$DATA"/mpm-partial-w*.tar.gz "$DATA"/mpm-partial-w*.json "$DATA"/mpm-partial-w*.txt 2>/dev/null | grep -v "/$name\." || true)
cp "$archive" "$tmp/$name.txt" "$DATA/"
cp "$manifest" "$DATA/$name.json"
rm -rf "$DATA/mpm-partial.zarr" "$DATA/mpm-partial.zarr.units"
mv "$tmp/x/$store" "$DATA/mpm-partial.zarr"
if [ -n "$old" ]; then rm -f $old; fi
"$PY" -c "import json, sys; m = json.load(open(sys.argv[1])); s = m['summary']; print(f\"{m['name']}: {s['records']} records, {s['units']} of {s['planned_units']} units, hash {s['content_hash'][:16]}, {m['bytes'] / 1e6:.1f} MB, {len(m['checkpoints'])} checkpoints\" + (f\", dropped {m['dropped_checkpoints']}\" if m['dropped_checkpoints'] else ''))" "$DATA/$name.json"
echo "validate: exit $rc ($( [ "$rc" -eq 0 ] && echo whole || echo partial )); store extracted to $DATA/mpm-partial.zarr"
echo "commit it with:"
echo "  git add $DATA/$name.tar.gz $DATA/$name.json $DATA/$name.txt${old:+ && git rm -q --cached --ignore-unmatch $(echo $old)}"
echo "  git commit -m \"data: MPM partial collection, window ${name#mpm-partial-w}\""
