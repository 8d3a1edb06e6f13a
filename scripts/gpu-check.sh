#!/usr/bin/env bash
# The device check (docs/gpu.md): what a CUDA worker does on a real GPU, in one command.
#
#   scripts/gpu-check.sh build      here, with a Rust toolchain: the CUDA 12 worker, stripped,
#                                   into target/gpu-check/ (scripts/cuda-toolchain.sh 12 first)
#   scripts/gpu-check.sh run        on the GPU machine: no Rust, no network; needs nvidia-smi,
#                                   python3 with PyTorch (CUDA), and target/gpu-check/ carried
#                                   along with the checkout (about 25 MiB)
#
# `run` checks, on cuda:0, within about 8 minutes on one H100:
#   1. parity: every fixture's probabilities, loss and gradients against PyTorch's
#      (fixtures/parity; prob and loss 1e-5, gradients 1e-4 × max|g|);
#   2. 200-step training runs (UT, TFT, LSTM-flat at h 16, 2 layers, B 32, dropout on) whose
#      loss curves match the CPU runs of the same specs on the same machine within 1e-3;
#   3. training-step times at B = 512 of UT 256/4/8, TFT 256/4/4 and LSTM-flat 512/4, ours
#      and the PyTorch twin's (scripts/twin) on the same GPU, in the same command;
#   4. the GPU-hours of the paper's pipeline (592 runs × 150,000 steps) those times project.
# It prints a summary and writes summary.json, summary.md and the raw lines to
# ${OUT:-target/gpu-check/out}. Exit 0 only if 1 and 2 pass. GPU_CHECK_DEVICE=cpu runs the
# same steps on the CPU (to test this script where there is no GPU).
set -euo pipefail
cd "$(dirname "$0")/.."
here=$(pwd)
dir=target/gpu-check

build() {
  local tc=${GROUNDLAB_CUDA_TOOLCHAINS:-${XDG_CACHE_HOME:-$HOME/.cache}/groundlab}/cuda-12
  [[ -f $tc/env.sh ]] || bash scripts/cuda-toolchain.sh 12 "$tc"
  # shellcheck disable=SC1091
  source "$tc/env.sh"
  CARGO_TARGET_DIR=target/cuda cargo build --release --locked -p groundlab-worker --features cuda
  mkdir -p "$dir"
  strip -o "$dir/worker" target/cuda/release/worker
  {
    echo "built $(date -u +%Y-%m-%dT%H:%M:%SZ) from $(git rev-parse --short HEAD 2>/dev/null || echo '?')"
    nvcc --version | tail -1
    readelf -d "$dir/worker" | awk '/NEEDED/ {print "needs", $NF}'
  } > "$dir/BUILD"
  echo "$dir/worker: $(du -h "$dir/worker" | cut -f1); carry $dir to the GPU machine and run: scripts/gpu-check.sh run"
}

# The CUDA 12 libraries the worker links, from wherever this machine has them: a CUDA
# toolkit, or the NVIDIA wheels PyTorch installed.
cuda_libs() {
  local dirs=()
  for d in "${CUDA_HOME:-/usr/local/cuda}/lib64" /usr/local/cuda/lib64 /usr/lib/x86_64-linux-gnu; do
    [[ -d $d ]] && dirs+=("$d")
  done
  while IFS= read -r d; do dirs+=("$d"); done < <(python3 - <<'EOF' 2>/dev/null || true
import importlib.util, os, glob
spec = importlib.util.find_spec("nvidia")
for root in (spec.submodule_search_locations if spec else []):
    for lib in sorted(glob.glob(os.path.join(root, "*", "lib"))):
        print(lib)
EOF
  )
  local IFS=:
  echo "${dirs[*]}"
}

run() {
  local device=${GPU_CHECK_DEVICE:-cuda:0}
  local out=${OUT:-$dir/out}
  local worker=$here/$dir/worker
  [[ -x $worker ]] || { echo "gpu-check: no $dir/worker: run 'scripts/gpu-check.sh build' on a machine with Rust, and carry $dir" >&2; exit 2; }
  mkdir -p "$out"
  local work
  work=$(mktemp -d)
  trap 'rm -rf "$work"' RETURN
  local t_start=$SECONDS
  export LD_LIBRARY_PATH="$(cuda_libs)${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  local missing
  missing=$(ldd "$worker" | awk '/not found/ {print $1}' | tr '\n' ' ')
  if [[ -n $missing ]]; then
    echo "gpu-check: the worker's libraries are missing here: $missing(it is built against CUDA 12; see $dir/BUILD)" >&2
    exit 2
  fi
  local torch_device=cpu
  [[ $device == cuda* ]] && torch_device=cuda
  {
    echo "date: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
    echo "host: $(hostname), $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //')"
    [[ $torch_device == cuda ]] && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | sed 's/^/gpu: /'
    python3 -c "import torch; print('torch:', torch.__version__, 'cuda', torch.version.cuda, 'available', torch.cuda.is_available())" 2>&1 || echo "torch: not importable"
    cat "$dir/BUILD" 2>/dev/null | sed 's/^/worker: /'
  } | tee "$out/machine.txt"

  echo "== 1. parity on $device"
  local parity_ok=true
  "$worker" check parity --fixtures fixtures/parity --device "$device" > "$out/parity.jsonl" || parity_ok=false
  python3 - "$out/parity.jsonl" <<'EOF'
import json, sys
for l in open(sys.argv[1]):
    r = json.loads(l)
    print(f"  {r['fixture']:<26} prob {r['prob_diff']:.1e}  loss {r['loss_diff']:.1e}  grad {r['worst_grad_relative']:.1e}×max|g|  {'ok' if r['ok'] else 'OFF: ' + r['problems']}")
EOF

  echo "== 2. 200-step training runs on $device against the CPU"
  # UT, TFT and LSTM-flat at h = 16, 2 layers, B = 32, dropout on, the paper's lr: the size
  # of the composite-against-fused test (worker/tests/train.rs), where the CPU's two paths
  # agree to 1e-5. Larger models part sooner: a ReLU input within rounding of 0 flips between
  # two paths, and training amplifies it (TFT 64/2/4 at B = 128: 1.5e-2 by step 160, CPU).
  local curve_ok=true
  : > "$out/curves.jsonl"
  for arch in transformer_ut transformer_tft lstm_flat; do
    for tag in device cpu; do
      # The device run, then the CPU's (fused kernels). With GPU_CHECK_DEVICE=cpu the first
      # runs the composite path, which is what a GPU runs.
      local d=cpu kernels=fused
      [[ $tag == device ]] && d=$device && kernels=composite
      cat > "$work/$arch-$tag.toml" <<EOF
steps = 200
batch_size = 32
eval_every = 200
checkpoint_every = 200
log_every = 1
lr = 1e-4
positive_ratio = 0.5
device = "$d"
out_dir = "$work/$arch-$tag"
data_cache = "$work/data"
[model]
arch = "$arch"
hidden = 16
layers = 2
heads = 2
dropout = 0.1
[data]
min_positives = 2
obs_test_traces = 400
[eval]
test_size = 10
obs_test = false
hard_negatives = false
EOF
      local t0=$SECONDS
      GROUNDLAB_KERNELS=$kernels RAYON_NUM_THREADS=$(nproc) "$worker" train --config "$work/$arch-$tag.toml" > "$out/train-$arch-$tag.log" 2>&1
      echo "  $arch on $d (GROUNDLAB_KERNELS=$kernels): $((SECONDS - t0)) s"
      cp "$work/$arch-$tag/train_curve.csv" "$out/curve-$arch-$tag.csv"
    done
    python3 - "$arch" "$out/curve-$arch-device.csv" "$out/curve-$arch-cpu.csv" >> "$out/curves.jsonl" <<'EOF' || curve_ok=false
import csv, json, sys
a, b = ([float(r["mean_loss"]) for r in csv.DictReader(open(f))] for f in sys.argv[2:4])
assert len(a) == len(b) == 200, (len(a), len(b))
rel = [abs(x - y) / abs(y) for x, y in zip(a, b)]
worst = max(rel)
print(json.dumps({"arch": sys.argv[1], "steps": len(a), "worst_relative": worst, "at_step": rel.index(worst) + 1,
                  "first_loss": b[0], "last_loss": b[-1], "ok": worst <= 1e-3}))
sys.exit(0 if worst <= 1e-3 else 1)
EOF
  done
  python3 - "$out/curves.jsonl" <<'EOF'
import json, sys
for l in open(sys.argv[1]):
    r = json.loads(l)
    print(f"  {r['arch']:<16} worst relative difference {r['worst_relative']:.2e} at step {r['at_step']} (loss {r['first_loss']:.4f} → {r['last_loss']:.4f}): {'ok' if r['ok'] else 'OFF (limit 1e-3)'}")
EOF

  echo "== 3. training-step times at B = 512 on $device (ours, then PyTorch's)"
  : > "$out/steps.jsonl"
  # 20 timed steps after 5 untimed (GPU_CHECK_STEPS, GPU_CHECK_WARMUP: fewer for a CPU try).
  local timed=${GPU_CHECK_STEPS:-20} warmup=${GPU_CHECK_WARMUP:-5}
  local cells=("transformer_ut 256 4 8" "transformer_tft 256 4 4" "lstm_flat 512 4 1")
  for c in "${cells[@]}"; do
    read -r arch h l heads <<< "$c"
    "$worker" check step-time --arch "$arch" --hidden "$h" --layers "$l" --heads "$heads" \
      --batch 512 --steps "$timed" --warmup "$warmup" --device "$device" >> "$out/steps.jsonl"
    if python3 -c "import torch" 2>/dev/null; then
      python3 scripts/twin/torch_train_step.py --arch "$arch" --hidden "$h" --layers "$l" --heads "$heads" \
        --batch 512 --steps "$timed" --warmup "$warmup" --device "$torch_device" --threads "$(nproc)" \
        | sed 's/^{/{"impl": "pytorch", /' >> "$out/steps.jsonl"
    else
      echo "  SKIPPED the PyTorch twin: torch is not importable" >&2
    fi
  done

  echo "== 4. summary"
  python3 - "$out" "$device" "$parity_ok" "$curve_ok" $((SECONDS - t_start)) <<'EOF'
import json, os, sys
out, device, parity_ok, curve_ok, secs = sys.argv[1], sys.argv[2], sys.argv[3] == "true", sys.argv[4] == "true", int(sys.argv[5])
lines = [json.loads(l) for l in open(os.path.join(out, "steps.jsonl"))]
def t(impl, arch):
    for r in lines:
        if r.get("impl", "").startswith(impl) and r["arch"] == arch:
            return r["median_ms"]
rows, proj = [], {}
for arch, label in [("transformer_ut", "UT 256/4/8"), ("transformer_tft", "TFT 256/4/4"), ("lstm_flat", "LSTM-flat 512/4")]:
    ours, torch = t("groundlab", arch), t("pytorch", arch)
    ratio = f"{ours / torch:.2f}" if ours and torch else "n/a"
    rows.append(f"| {label} | {ours:.1f} | {torch:.1f} | {ratio} |" if torch else f"| {label} | {ours:.1f} | n/a | n/a |")
    proj[arch] = (ours, torch)
# The paper's pipeline: 432 search runs + 160 retraining runs, the 8 architectures in equal
# shares (74 runs each), 150,000 steps at B = 512. UT and UT-WA at the UT's step time; the
# two-stage Transformers (SFT, TFT and their WA forms) at the TFT's; both LSTMs at LSTM-flat's.
# Training steps only: evaluation is not counted.
weights = {"transformer_ut": 2, "transformer_tft": 4, "lstm_flat": 2}
def hours(k):
    ms = [proj[a][k] for a in weights]
    if any(m is None for m in ms):
        return None
    return sum(74 * 150_000 * w * proj[a][k] / 1e3 / 3600 for a, w in weights.items())
ours_h, torch_h = hours(0), hours(1)
curves = [json.loads(l) for l in open(os.path.join(out, "curves.jsonl"))]
worst_curve = max(c["worst_relative"] for c in curves)
summary = {"device": device, "parity_ok": parity_ok, "curves": curves,
           "step_ms": {a: {"ours": o, "pytorch": p} for a, (o, p) in proj.items()},
           "paper_pipeline_gpu_hours": {"ours": ours_h, "pytorch": torch_h, "runs": 592, "steps": 150_000},
           "seconds": secs}
json.dump(summary, open(os.path.join(out, "summary.json"), "w"), indent=1)
md = [f"device check on {device} ({secs} s): parity {'ok' if parity_ok else 'OFF'}, 200-step curves of "
      f"{len(curves)} architectures at most {worst_curve:.2e} relative to the CPU ({'ok' if curve_ok else 'OFF'})", "",
      "| cell (B = 512, train step) | ours ms | PyTorch ms | ours / PyTorch |", "|---|---|---|---|", *rows, "",
      f"paper pipeline (592 runs × 150,000 steps, training only): ours {ours_h:,.0f} {'GPU' if device.startswith('cuda') else 'CPU'}-hours" +
      (f", PyTorch {torch_h:,.0f}" if torch_h else "") + " (the paper reports 22,000 V100-hours)"]
open(os.path.join(out, "summary.md"), "w").write("\n".join(md) + "\n")
print("\n".join(md))
EOF
  [[ $parity_ok == true && $curve_ok == true ]]
}

case ${1:-} in
  build) build ;;
  run) run ;;
  *) echo "usage: scripts/gpu-check.sh build|run" >&2; exit 2 ;;
esac
