#!/usr/bin/env bash
# Unpack the official KITTI odometry downloads into the layout vocal-jax reads, and check it.
#
#   bin/prepare_kitti.sh ROOT data_odometry_gray.zip data_odometry_poses.zip data_odometry_calib.zip [data_odometry_color.zip]
#
# The zips come from https://www.cvlibs.net/datasets/kitti/eval_odometry.php (registration
# required). Each holds a top-level dataset/ folder; its sequences/ and poses/ are merged into
# ROOT, giving ROOT/sequences/NN/{image_0,image_2,calib.txt,times.txt} and ROOT/poses/NN.txt.
# Re-running is safe: files already there are overwritten with the same content.
# Afterwards every sequence with ground truth (00-10) is validated with vocal_jax.data.kitti
# (image count = pose lines, contiguous names, finite orthonormal poses).
set -euo pipefail

usage() { sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
[ $# -ge 2 ] || usage
root=$1; shift
python=${PYTHON:-python3}

have_gray=0 have_poses=0 have_calib=0
for zip in "$@"; do
  [ -f "$zip" ] || { echo "prepare_kitti: $zip: file not found" >&2; exit 1; }
  listing=$("$python" -m zipfile -l "$zip" 2>/dev/null) || { echo "prepare_kitti: $zip: not a readable zip file (truncated download?)" >&2; exit 1; }
  grep -q 'dataset/sequences/[0-9]*/image_0/' <<<"$listing" && have_gray=1
  grep -q 'dataset/poses/[0-9]*\.txt' <<<"$listing" && have_poses=1
  grep -q 'dataset/sequences/[0-9]*/calib\.txt' <<<"$listing" && have_calib=1
done
missing=()
[ $have_gray = 1 ] || missing+=("grey images (data_odometry_gray.zip)")
[ $have_poses = 1 ] || missing+=("poses (data_odometry_poses.zip)")
[ $have_calib = 1 ] || missing+=("calibration (data_odometry_calib.zip)")
if [ ${#missing[@]} -gt 0 ]; then
  printf 'prepare_kitti: missing %s\n' "${missing[@]}" >&2
  exit 1
fi

mkdir -p "$root"
tmp=$(mktemp -d "$root/.unpack.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
for zip in "$@"; do
  echo "unpacking $zip"
  "$python" -m zipfile -e "$zip" "$tmp"
  [ -d "$tmp/dataset" ] || { echo "prepare_kitti: $zip has no top-level dataset/ folder" >&2; exit 1; }
  cp -a "$tmp/dataset/." "$root/"
  rm -rf "$tmp/dataset"
done

"$python" - "$root" <<'PY'
import sys
from pathlib import Path
root = Path(sys.argv[1])
try:
    from vocal_jax.data import kitti
except ImportError:
    print("vocal_jax is not installed here: skipped validation (run `vocal-jax prepare` to validate)")
    sys.exit(0)
names = [p.stem for p in sorted((root / "poses").glob("*.txt"))]
bad = 0
for name in names:
    try:
        seq = kitti.open_sequence(root, name)
        print(f"{name}: {len(seq)} frames ok")
    except kitti.KittiFormatError as e:
        bad += 1
        print(f"{name}: {e}", file=sys.stderr)
print(f"{len(names) - bad} of {len(names)} sequences with ground truth are valid under {root}")
sys.exit(1 if bad else 0)
PY
