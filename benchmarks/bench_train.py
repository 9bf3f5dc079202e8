"""Training step speed: the released step (one batch of 13 images, the backward pass through all
of them) against cvtstream's (the backward pass through the images the loss reaches only), side
by side on the same tuples of a simulated fleet.

Two copies of one network start from the same weights; each tuple is stepped on both, in
alternating order, so both see the same machine load. Both use bf16 autocast where the CPU has
native bf16, as training does. Reported per mining mode (random negatives as released, and
half the hardest after a refresh of every descriptor): seconds per tuple (median, min-max),
the ratio, how many negatives had an open hinge, and how far apart the two copies' weights
ended (they follow the same gradients up to float rounding). ``--per-image`` adds the design
tried first: every image its own autograd graph, the backward pass through the reached ones
only. ``--compile`` adds the released step under ``torch.compile`` (its compile time is
reported apart). ``--bf16-weights`` adds each step (but the compiled one) again with the
network's weights in bf16 and fp32 master weights in the optimiser, which saves autocast's
casts. ``--weights`` starts from a checkpoint instead of random weights (fewer hinges are open
in a network that has trained a while).

Run ``.venv/bin/python benchmarks/bench_train.py``; results go to ``benchmarks/out/train-step``.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=120)
    parser.add_argument("--tuples", type=int, default=20, help="per mining mode")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--per-image", action="store_true")
    parser.add_argument("--bf16-weights", action="store_true")
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "train-step")
    args = parser.parse_args(argv)

    import numpy as np
    import torch
    from common import machine

    from cvtstream.models.embedder import build_network, resolve_precision
    from cvtstream.projection import preset
    from cvtstream.synth import FleetConfig, write_fleet
    from cvtstream.training.data import build_cache
    from cvtstream.training.step import tuple_loss, tuple_step
    from cvtstream.training.trainer import TrainConfig, _embed
    from cvtstream.training.tuples import TupleSampler

    info = machine("torch", "numpy")
    fleet = args.out / "fleet"
    if len(list(fleet.glob("*.mcap"))) != 2:
        write_fleet(fleet, FleetConfig(sessions=2, scans_per_session=args.scans, sensor="vlp16",
                                       seed=args.seed))  # fmt: skip
    logs = sorted(fleet.glob("*.mcap"))
    cache = build_cache(logs, args.out / "cache", preset("vlp16"))
    bf16 = resolve_precision("auto") == "bf16"
    torch.manual_seed(0)
    start, _ = build_network(args.weights)

    def released(net: Any, opt: Any, images: Any, n_pos: int) -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            desc = net(images).float()
        loss = tuple_loss(desc[0], desc[1 : 1 + n_pos], desc[1 + n_pos :], 0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()

    def per_image(net: Any, opt: Any, images: Any, n_pos: int) -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            desc = [net(images[i : i + 1]).float()[0] for i in range(images.shape[0])]
        with torch.no_grad():
            every = torch.stack(desc)
            d_pos = ((every[1 : 1 + n_pos] - every[0]) ** 2).sum(-1)
            hardest = 1 + int(d_pos.argmax())
            slack = 0.5 + d_pos.max() - ((every[1 + n_pos :] - every[0]) ** 2).sum(-1)
            active = [1 + n_pos + j for j in torch.nonzero(slack > 0).flatten().tolist()]
        opt.zero_grad()
        used = torch.stack([desc[i] for i in [0, hardest, *active]])
        graph = tuple_loss(used[0], used[1:2], used[2:], 0.5) if active else used[0].sum() * 0
        del desc
        graph.backward()
        opt.step()

    class MasterAdam:
        """Adam on fp32 master copies of a bf16 network's weights: gradients come up in
        bf16, the step is taken in fp32 and written back rounded."""

        def __init__(self, net: Any, lr: float) -> None:
            self.params = list(net.parameters())
            self.master = [p.detach().float().clone().requires_grad_() for p in self.params]
            self.adam = torch.optim.Adam(self.master, lr=lr)

        def zero_grad(self) -> None:
            for p in self.params:
                p.grad = None

        def step(self) -> None:
            for m, p in zip(self.master, self.params, strict=True):
                m.grad = None if p.grad is None else p.grad.float()
            self.adam.step()
            with torch.no_grad():
                for m, p in zip(self.master, self.params, strict=True):
                    p.copy_(m)

    rows: list[dict[str, Any]] = []
    for mining in ("random", "hard"):
        sampler = TupleSampler(cache, seed=1)
        if mining == "hard":
            config = TrainConfig(sessions=logs, out=args.out / "unused.pth.tar")
            sampler.refresh(_embed(start, [cache], config)[0])
        nets = {"released": copy.deepcopy(start).train(), "cvtstream": copy.deepcopy(start).train()}
        if args.per_image:
            nets["image by image"] = copy.deepcopy(start).train()
        if args.compile:
            nets["released, torch.compile"] = copy.deepcopy(start).train()
        if args.bf16_weights:
            for name in [k for k in nets if "compile" not in k]:
                nets[f"{name}, bf16 weights"] = copy.deepcopy(start).to(torch.bfloat16).train()
        opts = {
            k: MasterAdam(n, 5e-5) if "bf16" in k else torch.optim.Adam(n.parameters(), lr=5e-5)
            for k, n in nets.items()
        }
        compiled = {k: torch.compile(n) for k, n in nets.items() if "compile" in k}
        times: dict[str, list[float]] = {k: [] for k in nets}
        active: list[int] = []
        compile_s = None
        anchors = sampler.anchors(3)
        order = np.random.default_rng(2).permutation(anchors)[: args.tuples + 1]
        for n, anchor in enumerate(order.tolist()):
            q, pos, neg = sampler.tuple(anchor)
            images = torch.from_numpy(cache.batch([q, *pos, *neg]))
            names = list(nets) if n % 2 else list(reversed(nets))
            for name in names:
                clock = time.perf_counter()
                given = images.to(torch.bfloat16) if "bf16" in name else images
                if name.startswith("cvtstream"):
                    done = tuple_step(nets[name], opts[name], given, len(pos), 0.5,  # type: ignore[arg-type]
                                      bf16=bf16)  # fmt: skip
                    if n and name == "cvtstream":
                        active.append(done.active_negatives)
                elif name.startswith("image by image"):
                    per_image(nets[name], opts[name], given, len(pos))
                else:
                    released(compiled.get(name, nets[name]), opts[name], given, len(pos))
                took = time.perf_counter() - clock
                if n:  # the first tuple warms up (and compiles)
                    times[name].append(took)
                elif "compile" in name:
                    compile_s = took
        base = statistics.median(times["released"])
        gap = max(
            float((a - b).abs().max() / (a.abs().max() + 1e-12))
            for a, b in zip(
                nets["released"].state_dict().values(),
                nets["cvtstream"].state_dict().values(),
                strict=True,
            )
            if a.is_floating_point()
        )
        for name, ts in times.items():
            med = statistics.median(ts)
            rows.append({"mining": mining, "step": name, "median_s": med, "min_s": min(ts),
                         "max_s": max(ts), "speedup": base / med,
                         "active_negatives": statistics.mean(active) if name == "cvtstream"
                         else None, "compile_s": compile_s if "compile" in name else None,
                         "weight_gap": gap if name == "cvtstream" else None})  # fmt: skip
            print(rows[-1], flush=True)
    lines = [
        f"Measured {info['date_utc']} UTC on `{info['cpu_model']}`, {info['cores']} cores, "
        f"torch {info['torch']}, cvtstream `{info['git_head']}`, bf16 autocast {bf16}; "
        f"{args.tuples} tuples of 13 images per mining mode after one warm-up, 2 VLP-16 "
        f"sessions x {args.scans} scans (seed {args.seed}), starting from "
        f"{args.weights.name if args.weights else 'random weights'}.",
        "",
        "| negatives | step | s/tuple, median (min-max) | x released | open hinges of 6 "
        "| weights apart after |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        hinges = "" if r["active_negatives"] is None else f"{r['active_negatives']:.1f}"
        apart = "" if r["weight_gap"] is None else f"{r['weight_gap']:.1e}"
        extra = "" if r["compile_s"] is None else f" (+{r['compile_s']:.0f} s compiling)"
        lines.append(
            f"| {r['mining']} | {r['step']}{extra} | {r['median_s']:.2f} ({r['min_s']:.2f}-"
            f"{r['max_s']:.2f}) | {r['speedup']:.2f} | {hinges} | {apart} |"
        )
    table = "\n".join(lines)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    tag = "random" if args.weights is None else args.weights.name.split(".")[0]
    (args.out / f"train_step-{tag}.md").write_text(table + "\n")
    (args.out / f"train_step-{tag}.json").write_text(
        json.dumps({"machine": info, "rows": rows}, indent=1)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
