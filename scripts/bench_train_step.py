#!/usr/bin/env python3
"""Training-step and eval-forward benchmark: groundlab (candle) beside the PyTorch twin.

Runs, for each cell, our `train_step` bench and then (when a Python with torch and the twin's
folder are given or found) `torch_train_step.py` on the same configuration, alternately, and
prints a Markdown table with the ratios. Run it on an otherwise idle machine:

    python3 scripts/bench_train_step.py [--torch-python PY] [--twin ../shared/bench] [--out results.jsonl]
"""
import argparse, glob, json, os, subprocess, sys

CELLS = [  # (arch, hidden, layers, heads)
    ("transformer_ut", 256, 4, 8),
    ("transformer_tft", 256, 4, 4),
    ("lstm_flat", 512, 4, 4),
]

def our_bench(root):
    subprocess.run(["cargo", "bench", "-p", "groundlab-worker", "--bench", "train_step", "--no-run"],
                   cwd=root, check=True, stdout=subprocess.DEVNULL)
    exes = [p for p in glob.glob(os.path.join(root, "target/release/deps/train_step-*")) if not p.endswith(".d")]
    return max(exes, key=os.path.getmtime)

def run(cmd):
    """One timing as a dict; a run that fails (e.g. killed for memory) gives its error."""
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        why = "killed (out of memory?)" if p.returncode in (-9, 137) else f"exit {p.returncode}"
        return {"error": why, "median_ms": float("nan")}
    return json.loads(p.stdout.strip().splitlines()[-1])

def main():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ap = argparse.ArgumentParser()
    ap.add_argument("--torch-python", default=os.environ.get("TORCH_PYTHON", "python3"))
    ap.add_argument("--twin", default=os.path.join(root, "..", "shared", "bench"))
    ap.add_argument("--out", default=None)
    ap.add_argument("--batches", default="64,512")
    ap.add_argument("--skip", default="", help="comma list of arch:batch:mode cells to skip")
    ap.add_argument("--no-eval", action="store_true", help="skip the eval-forward cells")
    a = ap.parse_args()
    twin = os.path.join(a.twin, "torch_train_step.py")
    have_torch = os.path.exists(twin) and subprocess.run(
        [a.torch_python, "-c", "import torch"], capture_output=True).returncode == 0
    if not have_torch:
        print(f"note: no PyTorch twin ({twin}) or no torch in {a.torch_python}: timing ours only", file=sys.stderr)
    exe = our_bench(root)
    rows = []
    jobs = []
    for b in [int(x) for x in a.batches.split(",")]:
        for cell in CELLS:
            jobs.append((cell, b, False))
    if not a.no_eval:
        for cell in CELLS:
            jobs.append((cell, 512, True))
    skip = set(x for x in a.skip.split(",") if x)
    for (arch, h, l, heads), b, ev in jobs:
        if f"{arch}:{b}:{'eval' if ev else 'train'}" in skip:
            continue
        steps, warm = ("3", "1") if b <= 64 else ("2", "1")
        common = ["--arch", arch, "--hidden", str(h), "--layers", str(l), "--heads", str(heads), "--batch", str(b),
                  "--steps", steps, "--warmup", warm] + (["--eval"] if ev else [])
        ours = run([exe] + common)
        theirs = run([a.torch_python, twin] + common + ["--threads", "2"]) if have_torch else None
        rows.append((ours, theirs))
        for r in (ours, theirs):
            if r and a.out:
                with open(a.out, "a") as f:
                    f.write(json.dumps(r) + "\n")
        ours.update(arch=arch, hidden=h, layers=l, heads=heads, batch=b, mode="eval" if ev else "train")
        print(f"done {arch} B={b} {'eval' if ev else 'train'}: ours {ours['median_ms']:.0f} ms"
              + (f", torch {theirs['median_ms']:.0f} ms" if theirs else ""), file=sys.stderr, flush=True)
    print("| model | B | mode | ours ms | ours samples/s | ours cpu/wall | torch ms | torch samples/s | torch cpu/wall | ours / torch |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for o, t in rows:
        if "error" in o:
            ours = f"{o['error']} | – | –"
        else:
            ours = f"{o['median_ms']:.0f} | {o['samples_per_s']:.1f} | {o['cpu_per_wall']:.2f}"
        if t and "error" not in t:
            ratio = f"{o['median_ms'] / t['median_ms']:.2f}" if "error" not in o else "–"
            tm = f"{t['median_ms']:.0f} | {t['samples_per_s']:.1f} | {t['cpu_per_wall']:.2f} | {ratio}"
        else:
            tm = (t or {}).get("error", "–") + " | – | – | –"
        print(f"| {o['arch']} {o['hidden']}/{o['layers']}/{o['heads']} | {o['batch']} | {o['mode']} | {ours} | {tm} |")

if __name__ == "__main__":
    main()
