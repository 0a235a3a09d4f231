#!/usr/bin/env python3
"""The floor of hold averaging: how much of a tracker's noise an average over a hold can
remove at best, for i.i.d. noise and for drifting B's AR(1) noise (rho = 0.9 a frame).

In a hold the true hand is fixed in the object's frame, so refine's hold averaging
(`toch_fit::average_holds`) estimates a constant from noisy frames. For noise with
correlation rho^|i-j| between frames, a weighted mean with weights w leaves
sqrt(w' C w) of the noise's sigma. This script evaluates that, frame-weighted over the
holds of synthetic sequences, as a ratio to the input's error, for three estimates:
refine's window (a Gaussian of sigma 1 s cut at 3 sigma and to the hold), one plain
average over the whole hold, and the generalised least-squares mean (the best estimate
from the track alone for Gaussian noise and no prior over the held pose). It is what
docs/TRAINING.md ("What the drift targets would take") quotes.

The holds are found as `toch_fit::hold_segments` finds them with `HoldConfig`'s
defaults (ported below: speed of a point 5 cm from the object's origin above
0.015 m/s marks both frames of a step, runs 0.3 s apart merge, 0.25 s pads, padded
runs that touch merge, holds under 3 frames dropped).

Usage: python3 xtask/bench/hold_floor.py FOLDER [OBJECT-NAME-SUBSTRING ...]
(default objects: the test split's three; right hands only, as bench-report uses).
Sequences like bench-report's (90-150 frames):
    toch-cli synth --objects fixtures/objects/006_mustard_bottle.ply \
        fixtures/objects/017_orange.ply fixtures/objects/040_large_marker.ply \
        --sequences 12 --side right --min-frames 90 --max-frames 150 \
        --out data/synth-floor --seed 2027
Needs numpy.
"""

import os
import sys

import numpy as np

RHO = 0.9
WINDOW_S = 1.0
MIN_SPEED_M_S = 0.015
LEVER_M = 0.05
MERGE_GAP_S = 0.3
PAD_BEFORE_S = 0.25
PAD_AFTER_S = 0.25
MIN_SEGMENT_FRAMES = 3


def rotation(v):
    theta = np.linalg.norm(v)
    if theta < 1e-15:
        return np.eye(3)
    k = v / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def angle(r):
    return np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))


def hold_segments(transl, orient, fps):
    """A port of `toch_fit::hold_segments` with `HoldConfig::default()`."""
    t = len(transl)
    moving = np.zeros(t, dtype=bool)
    for f in range(1, t):
        step = np.linalg.norm(transl[f] - transl[f - 1])
        turn = angle(rotation(orient[f - 1]).T @ rotation(orient[f]))
        if (step + LEVER_M * turn) * fps > MIN_SPEED_M_S:
            moving[f - 1] = moving[f] = True
    gap, before, after = (int(round(s * fps)) for s in (MERGE_GAP_S, PAD_BEFORE_S, PAD_AFTER_S))
    runs, f = [], 0
    while f < t:
        if not moving[f]:
            f += 1
            continue
        start = f
        while f < t and moving[f]:
            f += 1
        if runs and start - runs[-1][1] <= gap:
            runs[-1][1] = f
        else:
            runs.append([start, f])
    out = []
    for a, b in runs:
        a, b = max(0, a - before), min(b + after, t)
        if out and a <= out[-1][1]:
            out[-1][1] = b
        else:
            out.append([a, b])
    return [(a, b) for a, b in out if b - a >= MIN_SEGMENT_FRAMES]


def floors(n, fps):
    """Summed over the n frames of a hold, for AR(1) and then i.i.d. noise: refine's
    window, one average over the hold, the GLS mean."""
    idx = np.arange(n)
    lag = np.abs(idx[:, None] - idx[None, :])
    # Row t: frame t's window weights, cut at 3 sigma (as hold.rs) and to the hold.
    sigma = WINDOW_S * fps
    weights = np.where(lag <= np.ceil(3 * sigma), np.exp(-0.5 * (lag / sigma) ** 2), 0.0)
    weights /= weights.sum(axis=1, keepdims=True)
    plain, ones = np.full(n, 1.0 / n), np.ones(n)
    out = []
    for corr in (RHO**lag, np.eye(n)):
        window = np.sqrt(np.einsum("ti,ij,tj->t", weights, corr, weights)).sum()
        gls = 1.0 / np.sqrt(ones @ np.linalg.solve(corr, ones))
        out += [window, n * np.sqrt(plain @ corr @ plain), n * gls]
    return np.array(out)


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    folder = sys.argv[1]
    names = sys.argv[2:] or ["006_mustard_bottle", "017_orange", "040_large_marker"]
    total, frames, count, lengths = np.zeros(6), 0, 0, []
    for f in sorted(os.listdir(folder)):
        if not f.endswith(".npz") or "_right_" not in f or not any(n in f for n in names):
            continue
        z = np.load(os.path.join(folder, f), allow_pickle=False)
        fps = float(z["fps"])
        lengths.append(len(z["obj_transl"]))
        for a, b in hold_segments(z["obj_transl"], z["obj_global_orient"], fps):
            total += floors(b - a, fps)
            frames += b - a
        count += 1
    if frames == 0:
        sys.exit(f"no holds found in {folder} for {names}")
    r = total / frames
    print(f"{count} sequences of {min(lengths)}-{max(lengths)} frames, {frames} held frames")
    print("share of the input's error left in the held frames, at best:")
    print(f"  drift (AR(1), rho {RHO}): window {r[0]:.3f}, whole hold {r[1]:.3f}, GLS {r[2]:.3f}")
    print(f"  i.i.d.:                 window {r[3]:.3f}, whole hold {r[4]:.3f}, GLS {r[5]:.3f}")


if __name__ == "__main__":
    main()
