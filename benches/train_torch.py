"""The PyTorch peer of benches/train.rs: the same branch-only training step (the reference branches, GeM
and SALAD of tests/fixtures/encoder/gen_fixtures.py at ViT-S/14 sizes, pytorch-metric-learning's
multi-similarity loss and miner, torch.optim.AdamW), the same batch of cached adapter inputs, dropout off,
fp32, on the same number of threads."""

import os
import statistics
import sys
import time

import torch
import torch.nn as nn

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "encoder"))
import gen_fixtures as g  # noqa: E402

torch.set_num_threads(int(os.environ.get("THREADS", os.cpu_count())))
torch.set_grad_enabled(True)
cfg = dict(g.TINY, architecture="vits14", hidden=384, depth=12, heads=6, pos_grid=37, image_size=224, adapter_dim=64,
           height_dim=128, salad={"clusters": 64, "cluster_dim": 128, "token_dim": 256, "hidden": 512})
d, grid = cfg["hidden"], cfg["image_size"] // cfg["patch"]
he, vpr = g.Branch(cfg, cfg["he_centre_mask"]), g.Branch(cfg, cfg["vpr_centre_mask"])
gem, salad, norm = g.GeM(d, cfg["height_dim"]), g.Salad(d, cfg["salad"]), nn.LayerNorm(d, eps=1e-6)
for p in norm.parameters():
    p.requires_grad_(False)
objective, _ = g.pml_objective()
batch = 64
inputs = [torch.randn(batch, 1 + grid * grid, d) for _ in range(cfg["depth"])]
labels = torch.arange(batch) // 2


def run(branch, xs):
    b = torch.ones_like(xs[0])
    for x, m in zip(xs, branch.mona):
        b = m(x + b, grid)
    return norm(b)


for name, branch, head in [("place (vpr + SALAD)", vpr, lambda o: salad(o, grid)), ("height (he + GeM)", he, gem)]:
    params = [p for n, p in branch.named_parameters() if "norm_a" not in n] + list((salad if head is not gem else gem).parameters())
    opt = torch.optim.AdamW(params, lr=1e-4, weight_decay=0.01)
    fwd, step = [], []
    for _ in range(3):
        t = time.perf_counter()
        with torch.no_grad():
            head(run(branch, inputs))
        fwd.append(time.perf_counter() - t)
        t = time.perf_counter()
        loss = objective(head(run(branch, inputs)), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step.append(time.perf_counter() - t)
    f, s = statistics.median(fwd), statistics.median(step)
    print(f"pytorch {name}, batch {batch}: forward {f:.2f} s ({batch / f:.1f} views/s), step {s:.2f} s ({batch / s:.1f} views/s)")
