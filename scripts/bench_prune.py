#!/usr/bin/env python3
"""The pruning benchmark (issue 28): a scaled-down search run twice on local workers, once
as its grid says (with [prune]) and once without the [prune] table, each into its own
database and runs directory (sharing the dataset cache). Prints, for both: the steps the
jobs trained, the wall time, and each architecture's selected configuration (the best mean
over its seeds of the final evaluation's mean category F1 on the random split, among the
configurations trained to the end); then whether the selections agree and the pruned
sweep's share of the steps. Target: the same selection for <= 40 % of the steps.

    python3 scripts/bench_prune.py [--grid experiments/bench/prune_search.toml]
        [--out /tmp/groundlab-bench-prune] [--workers 2] [--bin target/release]
        [--set prune.metric=loss ...] [--reuse-full] [--name pruned-loss]

--set passes settings over the grid to the pruned sweep only (the unpruned one has no
[prune] table); --reuse-full takes the unpruned sweep's figures from an earlier run into the
same --out (its database and full.json) instead of training it again; --name names the
pruned sweep's database and figures in --out (default `pruned`), so that variants of the
pruning (--set prune.evidence=0.05, --set prune.metric=loss) keep theirs side by side.

--full-from-pruned runs the pruned sweep first and then obtains the unpruned one by running
the grid without [prune] on a copy of the pruned sweep's database and on its runs directory:
every stopped job trains on from its rung checkpoint, and a job stopped at its rungs and
resumed ends with exactly the numbers of one that never stopped (worker/tests/train.rs,
`a_run_stopped_at_its_rungs_and_resumed_ends_as_one_that_never_stopped`), so the unpruned
search costs only the steps the pruned one did not train. Its wall time is then the pruned
sweep's plus the continuation's (both printed). For grids too long to train twice.
--summary-only reprints the comparison from the figures a finished run saved in --out.
"""
import argparse, json, os, random, re, sqlite3, subprocess, sys, time
from collections import defaultdict

def run(cmd, **kw):
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-4000:]}")
    return r

def export(coord, db, what):
    r = run([coord, "export", "--db", db, "--sweep", "all", "--what", what, "--format", "json"])
    return json.loads(r.stdout)

def remove_db(db):
    """An earlier run's database, with its WAL and shared-memory files."""
    for ext in ("", "-wal", "-shm"):
        if os.path.exists(db + ext):
            os.remove(db + ext)

def sweep(coord, worker, grid, out, name, workers, sets=(), reuse=False):
    db = os.path.join(out, f"{name}.db")
    saved = os.path.join(out, f"{name}.json")
    if reuse and os.path.exists(saved):
        return json.load(open(saved))
    remove_db(db)
    runs = os.path.join(out, f"runs-{name}")
    if os.path.exists(runs):
        subprocess.run(["rm", "-rf", runs], check=True)
    wall = run_sweep(coord, worker, grid, db, runs, out, workers, sets)
    r = analyse(coord, db, grid, wall)
    json.dump(r, open(saved, "w"))
    return r

def run_sweep(coord, worker, grid, db, runs, out, workers, sets=()):
    """One `coordinator sweep` on local workers, the dataset cache shared in --out; its wall
    time in seconds."""
    t0 = time.time()
    run([coord, "sweep", grid, *sets, "--db", db, "--workers", str(workers), "--worker-bin", worker,
         "--runs-dir", runs, "--data-cache", os.path.join(out, "data"), "--no-report"])
    return time.time() - t0

def continue_unpruned(coord, worker, unpruned, out, name, workers, pruned):
    """The unpruned search from the pruned one: the grid without [prune] on a copy of the
    pruned sweep's database, in its runs directory (its figures are already in <name>.json)."""
    db = os.path.join(out, "full.db")
    remove_db(db)
    # The coordinator has exited: its database is whole in the main file once the WAL is
    # folded in, which sqlite3's backup does from a consistent snapshot.
    src = sqlite3.connect(pruned["db"])
    dst = sqlite3.connect(db)
    src.backup(dst)
    dst.close()
    src.close()
    rest = run_sweep(coord, worker, unpruned, db, os.path.join(out, f"runs-{name}"), out, workers)
    r = analyse(coord, db, unpruned, pruned["wall_s"] + rest)
    r["continuation_wall_s"] = rest
    json.dump(r, open(os.path.join(out, "full.json"), "w"))
    print(f"unpruned search from the pruned one: continuation wall {rest:.0f} s after the pruned "
          f"sweep's {pruned['wall_s']:.0f} s")
    return r

def config_scores(coord, db):
    """(arch, hidden, lr) -> each seed's final mean category F1 on the random split, for the
    configurations trained to the end; and the sweep's jobs."""
    jobs = export(coord, db, "jobs")
    groups = export(coord, db, "groups")
    last = {}
    for g in groups:
        last[g["job_id"]] = max(last.get(g["job_id"], 0), g["step"])
    per_job = defaultdict(list)
    for g in groups:
        if g["step"] == last[g["job_id"]] and g["test_set"] == "random":
            per_job[g["job_id"]].append(g["f1"])
    by_config = defaultdict(list)
    for j in jobs:
        if j["status"] in ("completed", "collapsed") and j["job_id"] in per_job:
            f = per_job[j["job_id"]]
            by_config[(j["arch"], j["hidden"], j["lr"])].append(sum(f) / len(f))
    return by_config, jobs

def stability(by_config, draws=10000, seed=28):
    """How often each architecture's selection repeats when every configuration's seeds are
    resampled with replacement (a bootstrap of the search itself): the share of agreement a
    second unpruned search with fresh seeds can be expected to reach, pruning or not."""
    rng = random.Random(seed)
    archs = sorted({k[0] for k in by_config})
    mean = lambda v: sum(v) / len(v)
    out = {}
    for arch in archs:
        configs = {k: v for k, v in by_config.items() if k[0] == arch}
        chosen = max(configs, key=lambda k: mean(configs[k]))
        same = 0
        for _ in range(draws):
            best = max(configs, key=lambda k: mean([rng.choice(configs[k]) for _ in configs[k]]))
            same += best == chosen
        out[arch] = same / draws
    return out

def analyse(coord, db, grid, wall):
    """A finished sweep's figures: steps trained and asked, wall time, each architecture's
    selected configuration."""
    by_config, jobs = config_scores(coord, db)
    steps = sum(j["steps_done"] or 0 for j in jobs)
    asked = len(jobs) * int(re.search(r"^steps = (\d+)", open(grid).read(), re.M).group(1))
    best = {}
    for (arch, h, lr), v in by_config.items():
        m = sum(v) / len(v)
        if arch not in best or m > best[arch][2]:
            best[arch] = (h, lr, m, len(v))
    statuses = defaultdict(int)
    for j in jobs:
        statuses[j["status"]] += 1
    return {"db": db, "wall_s": wall, "steps": steps, "asked": asked,
            "best": {k: list(v) for k, v in best.items()}, "statuses": dict(statuses)}

def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", default="experiments/bench/prune_search.toml")
    ap.add_argument("--out", default="/tmp/groundlab-bench-prune")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--bin", default="target/release")
    ap.add_argument("--set", action="append", default=[], dest="sets")
    ap.add_argument("--reuse-full", action="store_true")
    ap.add_argument("--summary-only", action="store_true",
                    help="only the comparison, from the figures an earlier run saved in --out")
    ap.add_argument("--full-from-pruned", action="store_true",
                    help="the unpruned search as the pruned one trained on without [prune]")
    ap.add_argument("--name", default="pruned", help="the pruned sweep's files in --out")
    ap.add_argument("--stability-only", action="store_true",
                    help="only the bootstrap stability of an earlier unpruned run's selection")
    ap.add_argument("--rung-scan", action="store_true",
                    help="offline, on an earlier unpruned run: for one rung at each logged step, "
                         "whether the configuration with the lowest mean training loss there is "
                         "the one the full search selects, and the steps one such rung costs")
    ap.add_argument("--chance-scan", action="store_true",
                    help="offline, on an earlier unpruned run: for each configuration, the first "
                         "logged step at which its seeds' mean training loss is 0.005 below ln 2 "
                         "(the constant predictor's at half the pairs positive): before it, a rung "
                         "ranks configurations that have learned nothing yet")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    coord, worker = os.path.join(a.bin, "coordinator"), os.path.join(a.bin, "worker")
    if a.stability_only:
        by_config, _ = config_scores(coord, os.path.join(a.out, "full.db"))
        print_stability(by_config)
        return
    if a.rung_scan:
        rung_scan(coord, os.path.join(a.out, "full.db"), a.grid)
        return
    if a.chance_scan:
        chance_scan(coord, os.path.join(a.out, "full.db"))
        return
    text = open(a.grid).read()
    table = re.search(r"^\[prune\]\s*$", text, re.M)
    if not table:
        sys.exit(f"{a.grid}: no [prune] table")
    # The table is the file's last: everything before it is the same grid unpruned.
    unpruned = os.path.join(a.out, "unpruned.toml")
    open(unpruned, "w").write(text[: table.start()])
    if a.summary_only:
        full = json.load(open(os.path.join(a.out, "full.json")))
        pruned = json.load(open(os.path.join(a.out, f"{a.name}.json")))
        summarise(coord, full, pruned, a.sets)
        return
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    print(f"machine: {cpu}, {os.cpu_count()} cores; {a.workers} workers; grid {a.grid}")
    # A dry run first: it generates the shared dataset (so that neither sweep's wall time
    # includes it) and gives the estimate, with and without the pruning, to set beside
    # what the sweeps measure.
    est = run([coord, "sweep", a.grid, "--dry-run", "--db", os.path.join(a.out, "estimate.db"),
               "--workers", str(a.workers), "--worker-bin", worker,
               "--data-cache", os.path.join(a.out, "data")])
    for l in est.stdout.splitlines():
        if "compute" in l or "pruning" in l:
            print(l)
    if a.full_from_pruned:
        pruned = sweep(coord, worker, a.grid, a.out, a.name, a.workers, sets=a.sets)
        full = continue_unpruned(coord, worker, unpruned, a.out, a.name, a.workers, pruned)
    else:
        full = sweep(coord, worker, unpruned, a.out, "full", a.workers, reuse=a.reuse_full)
        pruned = sweep(coord, worker, a.grid, a.out, a.name, a.workers, sets=a.sets)
    summarise(coord, full, pruned, a.sets)

def summarise(coord, full, pruned, sets):
    if sets:
        print(f"settings over the pruned grid: {' '.join(sets)}")
    for name, r in (("without [prune]", full), ("with [prune]", pruned)):
        r["best"] = {k: tuple(v) for k, v in r["best"].items()}
        sel = ", ".join(f"{arch} h{h} lr{lr:g} (F1 {m:.3f}, n {n})" for arch, (h, lr, m, n) in sorted(r["best"].items()))
        print(f"{name}: {r['steps']} of {r['asked']} steps ({100 * r['steps'] / r['asked']:.1f} %), "
              f"wall {r['wall_s']:.0f} s, jobs {r['statuses']}; selected: {sel}")
    full_scores = config_scores(coord, full["db"])[0]
    print_stability(full_scores)
    print_regret(full_scores, full["best"], pruned["best"])
    same = all(list(full["best"].get(k, (None, None))[:2]) == list(pruned["best"].get(k, (None, None))[:2])
               for k in set(full["best"]) | set(pruned["best"]))
    share = pruned["steps"] / full["steps"]
    print(f"same selection: {'yes' if same else 'NO'}; pruned steps / unpruned steps = {share:.3f}; "
          f"wall ratio {pruned['wall_s'] / full['wall_s']:.3f}"
          + (f" (the unpruned wall: the pruned sweep's and the continuation's {full['continuation_wall_s']:.0f} s)"
             if "continuation_wall_s" in full else ""))
    ok = same and share <= 0.40
    print(f"target (same selection, <= 40 % of the steps): {'met' if ok else 'NOT met'}")
    sys.exit(0 if ok else 1)

def rung_scan(coord, db, grid):
    """One rung at step r, the loss metric, one configuration of four promoted per
    architecture (ASHA's third, at least one): is the promoted one the search's selection?"""
    by_config, jobs = config_scores(coord, db)
    mean = lambda v: sum(v) / len(v)
    chosen = {}
    for k, v in by_config.items():
        if k[0] not in chosen or mean(v) > mean(by_config[chosen[k[0]]]):
            chosen[k[0]] = k
    cfg = {j["job_id"]: (j["arch"], j["hidden"], j["lr"]) for j in jobs}
    loss = defaultdict(dict)
    for c in export(coord, db, "curves"):
        loss[c["job_id"]][c["step"]] = c["loss"]
    total = int(re.search(r"^steps = (\d+)", open(grid).read(), re.M).group(1))
    n_jobs, per_config = len(jobs), len(jobs) // len(by_config)
    steps = sorted({s for l in loss.values() for s in l if s < total})
    for r in steps:
        at = defaultdict(list)
        for j, l in loss.items():
            at[cfg[j]].append(l[max(s for s in l if s <= r)])
        same = []
        for arch, k in sorted(chosen.items()):
            cs = {c: mean(v) for c, v in at.items() if c[0] == arch}
            same.append(f"{arch} {'same' if min(cs, key=cs.get) == k else 'DIFFERENT'}")
        cost = n_jobs * r + len(chosen) * per_config * (total - r)
        print(f"rung {r}: {100 * cost / (n_jobs * total):.1f} % of the steps; " + ", ".join(same))

def chance_scan(coord, db):
    """The first logged step at which each configuration's mean training loss over its seeds
    is 0.005 below ln 2."""
    import math
    _, jobs = config_scores(coord, db)
    cfg = {j["job_id"]: (j["arch"], j["hidden"], j["lr"]) for j in jobs}
    at = defaultdict(lambda: defaultdict(list))
    for c in export(coord, db, "curves"):
        at[cfg[c["job_id"]]][c["step"]].append(c["loss"])
    for k in sorted(at):
        below = [s for s in sorted(at[k]) if sum(at[k][s]) / len(at[k][s]) < math.log(2) - 0.005]
        print(f"{k[0]} h{k[1]} lr{k[2]:g}: " + (f"loss under ln 2 − 0.005 from step {below[0]}" if below else "loss never under ln 2 − 0.005"))

def print_stability(by_config):
    st = stability(by_config)
    print("the unpruned search's selection under resampled seeds (bootstrap, 10,000 draws): "
          + ", ".join(f"{arch} {100 * v:.0f} %" for arch, v in sorted(st.items()))
          + " (the agreement a second search with fresh seeds may expect)")

def print_regret(by_config, full_best, pruned_best):
    """Where the selections differ, what the pruned search's pick scores in the unpruned
    search beside the unpruned selection (mean ± sd over seeds): a different pick inside the
    seeds' spread costs nothing a second search could tell."""
    def stats(v):
        m = sum(v) / len(v)
        sd = (sum((x - m) ** 2 for x in v) / (len(v) - 1)) ** 0.5 if len(v) > 1 else float("nan")
        return m, sd
    for arch in sorted(set(full_best) & set(pruned_best)):
        f, p = tuple(full_best[arch][:2]), tuple(pruned_best[arch][:2])
        if f == p:
            continue
        fm, fs = stats(by_config[(arch, *f)])
        pm, ps = stats(by_config[(arch, *p)])
        print(f"{arch}: the pruned pick h{p[0]} lr{p[1]:g} scores {pm:.3f} ± {ps:.3f} in the unpruned "
              f"search, its selection h{f[0]} lr{f[1]:g} {fm:.3f} ± {fs:.3f}: {fm - pm:.3f} lower")

if __name__ == "__main__":
    main()
