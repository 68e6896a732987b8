#!/usr/bin/env bash
# docs/classifier.md's measured tables, by one command:
#
#   bash bench/classifier-table.sh [OUT.md]        (default docs/classifier-results.md)
#
# Renders the study's 2100 images (`tiltcam synth --kind classes21 --count 100`)
# unless TILTCAM_CLASSES21 names them already, then cross-validates (3 folds):
#   1. every model on the pure bag of words and the spatial kinds, SIFT capped at 500;
#   2. the same uncapped (the cost of the cap), the MLP and the forest;
#   3. the K sweep on the MLP;
#   4. the holdout sample's gravel-classes on its own folds.
# Each `classify eval` also measures the geometric method on the same images.
# Takes about an hour on 2 cores (SIFT over 2100 images is minutes per run).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
out="${1:-$here/docs/classifier-results.md}"
bin="${TILTCAM:-$here/target/release/tiltcam}"
[ -n "${CARGO_TARGET_DIR:-}" ] && bin="${TILTCAM:-$CARGO_TARGET_DIR/release/tiltcam}"
gravel="${TILTCAM_GRAVEL:-$here/../shared/data/holdout-sample/gravel-classes}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
c21="${TILTCAM_CLASSES21:-}"
if [ -z "$c21" ]; then
    c21="$work/classes21x100"
    "$bin" synth --out "$c21" --kind classes21 --count 100
fi
models=mlp,knn,nb,dt,svm,rf,adaboost
"$bin" classify eval --dataset "$c21" --sift-cache "$work/c21-500.sift" --folds 3 --features bovw,spatial,pyramid --grid 4,8 --models "$models" --markdown "$work/1.md" >/dev/null
"$bin" classify eval --dataset "$c21" --folds 3 --features bovw,spatial --grid 8 --models mlp,rf --max-keypoints 0 --no-geometric --markdown "$work/2.md" >/dev/null
"$bin" classify sweep-k --dataset "$c21" --sift-cache "$work/c21-500.sift" --folds 3 --features bovw,spatial --grid 8 --models mlp --k 10,30,50,70,90,120 --markdown "$work/3.md" >/dev/null
"$bin" classify eval --dataset "$gravel" --folds 3 --features bovw,spatial,pyramid --grid 4,8 --models "$models" --markdown "$work/4.md" >/dev/null
{
    echo "# Classifier measurements (generated)"
    echo
    echo "Written by \`bash bench/classifier-table.sh\`; see docs/classifier.md for the method."
    echo
    echo "## classes21 × 100 (tiltcam synth), SIFT capped at 500"
    echo
    cat "$work/1.md"
    echo "## The cost of the cap: the same images, SIFT uncapped"
    echo
    cat "$work/2.md"
    echo "## The study's search for K"
    echo
    cat "$work/3.md"
    echo "## holdout-sample gravel-classes (an independent renderer; 3 images per class, its own folds)"
    echo
    cat "$work/4.md"
} >"$out"
echo "wrote $out"
