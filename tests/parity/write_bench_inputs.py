"""Write the exact inputs and weights bench_ref.py builds (seed 0) for the Rust benchmarks
(examples/bench_model): OUT/inputs.safetensors (images, cams, gt) and OUT/weights.safetensors.

    .venv/bin/python tests/parity/write_bench_inputs.py NUM_SRC DEPTH_NUMS OUT HEIGHT WIDTH

DEPTH_NUMS is comma-separated (64,32,16); used by scripts/bench_model.sh and scripts/bench_train.sh.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import torch  # noqa: E402
from safetensors.torch import save_file  # noqa: E402
from make_fixtures import make_cams, make_gt, randomise_weights, smooth_noise, weights_dict  # noqa: E402
from vismvsnet_ref import Fusion, VisMVSNet  # noqa: E402

num_src, depth_nums, out = int(sys.argv[1]), [int(x) for x in sys.argv[2].split(",")], sys.argv[3]
h, w = int(sys.argv[4]), int(sys.argv[5])
os.makedirs(out, exist_ok=True)
stages = [[fs, d, s] for fs, d, s in zip((8, 4, 2), depth_nums, (4, 2, 1))]
gen = torch.Generator().manual_seed(0)
model = VisMVSNet(stages, Fusion.VISIBILITY)
randomise_weights(model, gen)
cams = make_cams(gen, stages, h, w, num_src)
images = smooth_noise(gen, (1, num_src + 1, 3, h, w), (4, 8, 16))
gt = make_gt(gen, cams, h, w)
save_file({"images": images.contiguous(), "cams": cams.contiguous(), "gt": gt.contiguous()},
          os.path.join(out, "inputs.safetensors"))
save_file(weights_dict(model), os.path.join(out, "weights.safetensors"))
