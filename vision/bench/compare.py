#!/usr/bin/env python3
"""Side-by-side CNN benchmark: ours (`bench_cnn --no-candle`) against PyTorch
(`pytorch_compact.py`), alternating rounds, the table of medians with ratios.

    vision/bench/compare.py --torch-python /tmp/torchvenv/bin/python [--rounds 5] \
        [--nets shipped,compact,vgg16] [--threads 2] [--loaded] [--no-build]

The torch interpreter may also be given as $TORCH_PYTHON. Each round runs, for every network,
our binary and then PyTorch on the same network, so both see the same machine minute; the
ratio (ours / PyTorch, lower is better) is taken within each round and the table prints the
median over rounds of each side's time and of the ratios. `--loaded` keeps one busy-looping
process (one core) running for the whole measurement. Only the standard library is needed.
Times: median milliseconds of one call (inference: a forward pass; training: forward + L1
loss + backward + SGD-momentum update), as each program reports them.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ORDER = {"shipped": 0, "compact": 1, "vgg16": 2}


def run_json(cmd, env):
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    rows = {}
    for line in out.splitlines():
        line = line.strip()
        if not line.startswith("{"):
            continue
        r = json.loads(line)
        if r.get("backend", "Fast") != "Fast":
            continue
        t = r["timing"]
        rows[(r["net"], r["what"])] = t.get("median_ms", t.get("step_ms"))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--torch-python", default=os.environ.get("TORCH_PYTHON"),
                    help="python with torch installed (default: $TORCH_PYTHON)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--nets", default="shipped,compact,vgg16")
    ap.add_argument("--vgg-rounds", type=int, default=1, help="rounds for vgg16 (slow), at most --rounds")
    ap.add_argument("--loaded", action="store_true", help="a busy-looping process on one core throughout")
    ap.add_argument("--no-build", action="store_true", help="use the existing binary")
    ap.add_argument("--target-dir", default=os.environ.get("CARGO_TARGET_DIR", str(ROOT / "target-vision")))
    a = ap.parse_args()
    if not a.torch_python:
        sys.exit("give the torch interpreter: --torch-python PATH or TORCH_PYTHON=PATH")
    nets = sorted(a.nets.split(","), key=lambda n: ORDER.get(n, 9))
    env = {**os.environ, "RAYON_NUM_THREADS": str(a.threads), "CARGO_TARGET_DIR": a.target_dir}
    if not a.no_build:
        subprocess.run(["cargo", "build", "--release", "-p", "vision", "--example", "bench_cnn"],
                       cwd=ROOT, env=env, check=True)
    ours_bin = str(Path(a.target_dir) / "release" / "examples" / "bench_cnn")
    torch_script = str(ROOT / "vision" / "bench" / "pytorch_compact.py")
    hog = None
    if a.loaded:
        hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    load_before = os.getloadavg()[0]
    samples = {}  # (net, what) -> list of (ours, torch)
    try:
        for rnd in range(a.rounds):
            for net in nets:
                if net == "vgg16" and rnd >= a.vgg_rounds:
                    continue
                ours = run_json([ours_bin, net, "--no-candle"], env)
                theirs = run_json([a.torch_python, torch_script, "--threads", str(a.threads), "--nets", net], env)
                for key, ms in ours.items():
                    if key in theirs:
                        samples.setdefault(key, []).append((ms, theirs[key]))
                print(f"round {rnd + 1}/{a.rounds} {net}: " + ", ".join(
                    f"{w} {ours[(n, w)]:.2f}/{theirs.get((n, w), float('nan')):.2f} ms"
                    for (n, w) in ours if n == net), file=sys.stderr, flush=True)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    med = statistics.median
    print(f"\n{'one busy-looping process added' if a.loaded else 'no load added'} (1-minute load "
          f"average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after), {a.threads} threads, "
          f"medians of {a.rounds} alternating rounds (vgg16: {min(a.vgg_rounds, a.rounds)})\n")
    print("| network, work | ours | PyTorch | ratio (median of rounds) |")
    print("|---|---|---|---|")
    for (net, what), v in sorted(samples.items(), key=lambda kv: (ORDER.get(kv[0][0], 9), kv[0][1])):
        ours = med([o for o, _ in v])
        theirs = med([t for _, t in v])
        ratio = med([o / t for o, t in v])
        print(f"| {net}, {what} | {ours:.2f} ms | {theirs:.2f} ms | {ratio:.2f} |")


if __name__ == "__main__":
    main()
