#!/usr/bin/env bash
# Murre on one GPU in one run (prepared for the day a GPU is lent; planned for < 8 minutes on one H100):
#   * per-view inference at 680x1200 (the paper's speed table): 10 DDIM steps x 5 members and 1 LCM step x 1
#     member, in bf16 and in fp16 (scripts/bench_inference.py: phase times, peak memory, FLOPs, TFLOP/s);
#   * training samples/s at 384x512, batch 16 (the paper's per-GPU batch), bf16 as experiment=paper trains,
#     and with gradient checkpointing (scripts/bench_train.py: s/step, samples/s, peak memory).
# Full-size SD2 UNet (13 input channels) and VAE with random weights: nothing is downloaded.
#
#   scripts/bench_gpu.sh            # needs a CUDA GPU
#   scripts/bench_gpu.sh --tiny     # the same commands with tiny models on the CPU (the test suite runs this)
#
# Paper (one A6000): 12.17 s per view at (10, 5), 0.84 s at (1, 1) LCM; ~6 samples/s per A100 training.
# Environment: PYTHON (default: the repository's .venv/bin/python if present, else python).
set -euo pipefail
cd "$(dirname "$0")/.."

mode=gpu
case "${1:-}" in
  --tiny) mode=tiny ;;
  "") ;;
  -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
  *) echo "error: unknown argument '$1' (use --tiny or nothing)" >&2; exit 2 ;;
esac
if [[ -z "${PYTHON:-}" ]]; then
  if [[ -x .venv/bin/python ]]; then PYTHON=.venv/bin/python; else PYTHON=python; fi
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

if [[ $mode == gpu ]]; then
  if ! "$PYTHON" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "error: no CUDA GPU visible to torch; scripts/bench_gpu.sh --tiny runs the CPU smoke test" >&2
    exit 2
  fi
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true
  INFER=(--device cuda --height 680 --width 1200 --repeats 3 --configs 10x5 1x1:lcm)
  TRAIN=(--device cuda --model sd2 --height 384 --width 512 --batch 16 --steps 5 --warmup 2)
else
  # the same code paths, sized for seconds (fp16 convolutions are slow on CPUs); the FLOP count is one more
  # eager run per config, tested by tests/test_bench_scripts.py's reference run instead
  INFER=(--device cpu --tiny --height 16 --width 16 --repeats 1 --threads 1 --configs 2x2 1x1:lcm --no-flops)
  TRAIN=(--device cpu --model tiny --height 16 --width 16 --batch 1 --steps 1 --warmup 0 --threads 1)
fi
TRAIN_CONFIGS=(bf16 bf16+gc)   # experiment=paper trains bf16; gradient checkpointing trades time for memory
[[ $mode == tiny ]] && TRAIN_CONFIGS=(bf16)

start=$(date +%s)
echo "== inference per view, bf16 and fp16"
"$PYTHON" scripts/bench_inference.py "${INFER[@]}" --dtype bf16 fp16 --no-reference
echo "== training step"
"$PYTHON" scripts/bench_train.py "${TRAIN[@]}" --configs "${TRAIN_CONFIGS[@]}"
echo "== bench_gpu.sh ($mode) finished in $(( $(date +%s) - start )) s"
