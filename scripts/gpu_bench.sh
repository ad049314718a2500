#!/usr/bin/env bash
# `limode bench --preset paper` on a CUDA machine: CLIP ViT-B/32 policy, batch-1 control-step
# latency with bf16 autocast, training step at batch 32, peak memory; writes one JSON.
# Usage: bash scripts/gpu_bench.sh [OUT.json]   (COMPILE=1 adds torch.compile; LIMODE_CLIP=/path/to/clip
# uses real CLIP weights, otherwise a randomly initialised ViT-B/32 of the same size is measured)
# Needs a Python with a CUDA torch and this repo's requirements; takes 2-4 minutes on one H100.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-bench_paper_gpu.json}"
python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device visible to torch'; print(torch.cuda.get_device_name())"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
timeout 300 python -m limode.cli bench --preset paper --device cuda --repeats 100 --no-throughput \
  ${COMPILE:+--compile} --json "$out"
