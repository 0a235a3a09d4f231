#!/usr/bin/env python3
"""The same TemporalPointAE (official model.py widths) in PyTorch, timed on this CPU for the
side-by-side figure in docs/BENCHMARKS.md: forward of one 30-frame window at N = 2000
input and query points (`paper` and `small` widths), and a training step of `small` at
batch 8 with 256 + 256 points. Run: python3 xtask/bench/torch_ae.py (torch, 2 threads)."""
import time
import torch
import torch.nn as nn

torch.set_num_threads(2)


class LN(nn.Module):
    def forward(self, x):  # (B, C, ...) over channels, unbiased variance, no affine
        m = x.mean(1, keepdim=True)
        v = x.var(1, keepdim=True, unbiased=True)
        return (x - m) / torch.sqrt(v + 1e-5)


class Block(nn.Module):
    def __init__(self, i, a, glob):
        super().__init__()
        self.c0, self.c1, self.c2 = nn.Conv1d(i, a, 1), nn.Conv1d(a, a, 1), nn.Conv1d(a, a, 1)
        self.glob = glob
        self.c3 = None if glob else nn.Conv1d(2 * a, 2 * a, 1)
        self.ln = LN()

    def forward(self, x):  # x (B, C, T, N)
        b, c, t, n = x.shape
        h = x.reshape(b, c, t * n)
        l = torch.relu(self.c0(h))
        m = torch.relu(self.c1(l))
        g = self.c2(m).reshape(b, -1, t, n).max(-1)[0]
        if self.glob:
            return self.ln(g)
        h = torch.cat([g.unsqueeze(-1).expand(-1, -1, -1, n), l.reshape(b, -1, t, n)], 1)
        hh = h.reshape(b, -1, t * n)
        return self.ln((hh + self.c3(hh)).reshape(b, -1, t, n))


class AE(nn.Module):
    def __init__(self, ew, eg, lat, dg, dw, hw):
        super().__init__()
        self.e = nn.ModuleList([Block(11, ew[0], False), Block(2 * ew[0], ew[1], False), Block(2 * ew[1], ew[2], False), Block(2 * ew[2], ew[3], True)])
        self.er = nn.GRU(ew[3], eg, batch_first=True, bidirectional=True)
        self.fl = nn.Conv1d(2 * eg, lat, 1)
        self.dr = nn.GRU(lat, dg, batch_first=True, bidirectional=True)
        self.d = nn.ModuleList([Block(2 * dg + 6, dw[0], False), Block(2 * dw[0], dw[1], False), Block(2 * dw[1], dw[2], False)])
        self.mask = nn.Conv1d(2 * dw[2], 1, 1)
        self.d3 = Block(2 * dw[2] + 1, hw, False)
        self.corr, self.dist = nn.Conv1d(2 * hw, 3, 1), nn.Conv1d(2 * hw, 1, 1)

    def forward(self, x, q):  # x (B, T, N, 11), q (B, T, M, 6)
        b, t, n, _ = x.shape
        h = x.permute(0, 3, 1, 2)
        for k in range(3):
            h = torch.relu(self.e[k](h))
        g = torch.relu(self.e[3](h)).permute(0, 2, 1)
        z = self.fl(self.er(g)[0].permute(0, 2, 1))
        r = self.dr(z.permute(0, 2, 1))[0]
        m = q.shape[2]
        h = torch.cat([r.unsqueeze(2).expand(-1, -1, m, -1), q], -1).permute(0, 3, 1, 2)
        for blk in self.d:
            h = torch.relu(blk(h))
        hf = h.reshape(b, h.shape[1], -1)
        c = self.mask(hf)
        h = torch.relu(self.d3(torch.cat([hf, torch.sigmoid(c)], 1).reshape(b, -1, t, m))).reshape(b, -1, t * m)
        return c, self.corr(h), self.dist(h)


def bench(f, reps=5):
    f()
    s = time.perf_counter()
    for _ in range(reps):
        f()
    return (time.perf_counter() - s) / reps


paper = AE([32, 64, 128, 256], 256, 64, 128, [128, 64, 32], 16)
small = AE([16, 32, 64, 128], 128, 64, 64, [64, 32, 16], 16)
print("paper parameters:", sum(p.numel() for p in paper.parameters()))
x, q = torch.rand(1, 30, 2000, 11), torch.rand(1, 30, 2000, 6)
with torch.no_grad():
    for name, m in [("small", small), ("paper", paper)]:
        print(f"inference {name}: {bench(lambda: m(x, q)) * 1000:.0f} ms per 30-frame window at N=2000")
xb, qb = torch.rand(8, 30, 256, 11), torch.rand(8, 30, 256, 6)
opt = torch.optim.Adam(small.parameters(), lr=1e-4, weight_decay=1e-6)


def step():
    c, y, d = small(xb, qb)
    loss = c.square().mean() + y.square().mean() + d.square().mean()
    opt.zero_grad()
    loss.backward()
    opt.step()


print(f"train step small, batch 8, 256+256 points: {bench(step, 3) * 1000:.0f} ms")
