#!/usr/bin/env python3
"""PyTorch side of the `compact` (and VGG-16) benchmark: the same network, batch and threads as
`cargo run --release -p vision --example bench_cnn`, so the two can be compared side by side.

    pip install torch torchvision            # PyPI; the CPU build is enough
    python3 vision/bench/pytorch_compact.py --threads 2 [--shipped] [--vgg16] [--nets shipped,vgg16]

Prints one JSON line per measurement (median milliseconds), in the same shape as the Rust
example. The network is `vision::Compact` exactly: six 3x3 stride-2 pad-1 convolutions
(16, 32, 64, 64, 128, 128 channels) with ReLU, flatten (NCHW), Linear(2048, 4); parameter
names `convs.{i}.weight/bias`, `head.weight/bias`, so state dicts are interchangeable.
"""
import argparse
import json
import statistics
import time

import torch
import torch.nn as nn


class Compact(nn.Module):
    def __init__(self, widths=(16, 32, 64, 64, 128, 128), input_hw=(224, 224), hidden=0, strides=None):
        super().__init__()
        chans = [3, *widths]
        strides = strides or [2] * len(widths)
        self.convs = nn.ModuleList(
            nn.Conv2d(chans[i], chans[i + 1], 3, stride=strides[i], padding=1) for i in range(len(widths))
        )
        h, w = input_hw
        for s in strides:
            h, w = (h - 1) // s + 1, (w - 1) // s + 1
        flat = h * w * widths[-1]
        self.hidden = nn.Linear(flat, hidden) if hidden else None
        self.head = nn.Linear(hidden or flat, 4)

    def forward(self, x):
        for c in self.convs:
            x = torch.relu(c(x))
        x = torch.flatten(x, 1)
        if self.hidden is not None:
            x = torch.relu(self.hidden(x))
        return self.head(x)


class Vgg16Features(nn.Module):
    """torchvision's VGG-16 (cfg "D") with a Linear(25088, 4) classifier, without torchvision."""

    def __init__(self):
        super().__init__()
        layers, cin = [], 3
        for v in (64, 64, 0, 128, 128, 0, 256, 256, 256, 0, 512, 512, 512, 0, 512, 512, 512, 0):
            if v == 0:
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(cin, v, 3, padding=1), nn.ReLU(inplace=True)]
                cin = v
        self.features = nn.Sequential(*layers)
        self.avgpool = nn.AdaptiveAvgPool2d((7, 7))
        self.classifier = nn.Linear(25088, 4)

    def forward(self, x):
        return self.classifier(torch.flatten(self.avgpool(self.features(x)), 1))


def vgg16_4():
    try:
        import torchvision
    except ImportError:
        return Vgg16Features()
    vgg = torchvision.models.vgg16(weights=None)
    vgg.classifier = nn.Linear(25088, 4)
    return vgg


def timed(fn, warmup, iters):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts), min(ts)


def bench_inference(net, batch, warmup, iters, hw=(224, 224)):
    x = torch.randn(batch, 3, *hw)
    net.eval()
    with torch.no_grad():
        med, mn = timed(lambda: net(x), warmup, iters)
    return {"batch": batch, "iters": iters, "median_ms": med, "min_ms": mn, "images_per_s": batch * 1e3 / med}


def bench_train(net, batch, warmup, iters, hw=(224, 224)):
    x = torch.randn(batch, 3, *hw)
    y = torch.rand(batch, 4) * 2 - 1
    opt = torch.optim.SGD(net.parameters(), lr=1e-4, momentum=0.9)
    loss_fn = nn.L1Loss()
    net.train()
    f, b, u, s = [], [], [], []
    for i in range(warmup + iters):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(net(x), y)
        loss.item()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        if i >= warmup:
            f.append((t1 - t0) * 1e3)
            b.append((t2 - t1) * 1e3)
            u.append((t3 - t2) * 1e3)
            s.append((t3 - t0) * 1e3)
    med = statistics.median
    return {"batch": batch, "iters": iters, "forward_ms": med(f), "backward_ms": med(b),
            "update_ms": med(u), "step_ms": med(s), "images_per_s": batch * 1e3 / med(s)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--vgg16", action="store_true", help="also time torchvision's VGG-16 (Linear(25088, 4) head)")
    ap.add_argument("--shipped", action="store_true", help="also time the architecture of models/compact.safetensors")
    ap.add_argument("--nets", default=None,
                    help="comma-separated subset of compact,shipped,vgg16 to time (overrides the flags above)")
    a = ap.parse_args()
    nets = set(a.nets.split(",")) if a.nets else {"compact"} | ({"shipped"} if a.shipped else set()) | ({"vgg16"} if a.vgg16 else set())
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    common = {"framework": f"pytorch {torch.__version__}", "threads": torch.get_num_threads()}
    if "compact" in nets:
        net = Compact()
        print(json.dumps({**common, "net": "compact", "what": "inference batch 1", "timing": bench_inference(net, 1, 10, 100)}))
        print(json.dumps({**common, "net": "compact", "what": "inference batch 16", "timing": bench_inference(net, 16, 2, 10)}))
        print(json.dumps({**common, "net": "compact", "what": "train step batch 16", "timing": bench_train(net, 16, 2, 10)}))
    if "shipped" in nets:
        net = Compact(widths=(16, 32, 64, 64, 64, 128, 128, 128), input_hw=(128, 128), hidden=256,
                      strides=(2, 2, 2, 1, 2, 1, 2, 1))
        hw = (128, 128)
        print(json.dumps({**common, "net": "shipped", "what": "inference batch 1", "timing": bench_inference(net, 1, 10, 100, hw)}))
        print(json.dumps({**common, "net": "shipped", "what": "inference batch 16", "timing": bench_inference(net, 16, 2, 10, hw)}))
        print(json.dumps({**common, "net": "shipped", "what": "train step batch 16", "timing": bench_train(net, 16, 2, 10, hw)}))
    if "vgg16" in nets:
        vgg = vgg16_4()
        print(json.dumps({**common, "net": "vgg16", "what": "inference batch 1", "timing": bench_inference(vgg, 1, 1, 5)}))
        print(json.dumps({**common, "net": "vgg16", "what": "train step batch 2", "timing": bench_train(vgg, 2, 1, 2)}))


if __name__ == "__main__":
    main()
