#!/usr/bin/env python3
"""Generates the PyTorch parity fixtures used by vision/tests/parity.rs.

    python3 -m venv /tmp/venv && /tmp/venv/bin/pip install torch torchvision safetensors
    /tmp/venv/bin/python vision/tests/data/make_parity_fixture.py

Made with torch 2.15.0 / torchvision 0.29.2 (PyPI), CPU, float32. CI never runs this: it only
reads the committed .safetensors files.

* vgg16_div16_linear.safetensors: torchvision's VGG class with cfg "D" narrowed 16x
  (channels 4, 8, 16, 32, 32; names features.0 ... features.28 unchanged) and
  `model.classifier = nn.Linear(32*7*7, 4)`: the `classifier.weight` [4, 1568] layout.
* vgg16_div32_classifier.safetensors: cfg "D" narrowed 32x with torchvision's classifier layout
  and its last layer replaced: classifier.0 Linear(16*49, 128), classifier.3 Linear(128, 128),
  classifier.6 Linear(128, 4) (4096 / 32 = 128).
* compact_small.safetensors: bench/pytorch_compact.py's Compact(widths=(4, 8, 8, 16),
  input_hw=(64, 48), hidden=8): checks the flatten order of our `compact` against PyTorch.
* parity_io.safetensors: the inputs and eval-mode outputs of the three networks:
  `vgg_input` [2, 3, 64, 48] (features end at 2x1, so AdaptiveAvgPool2d((7, 7)) really
  averages overlapping bins), `vgg_linear_output`, `vgg_classifier_output`, `compact_input`
  [2, 3, 64, 48], `compact_output`.
"""
import os
import sys

import torch
import torch.nn as nn
from safetensors.torch import save_file
from torchvision.models.vgg import VGG, cfgs, make_layers

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "bench"))
from pytorch_compact import Compact  # noqa: E402


def narrowed_vgg(div):
    cfg = [c if c == "M" else c // div for c in cfgs["D"]]
    model = VGG(make_layers(cfg, batch_norm=False), init_weights=True)
    return model, 512 // div


def main():
    torch.manual_seed(0)
    vgg_lin, c = narrowed_vgg(16)
    vgg_lin.classifier = nn.Linear(c * 49, 4)
    vgg_cls, c2 = narrowed_vgg(32)
    hid = 4096 // 32
    vgg_cls.classifier[0] = nn.Linear(c2 * 49, hid)
    vgg_cls.classifier[3] = nn.Linear(hid, hid)
    vgg_cls.classifier[6] = nn.Linear(hid, 4)
    # Non-trivial biases (torchvision initialises conv biases to zero).
    with torch.no_grad():
        for m in (vgg_lin, vgg_cls):
            for name, p in m.named_parameters():
                if name.endswith("bias"):
                    p.uniform_(-0.1, 0.1)
    compact = Compact(widths=(4, 8, 8, 16), input_hw=(64, 48), hidden=8)
    for m in (vgg_lin, vgg_cls, compact):
        m.eval()
    x_vgg = torch.randn(2, 3, 64, 48)
    x_compact = torch.randn(2, 3, 64, 48)
    with torch.no_grad():
        io = {
            "vgg_input": x_vgg,
            "vgg_linear_output": vgg_lin(x_vgg),
            "vgg_classifier_output": vgg_cls(x_vgg),
            "compact_input": x_compact,
            "compact_output": compact(x_compact),
        }
    save_file({k: v.contiguous() for k, v in vgg_lin.state_dict().items()}, os.path.join(HERE, "vgg16_div16_linear.safetensors"))
    save_file({k: v.contiguous() for k, v in vgg_cls.state_dict().items()}, os.path.join(HERE, "vgg16_div32_classifier.safetensors"))
    save_file({k: v.contiguous() for k, v in compact.state_dict().items()}, os.path.join(HERE, "compact_small.safetensors"))
    save_file(io, os.path.join(HERE, "parity_io.safetensors"))
    for k, v in io.items():
        print(k, tuple(v.shape), float(v.abs().max()))


if __name__ == "__main__":
    main()
