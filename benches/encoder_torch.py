"""The PyTorch peer of benches/encoder.rs: the same HE-VPR network (tests/fixtures/encoder/gen_fixtures.py),
the same sizes and batch sizes, fp32 and bf16 autocast, on the same number of threads."""

import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "encoder"))
import gen_fixtures as g  # noqa: E402

torch.set_num_threads(int(os.environ.get("THREADS", os.cpu_count())))
torch.set_grad_enabled(False)
presets = {
    "vits14": dict(g.TINY, architecture="vits14", hidden=384, depth=12, heads=6, pos_grid=37, image_size=224, adapter_dim=64,
                   height_dim=128, salad={"clusters": 64, "cluster_dim": 128, "token_dim": 256, "hidden": 512}),
}
presets["vitb14"] = dict(presets["vits14"], architecture="vitb14", hidden=768, heads=12)
# `encoder_torch.py vits14` measures one architecture, as `cargo bench --bench encoder -- vits14` does;
# `vits14 16` only at batch 16.
only = sys.argv[1] if len(sys.argv) > 1 else None
batches = (int(sys.argv[2]),) if len(sys.argv) > 2 else (1, 16)
for name, cfg in presets.items():
    if only is not None and name != only:
        continue
    model = g.HeVprRef(cfg).eval()
    for batch in batches:
        x = torch.randn(batch, 3, 224, 224)
        for mode in ("fp32", "bf16"):
            def run():
                if mode == "bf16":
                    with torch.autocast("cpu", dtype=torch.bfloat16):
                        model.trace(x)
                else:
                    model.trace(x)
            run()
            reps = 5 if batch == 1 else 2
            times = []
            for _ in range(reps):
                t = time.perf_counter()
                run()
                times.append(time.perf_counter() - t)
            s = statistics.median(times)
            print(f"pytorch {name} {mode} batch={batch} seconds={s:.3f} images_per_s={batch / s:.2f}", flush=True)
