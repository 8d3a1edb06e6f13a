#!/usr/bin/env python3
"""Training-step and eval-forward benchmark: groundlab (candle) beside the PyTorch twin.

Runs, for each cell, our `train_step` bench and then (when a Python with torch and the twin's
folder are given or found) `torch_train_step.py` on the same configuration, alternately, and
prints a Markdown table with the ratios. Run it on an otherwise idle machine:

    python3 scripts/bench_train_step.py [--torch-python PY] [--twin scripts/twin] [--out results.jsonl]
                                        [--before OLD_TRAIN_STEP_EXE] [--pairs-per-trace K]
                                        [--rounds N] [--only arch:batch:mode,...]

`--procs N` instead runs N one-thread processes of each side at once (the sweep's layout:
one compute thread per worker, a worker per core) and reports the time per step divided by
N, i.e. the machine's training throughput, for the cells given.

`--pairs-per-trace K` adds, after each eval cell, our eval forward as the evaluation runs it:
its 512 pairs on 512 / K distinct traces, whose trace side runs once per trace. PyTorch's
evaluation runs the plain forward whatever the pairs share, so its time is the same cell's.

`--rounds N` times each cell N times over, ours and PyTorch's alternately, and gives each
cell's median of the N ratios (each ours / PyTorch of neighbouring runs, so that the VM's
drift cancels within a round) with their range; the time columns are medians. `--only`
restricts the run to the cells named (e.g. `transformer_tft:512:train`).

`--before` times an older build of our bench binary in the same cells, alternately with the
current one, for before/after figures from one run. The GEMM yardstick (candle's matmul on
2048³) is measured at the start and at the end, and, in a run of its own beside each round's
timed one, once after each training step (`train_step --share`); the table gives each step's
GEMM FLOP rate as a share of the reading just after it (each round's median; the median of
the rounds, and their range). The FMA peak is measured at the start and the end too
(`train_step --peak`: multiply-adds held in registers on the widest vector unit the CPU has,
AVX-512 where it has it, the fastest any f32 arithmetic runs here; never taken below the
yardstick, and flagged if it reads below it), and a second table divides each cell's GEMM
FLOPs by it: a floor under the step's time that no kernel can go below, and that floor as a share of PyTorch's time (above 0.5, a target of
0.5 × PyTorch cannot be met on this machine by any implementation that does the model's
arithmetic). Every table opens with the machine: the CPU's model, the instruction set our
kernels dispatched to (`kernels::isa()`) and the probe's.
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

def machine_line(peak, layout=None):
    """The line every table opens with: the CPU, the ISA our kernels dispatched to, the probe's,
    and how the cells ran (`layout`; by default each side on the probe's thread count)."""
    return (f"Machine: {peak.get('cpu', '?')}; our kernels: {peak.get('kernels_isa', '?')}; "
            f"FMA probe: {peak.get('isa', '?')}; " + (layout or f"{peak.get('threads', '?')} threads a side"))

def run(cmd):
    """One timing as a dict; a run that fails (e.g. killed for memory) gives its error."""
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        why = "killed (out of memory?)" if p.returncode in (-9, 137) else f"exit {p.returncode}"
        return {"error": why, "median_ms": float("nan")}
    return json.loads(p.stdout.strip().splitlines()[-1])

def run_together(cmds, env):
    """Starts the commands at once, waits for all; each one's timing dict."""
    ps = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env) for c in cmds]
    out = []
    for p in ps:
        so, _ = p.communicate()
        out.append(json.loads(so.strip().splitlines()[-1]) if p.returncode == 0 else {"error": f"exit {p.returncode}"})
    return out

def throughput(exe, torch, twin, cells, n):
    """`n` one-thread processes per side at once, ours then PyTorch's, cell by cell."""
    env1 = dict(os.environ, RAYON_NUM_THREADS="1", OMP_NUM_THREADS="1")
    print(machine_line(run([exe, "--peak"]), f"{n} one-thread processes a side at once"))
    print()
    print(f"| model | B | ours: {n} × 1 thread, ms per step / {n} | PyTorch: {n} × 1 thread, ms / {n} | ours / PyTorch |")
    print("|---|---:|---:|---:|---:|")
    for (arch, h, l, heads), b in cells:
        common = ["--arch", arch, "--hidden", str(h), "--layers", str(l), "--heads", str(heads), "--batch", str(b),
                  "--steps", "3", "--warmup", "1" if b <= 64 else "2"]
        ours = run_together([[exe] + common] * n, env1)
        theirs = run_together([[torch, twin] + common + ["--threads", "1"]] * n, env1) if torch else []
        med = lambda rs: sum(r["median_ms"] for r in rs) / len(rs) / n if rs and all("error" not in r for r in rs) else float("nan")
        o, t = med(ours), med(theirs)
        print(f"| {arch} {h}/{l}/{heads} | {b} | {o:.0f} | {t:.0f} | {o / t:.2f} |", flush=True)

def main():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ap = argparse.ArgumentParser()
    ap.add_argument("--torch-python", default=os.environ.get("TORCH_PYTHON", "python3"))
    ap.add_argument("--twin", default=os.path.join(root, "scripts", "twin"))
    ap.add_argument("--out", default=None, help="append every run as a JSON line (with its round and side: before, ours, theirs, shared)")
    ap.add_argument("--batches", default="64,512")
    ap.add_argument("--skip", default="", help="comma list of arch:batch:mode cells to skip")
    ap.add_argument("--only", default="", help="comma list of arch:batch:mode cells to run (all if empty)")
    ap.add_argument("--rounds", type=int, default=1, help="times each cell over, alternately; median ratio")
    ap.add_argument("--no-eval", action="store_true", help="skip the eval-forward cells")
    ap.add_argument("--before", default=None, help="an older train_step binary to time alongside")
    ap.add_argument("--pairs-per-trace", type=int, default=0,
                    help="also time each eval cell with its pairs on 512 / K distinct traces")
    ap.add_argument("--gemm-bound", action="store_true",
                    help="also replay each training cell's GEMM calls alone (train_step --gemm-bound): "
                         "the time its GEMMs take at their best, against the floor")
    ap.add_argument("--procs", type=int, default=0,
                    help="run this many one-thread processes per side at once; report ms per step / procs")
    a = ap.parse_args()
    twin = os.path.join(a.twin, "torch_train_step.py")
    have_torch = os.path.exists(twin) and subprocess.run(
        [a.torch_python, "-c", "import torch"], capture_output=True).returncode == 0
    if not have_torch:
        print(f"note: no PyTorch twin ({twin}) or no torch in {a.torch_python}: timing ours only", file=sys.stderr)
    exe = our_bench(root)
    if a.procs:
        cells = [(c, int(b)) for b in a.batches.split(",") for c in CELLS]
        throughput(exe, a.torch_python if have_torch else None, twin, cells, a.procs)
        return
    gemm = [run([exe, "--gemm", "2048,2048,2048"])]
    fma = [run([exe, "--peak"])]
    rows = []
    jobs = []
    for b in [int(x) for x in a.batches.split(",")]:
        for cell in CELLS:
            jobs.append((cell, b, False))
    if not a.no_eval:
        for cell in CELLS:
            jobs.append((cell, 512, True))
    skip = set(x for x in a.skip.split(",") if x)
    only = set(x for x in a.only.split(",") if x)
    med = lambda xs: sorted(xs)[len(xs) // 2] if len(xs) % 2 else sum(sorted(xs)[len(xs) // 2 - 1:len(xs) // 2 + 1]) / 2
    ok = lambda r: r is not None and "error" not in r
    for (arch, h, l, heads), b, ev in jobs:
        name = f"{arch}:{b}:{'eval' if ev else 'train'}"
        if name in skip or (only and name not in only):
            continue
        # Large cells: the first steps of a process fault its memory in (minutes of system
        # time on a VM whose host reclaims freed guest pages), so two warm-ups, median of 3.
        steps, warm = ("3", "1") if b <= 64 else ("3", "2")
        common = ["--arch", arch, "--hidden", str(h), "--layers", str(l), "--heads", str(heads), "--batch", str(b),
                  "--steps", steps, "--warmup", warm] + (["--eval"] if ev else [])
        runs = {"before": [], "ours": [], "theirs": [], "shared": []}
        for rnd in range(a.rounds):
            this = {
                "before": run([a.before] + common) if a.before else None,
                "ours": run([exe] + common),
                "theirs": run([a.torch_python, twin] + common + ["--threads", "2"]) if have_torch else None,
                "shared": run([exe] + common + ["--pairs-per-trace", str(a.pairs_per_trace)])
                if ev and a.pairs_per_trace else None,
            }
            # The GEMM share: a run of the same steps, each followed by one yardstick
            # product (`--share`; on a VM whose speed drifts by half within a minute, a
            # share against readings minutes apart measures the drift as much as the step),
            # apart from the timed run, whose steps then follow no product of another size.
            if not ev:
                sh = run([exe] + common + ["--share"])
                if ok(sh) and ok(this["ours"]) and sh.get("share_of_yardstick"):
                    this["ours"]["share_of_yardstick"] = sh["share_of_yardstick"]
            for k, r in this.items():
                if r is None:
                    continue
                # Which binary: the `--before` build prints the same `impl` as ours.
                r["round"], r["side"] = rnd, k
                runs[k].append(r)
                if a.out:
                    with open(a.out, "a") as f:
                        f.write(json.dumps(r) + "\n")
            print(f"done {name} round {rnd + 1}/{a.rounds}: ours {this['ours']['median_ms']:.0f} ms"
                  + (f", torch {this['theirs']['median_ms']:.0f} ms" if this["theirs"] else ""), file=sys.stderr, flush=True)

        def summary(key, mode):
            """The cell's row for `runs[key]`: medians, and the median ratio to PyTorch per round."""
            rs = runs[key]
            good = [r for r in rs if ok(r)]
            if not good:
                return dict(rs[0] if rs else {"error": "no run"}, arch=arch, hidden=h, layers=l, heads=heads, batch=b, mode=mode)
            row = dict(good[0], median_ms=med([r["median_ms"] for r in good]),
                       samples_per_s=med([r["samples_per_s"] for r in good]),
                       cpu_per_wall=med([r["cpu_per_wall"] for r in good]))
            if all("gemm_gflops" in r for r in good):
                row["gemm_gflops"] = med([r["gemm_gflops"] for r in good])
            shares = [r["share_of_yardstick"]["median"] for r in good if r.get("share_of_yardstick")]
            if shares:
                row["shares"] = shares
            ratios = [o["median_ms"] / t["median_ms"] for o, t in zip(rs, runs["theirs"]) if ok(o) and ok(t)]
            if ratios:
                row["ratios"] = ratios
            row.update(arch=arch, hidden=h, layers=l, heads=heads, batch=b, mode=mode)
            return row

        theirs = summary("theirs", "") if runs["theirs"] else None
        before = summary("before", "") if runs["before"] else None
        row = summary("ours", "eval" if ev else "train")
        if a.gemm_bound and not ev:
            gb = run([exe] + common + ["--gemm-bound"])
            if ok(gb) and gb.get("gemm_alone"):
                row["gemm_alone"] = dict(gb["gemm_alone"], step_ms=gb["median_ms"])
                if a.out:
                    with open(a.out, "a") as f:
                        f.write(json.dumps(dict(gb, side="bound")) + "\n")
        rows.append((row, theirs, before))
        if runs["shared"]:
            rows.append((summary("shared", f"eval, {a.pairs_per_trace} pairs per trace"), theirs, None))
    gemm.append(run([exe, "--gemm", "2048,2048,2048"]))
    fma.append(run([exe, "--peak"]))
    peak = sum(g.get("gflops", 0) for g in gemm) / len(gemm)
    print(f"GEMM yardstick (candle matmul 2048³): {gemm[0].get('gflops', 0):.0f} GFLOP/s at the start, "
          f"{gemm[1].get('gflops', 0):.0f} at the end")
    # The ceiling is the best reading: a floor computed from it is the lowest it can be.
    ceiling = max(f.get("gflops", 0) for f in fma)
    for when, f in zip(("start", "end"), fma):
        threads = ", ".join(f"{n} threads {g:.0f}" for n, g in f.get("isas", [{}])[0].get("by_threads", []))
        print(f"FMA peak at the {when} (train_step --peak, {f.get('isa', '?')}, {f.get('chains', '?')} chains "
              f"a thread): {threads} GFLOP/s; the yardstick in the same run {f.get('yardstick_gflops', 0):.0f}"
              + (" — the probe read BELOW the yardstick: the ceiling is the yardstick's" if f.get("below_yardstick") else ""))
    print()
    print(machine_line(fma[0]))
    print()
    # One ratio as is; several as their median and range.
    spread = lambda rs: "–" if not rs else f"{rs[0]:.2f}" if len(rs) == 1 else f"{med(rs):.2f} ({min(rs):.2f}–{max(rs):.2f})"
    print("| model | B | mode | before ms | before / torch | ours ms | ours samples/s | ours cpu/wall | GEMM GFLOP/s (share of the yardstick beside each step: median of the rounds, their range) | torch ms | torch samples/s | torch cpu/wall | ours / torch |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for o, t, bf in rows:
        if "error" in o:
            ours = f"{o['error']} | – | –"
        else:
            ours = f"{o['median_ms']:.0f} | {o['samples_per_s']:.1f} | {o['cpu_per_wall']:.2f}"
        if t and "error" not in t:
            ratio = spread(o.get("ratios")) if "error" not in o else "–"
            tm = f"{t['median_ms']:.0f} | {t['samples_per_s']:.1f} | {t['cpu_per_wall']:.2f} | {ratio}"
        else:
            tm = (t or {}).get("error", "–") + " | – | – | –"
        if bf and "error" not in bf:
            bft = f"{bf['median_ms']:.0f} | " + (spread(bf.get("ratios")) if t and "error" not in t else "–")
        else:
            bft = (bf or {}).get("error", "–") + " | –"
        # Each round's median share against the yardstick beside each step; the start/end
        # mean only where a cell has no such reading.
        if o.get("shares"):
            sh = o["shares"]
            rate = (f"{o['gemm_gflops']:.0f} ({med(sh):.0%}" + (f", {min(sh):.0%}–{max(sh):.0%}" if len(sh) > 1 else "") + ")")
        elif "gemm_gflops" in o and peak:
            rate = f"{o['gemm_gflops']:.0f} ({o['gemm_gflops'] / peak:.0%} of the start/end mean)"
        else:
            rate = "–"
        print(f"| {o['arch']} {o['hidden']}/{o['layers']}/{o['heads']} | {o['batch']} | {o['mode']} | {bft} | {ours} | {rate} | {tm} |")
    if ceiling:
        print()
        print(f"Floor at the FMA peak ({ceiling:.0f} GFLOP/s): the cell's GEMM FLOPs alone at the fastest rate "
              "this machine's cores multiply-add")
        print()
        print(machine_line(fma[0]))
        print()
        print("| model | B | mode | GEMM GFLOP per step | floor ms | torch ms | floor / torch |")
        print("|---|---|---|---:|---:|---:|---:|")
        for o, t, _ in rows:
            if "error" in o or "gemm_gflop_per_step" not in o:
                continue
            floor = o["gemm_gflop_per_step"] / ceiling * 1e3
            tm, share = ((f"{t['median_ms']:.0f}", f"{floor / t['median_ms']:.2f}")
                         if t and "error" not in t else ("–", "–"))
            print(f"| {o['arch']} {o['hidden']}/{o['layers']}/{o['heads']} | {o['batch']} | {o['mode']} "
                  f"| {o['gemm_gflop_per_step']:.1f} | {floor:.0f} | {tm} | {share} |")

    bound = [o for o, _, _ in rows if o.get("gemm_alone")]
    if bound:
        print()
        print("The cell's GEMM calls replayed alone (train_step --gemm-bound: one step's calls recorded, each "
              "replayed on hot buffers of its own, a one-thread call as one copy a thread side by side, its best "
              "rate of five runs over the best of the five FMA-probe readings between them): the step's GEMMs alone in "
              "floors, a lower bound for any step that makes these calls")
        print()
        print(machine_line(fma[0]))
        print()
        print("| model | B | GEMM calls (distinct) | GEMMs alone ms | floor ms (probe GFLOP/s) | alone / floor "
              "| that run's step ms | step / alone | the call that takes most of it |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---|")
        for o in bound:
            g = o["gemm_alone"]
            t = (g.get("top") or [{}])[0]
            print(f"| {o['arch']} {o['hidden']}/{o['layers']}/{o['heads']} | {o['batch']} | {g['calls']} ({g['distinct']}) "
                  f"| {g['ms']:.0f} | {g['floor_ms']:.0f} ({g['peak_gflops']:.0f}) | {g['over_floor']:.2f} "
                  f"| {g['step_ms']:.0f} | {g['step_over_alone']:.2f} "
                  f"| {t.get('call', '–')} × {t.get('calls', 0)}: {t.get('share_of_alone', 0):.0%}, "
                  f"at {t.get('of_the_peak', 0):.0%} of the peak |")

if __name__ == "__main__":
    main()
