"""Python's overhead over the CLI for one refine (docs/BENCHMARKS.md).

Each round runs `toch-cli refine` and a fresh `python` process that loads, refines and
saves the same input, both as whole processes (start-up, reading, writing included), in
alternation; the best of N rounds of each is reported. Run from the workspace root after
the demo command and with the wheel installed (same cargo profile as the binary):
    python crates/toch-py/bench/overhead.py target/debug/toch-cli 5
"""
import subprocess
import sys
import tempfile
import time

cli, rounds = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 5
seq, obj = "toch-demo/input.npz", "fixtures/objects/006_mustard_bottle.ply"
script = (
    "import toch, sys;"
    f"r, _ = toch.refine(toch.Sequence.load('{seq}'), toch.Mesh.load('{obj}'));"
    "r.save(sys.argv[1])"
)
best = {"cli": float("inf"), "python": float("inf")}
with tempfile.TemporaryDirectory() as d:
    for _ in range(rounds):
        t = time.perf_counter()
        subprocess.run([cli, "refine", "--seq", seq, "--object", obj, "--out", f"{d}/c.npz"],
                       check=True, capture_output=True)
        best["cli"] = min(best["cli"], time.perf_counter() - t)
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", script, f"{d}/p.npz"], check=True)
        best["python"] = min(best["python"], time.perf_counter() - t)
over = 100 * (best["python"] / best["cli"] - 1)
print(f"best of {rounds}: toch-cli refine {best['cli']:.3f} s, Python {best['python']:.3f} s "
      f"({over:+.1f} %)")
