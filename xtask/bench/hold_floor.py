#!/usr/bin/env python3
"""The floor of hold averaging: how much of a tracker's noise an average over a hold can
remove at best, for i.i.d. noise and for drifting B's AR(1) noise (rho = 0.9 a frame).

In a hold the true hand is fixed in the object's frame, so refine's hold averaging
(`toch_fit::average_holds`) estimates a constant from noisy frames. For noise with
correlation rho^|i-j| between frames, a weighted mean with weights w leaves
sqrt(w' C w) of the noise's sigma. This script evaluates that for refine's window (a
Gaussian of sigma 1 s, cut to the hold) and for one average over the whole hold, over
the holds of synthetic sequences, and prints the frame-weighted ratio to the input's
error. It is what docs/TRAINING.md ("What the drift targets would take") quotes.

Usage: python3 xtask/bench/hold_floor.py data/synth [object-name substrings ...]
(default objects: the test split's three; right hands only, as bench-report uses).
Needs numpy. The holds are the frames where the object moves, padded by 0.25 s on
each side (refine's `HoldConfig` defaults; synthetic objects rest exactly still).
"""

import os
import sys

import numpy as np

RHO = 0.9
FPS = 30.0
WINDOW_S = 1.0
PAD_S = 0.25


def holds(obj_transl, obj_orient):
    moving = np.zeros(len(obj_transl), dtype=bool)
    step = np.linalg.norm(np.diff(obj_transl, axis=0), axis=1) + np.linalg.norm(
        np.diff(obj_orient, axis=0), axis=1
    )
    moving[1:] |= step > 0
    moving[:-1] |= step > 0
    pad = int(round(PAD_S * FPS))
    segments, start = [], None
    for i, m in enumerate(list(moving) + [False]):
        if m and start is None:
            start = i
        if not m and start is not None:
            segments.append((max(0, start - pad), min(len(moving), i + pad)))
            start = None
    return segments


def floors(n):
    """Summed over the n frames of a hold: (AR(1) window, AR(1) whole, iid window, iid whole)."""
    idx = np.arange(n)
    corr = RHO ** np.abs(idx[:, None] - idx[None, :])
    ones = np.full(n, 1.0 / n)
    whole_ar, whole_iid = np.sqrt(ones @ corr @ ones), np.sqrt(ones @ ones)
    sigma = WINDOW_S * FPS
    win_ar = win_iid = 0.0
    for t in range(n):
        w = np.exp(-0.5 * ((idx - t) / sigma) ** 2)
        w /= w.sum()
        win_ar += np.sqrt(w @ corr @ w)
        win_iid += np.sqrt(w @ w)
    return np.array([win_ar, n * whole_ar, win_iid, n * whole_iid])


def main():
    folder = sys.argv[1] if len(sys.argv) > 1 else "data/synth"
    names = sys.argv[2:] or ["006_mustard_bottle", "017_orange", "040_large_marker"]
    total, frames, count = np.zeros(4), 0, 0
    for f in sorted(os.listdir(folder)):
        if not f.endswith(".npz") or "_right_" not in f or not any(n in f for n in names):
            continue
        z = np.load(os.path.join(folder, f), allow_pickle=False)
        for a, b in holds(z["obj_transl"], z["obj_global_orient"]):
            total += floors(b - a)
            frames += b - a
        count += 1
    if frames == 0:
        sys.exit(f"no holds found in {folder} for {names}")
    r = total / frames
    print(f"{count} sequences, {frames} held frames")
    print(f"drift (AR(1), rho {RHO}): window {r[0]:.3f}, whole hold {r[1]:.3f} of the input's error")
    print(f"i.i.d.:                 window {r[2]:.3f}, whole hold {r[3]:.3f} of the input's error")


if __name__ == "__main__":
    main()
