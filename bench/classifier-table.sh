#!/usr/bin/env bash
# The classifier's measured tables, by one command:
#
#   bash bench/classifier-table.sh
#
# writes them into docs/classifier.md (between its "classifier-table" marks)
# and the headline table into README.md (between its marks). Steps:
#   1. `tiltcam synth --kind classes21 --count 100` (the study's 2100 images),
#      unless TILTCAM_CLASSES21 names such a set already;
#   2. classes21: every model on the pure bag of words and the per-cell
#      histograms of a 4x4 and an 8x8 grid, SIFT capped at 500 keypoints, 3
#      folds, beside the geometric method (tiltcam eval's chain, nearest class);
#   3. classes21 again with SIFT uncapped (the MLP, SVM and forest): what the
#      cap costs;
#   4. the study's search for K (the MLP, bag of words and the 4x4 grid);
#   5. a spatial pyramid to 8x8 (the MLP, SVM and forest);
#   6. the holdout sample's gravel-classes on its own folds, the spatial
#      pyramid too;
#   7. the MLP's training on the 8x8 and 12x12 grids (SIFT capped): the
#      study's settings against a floor on the input standardisation's
#      deviation, dropout, a stronger L2 term and a cosine learning rate, the
#      most promising at several seeds (a seed moves the folds, the
#      vocabulary and the weights).
# Each step's table is kept in WORK (TILTCAM_CLASSIFIER_WORK, default
# /var/tmp/tiltcam-classifier-work) and a step whose table is there is not run
# again: remove WORK to measure everything anew.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
bin="${TILTCAM:-${CARGO_TARGET_DIR:-$here/target}/release/tiltcam}"
gravel="${TILTCAM_GRAVEL:-$here/../shared/data/holdout-sample/gravel-classes}"
work="${TILTCAM_CLASSIFIER_WORK:-/var/tmp/tiltcam-classifier-work}"
mkdir -p "$work"
c21="${TILTCAM_CLASSES21:-$work/classes21x100}"
[ -x "$bin" ] || { echo "no tiltcam at $bin: cargo build --release (or set TILTCAM)" >&2; exit 2; }

step() { # step NAME COMMAND...: run COMMAND unless WORK/NAME.md exists
    local name="$1"
    shift
    if [ -s "$work/$name.md" ]; then
        echo "classifier-table: $name.md kept from an earlier run" >&2
        return
    fi
    local t0=$SECONDS
    "$@" --markdown "$work/$name.md.part" >/dev/null
    mv "$work/$name.md.part" "$work/$name.md"
    echo "classifier-table: $name took $((SECONDS - t0)) s" >&2
}

[ -f "$c21/truth.csv" ] || "$bin" synth --out "$c21" --kind classes21 --count 100 --force
models=mlp,knn,nb,dt,svm,rf,adaboost
step 1-classes21 "$bin" classify eval --dataset "$c21" --sift-cache "$work/c21-500.sift" --folds 3 \
    --features bovw,spatial --grid 4,8 --models "$models"
step 2-uncapped "$bin" classify eval --dataset "$c21" --sift-cache "$work/c21-all.sift" --max-keypoints 0 \
    --folds 3 --features bovw,spatial --grid 8 --models mlp,svm,rf --no-geometric
step 3-sweep-k "$bin" classify sweep-k --dataset "$c21" --sift-cache "$work/c21-500.sift" --folds 3 \
    --features bovw,spatial --grid 4 --models mlp --k 10,30,50,70,90,120
step 5-pyramid "$bin" classify eval --dataset "$c21" --sift-cache "$work/c21-500.sift" --folds 3 \
    --features pyramid --grid 8 --models mlp,svm,rf --no-geometric
step 4-gravel "$bin" classify eval --dataset "$gravel" --folds 3 --features bovw,spatial,pyramid --grid 4,8 \
    --models "$models"
# step 7: NAME|GRID|SEEDS|MLP options (the study's settings first; the most
# promising at more than one seed, the others at one)
mlp_variants=(
    "study|8|1 2 3|"
    "l2-1e-3|8|1|--l2 1e-3"
    "l2-1e-2|8|1|--l2 1e-2"
    "dropout|8|1|--dropout 0.5"
    "cosine|8|1|--lr-schedule cosine --epochs 100 --patience 100"
    "floor1|8|1|--std-floor 1"
    "floor3|8|1|--std-floor 3"
    "floor10|8|1 2 3|--std-floor 10"
    "floor30|8|1 2 3|--std-floor 30"
    "floor100|8|1|--std-floor 100"
    "floor1-dropout|8|1 2|--std-floor 1 --dropout 0.5"
    "floor10-dropout|8|1|--std-floor 10 --dropout 0.5"
    "g12-floor1-dropout|12|1|--std-floor 1 --dropout 0.5"
    "g12-floor30|12|1 2|--std-floor 30"
)
for v in "${mlp_variants[@]}"; do
    IFS='|' read -r name grid seeds options <<<"$v"
    read -ra opts <<<"$options"
    for seed in $seeds; do
        step "6-mlp-$name-s$seed" "$bin" classify eval --dataset "$c21" --sift-cache "$work/c21-500.sift" --folds 3 \
            --features spatial --grid "$grid" --models mlp --no-geometric --seed "$seed" "${opts[@]}"
    done
done
# The MLP's training: one row per variant, its accuracy at each seed and their mean.
python3 - "$work" "${mlp_variants[@]}" >"$work/6-mlp.md" <<'EOF'
import sys
work, variants = sys.argv[1], sys.argv[2:]
print("| MLP training (SIFT capped at 500) | grid | options | seed 1 | seed 2 | seed 3 | mean |")
print("|---|---|---|---|---|---|---|")
for v in variants:
    name, grid, seeds, opts = v.split("|", 3)
    accs = {}
    for seed in seeds.split():
        text = open(f"{work}/6-mlp-{name}-s{seed}.md").read()
        row = next(l for l in text.splitlines() if l.startswith(f"| per-cell histograms, {grid}×{grid} grid"))
        accs[seed] = float(row.split("|")[2].strip().rstrip("%"))
    cells = " | ".join(f"{accs[s]:.1f} %" if s in accs else "—" for s in "123")
    shown = f"`{opts}`" if opts else "the study's"
    print(f"| {name} | {grid}×{grid} | {shown} | {cells} | {sum(accs.values()) / len(accs):.1f} % |")
EOF

results="$work/results.md"
{
    echo "<!-- classifier-table: generated by bash bench/classifier-table.sh; do not edit by hand -->"
    echo
    echo "### classes21 × 100 (\`tiltcam synth --kind classes21 --count 100\`), SIFT capped at 500"
    echo
    sed 's/^### /#### /' "$work/1-classes21.md"
    echo "### The cost of the cap: the same images, SIFT uncapped"
    echo
    sed 's/^### /#### /' "$work/2-uncapped.md"
    echo "### A spatial pyramid (1×1, 2×2, 4×4 and 8×8 side by side), SIFT capped at 500"
    echo
    sed 's/^### /#### /' "$work/5-pyramid.md"
    echo "### The study's search for K"
    echo
    sed 's/^### /#### /' "$work/3-sweep-k.md"
    echo "### The MLP's training on the per-cell histograms (SIFT capped at 500; the most promising settings at more than one seed)"
    echo
    cat "$work/6-mlp.md"
    echo
    echo "The MLP with \`--std-floor 30\` at seed 1, in full:"
    echo
    sed 's/^### /#### /' "$work/6-mlp-floor30-s1.md"
    echo "### holdout-sample gravel-classes (an independent renderer, 3 images per class, its own folds)"
    echo
    sed 's/^### /#### /' "$work/4-gravel.md"
    echo "<!-- classifier-table: end -->"
} >"$results"

# Replace what lies between the marks (the marks included) in FILE by the text of PART.
splice() {
    python3 - "$1" "$2" <<'EOF'
import re, sys
path, part = sys.argv[1], open(sys.argv[2]).read().rstrip("\n")
text = open(path).read()
pattern = re.compile(r"<!-- classifier-table: generated.*?<!-- classifier-table: end -->", re.S)
if not pattern.search(text):
    sys.exit(f"{path}: no classifier-table marks to write between")
open(path, "w").write(pattern.sub(lambda _: part, text, count=1))
EOF
}
splice "$here/docs/classifier.md" "$results"
# The README gets one row: the best model on the study's bag of words and on
# the 8x8 grid (over the tables measured on classes21), and the geometric method.
python3 - "$work" >"$work/readme.md" <<'EOF'
import re, sys
work = sys.argv[1]
def accuracies(name, label):
    """(row, model, accuracy, label) of every cell of NAME.md's accuracy table."""
    text = open(f"{work}/{name}.md").read()
    table = text.split("Accuracy (every image", 1)[1].split("\n\n", 2)[1]
    lines = [l.strip("|").split("|") for l in table.splitlines()]
    models = [m.strip() for m in lines[0][1:]]
    for cells in lines[2:]:
        for model, cell in zip(models, cells[1:]):
            yield cells[0].strip(), model, float(cell.strip().rstrip("%")), label
tables = [("1-classes21", "SIFT capped at 500"), ("2-uncapped", "SIFT uncapped")]
cells = [c for name, label in tables for c in accuracies(name, label)]
def best(row):
    r, model, acc, label = max((c for c in cells if c[0] == row), key=lambda c: c[2])
    return f"{acc:.1f} % ({model}, {label})"
geometric = re.search(r"\*\*([0-9.]+ %)\*\*", open(f"{work}/1-classes21.md").read()).group(1)
print("<!-- classifier-table: generated by bash bench/classifier-table.sh; do not edit by hand -->")
# the MLP's best training of step 7 by its mean over the seeds
# (over the variants run at more than one seed)
rows = [l.split("|") for l in open(f"{work}/6-mlp.md").read().splitlines()[2:]]
rows = [r for r in rows if sum(c.strip() != "—" for c in r[4:7]) > 1]
mlp = max(rows, key=lambda r: float(r[-2].strip().rstrip("%")))
seeds = sum(c.strip() != "—" for c in mlp[4:7])
mlp = f"{mlp[-2].strip()} ({mlp[2].strip()} grid, {mlp[3].strip()}, SIFT capped, mean of {seeds} seeds)"
print("| images, 3 folds | study's bag of words, best model | 8×8 grid, best model | MLP, best training | geometric |")
print("|---|---|---|---|---|")
print(f"| classes21 × 100 | {best('pure bag of words')} | {best('per-cell histograms, 8×8 grid')} | {mlp} | {geometric} |")
print("<!-- classifier-table: end -->")
EOF
splice "$here/README.md" "$work/readme.md"
echo "wrote docs/classifier.md and README.md's classifier table (from $work)"
