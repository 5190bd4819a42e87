#!/bin/bash
# Speed measurements in a quiet window (nothing else running). Output: /tmp/quiet.txt (kept in docs/measurements/ as bench_CPU_2cores.txt).
# The 4000x3000 pair: the example pair upscaled with cv2.resize(..., (4000, 3000), INTER_CUBIC) into /tmp/big_{src,tgt}.jpg.
# Usage: [VAL=PHOTO_DIR] bash scripts/bench_quiet.sh [IHN_1S_WEIGHTS] [IHN_MOV_1S_WEIGHTS]
cd "$(dirname "$0")/.."
W=${1:-weights/ihn-1s.onnx}
MOV=${2:-weights/ihn-mov-1s.onnx}
if [ ! -f /tmp/big_src.jpg ]; then
  python -c "
import cv2
for n in ('src', 'tgt'):
    im = cv2.imread(f'examples/coffee_{n}.jpg'); cv2.imwrite(f'/tmp/big_{n}.jpg', cv2.resize(im, (4000, 3000), interpolation=cv2.INTER_CUBIC))"
fi
{
echo "== machine"; lscpu | grep "Model name"; nproc; python -c "import torch; print('torch', torch.__version__)"
echo "== training step"; python scripts/train_step_speed.py
echo "== ihn --help x5"; for i in 1 2 3 4 5; do /usr/bin/time -f "%e s" ihn --help >/dev/null; done
echo "== bench ihn-1s fp32 batch 16"; ihn bench --engine torch --weights $W --iters 6 --pairs 50 --batch-size 16 --precision fp32 --format json
echo "== bench ihn-1s bf16 batch 16"; ihn bench --engine torch --weights $W --iters 6 --pairs 50 --batch-size 16 --precision bf16 --format json
echo "== bench ihn-1s bf16 batch 4"; ihn bench --engine torch --weights $W --iters 6 --pairs 50 --batch-size 4 --precision bf16 --format json --no-baseline
echo "== bench ihn-2s bf16 (shipped)"; ihn bench --engine torch --model ihn-2s --iters 6 --pairs 30 --batch-size 16 --precision bf16 --format json --no-baseline
if [ -f weights/ihn-mov-2s.onnx ]; then
  echo "== bench ihn-mov-2s bf16 (shipped)"; ihn bench --engine torch --model ihn-mov-2s --iters 6 --pairs 20 --precision bf16 --format json --no-baseline
fi
echo "== training step, ihn-2s shipped recipe"; python scripts/train_step_speed.py ihn-2s --bf16-only --freeze est1. --freeze encoder.unit2. --freeze encoder.proj_q. --jitter 4
if [ -f "$MOV" ]; then
  echo "== bench ihn-mov-1s bf16"; ihn bench --engine torch --weights $MOV --iters 6 --pairs 30 --precision bf16 --format json --no-baseline
else
  echo "== bench ihn-mov-1s bf16 random-init"; ihn bench --engine torch --model ihn-mov-1s --random-init --iters 6 --pairs 30 --precision bf16 --format json --no-baseline
fi
echo "== align example pair, process start to exit"
for r in none ecc; do /usr/bin/time -f "%e s wall, %M KB peak RSS" ihn align --engine torch examples/coffee_src.jpg examples/coffee_tgt.jpg --weights $W --refine $r >/dev/null; done
/usr/bin/time -f "%e s wall, %M KB peak RSS (--passes 2 --refine ecc)" ihn align --engine torch examples/coffee_src.jpg examples/coffee_tgt.jpg --weights $W --refine ecc >/dev/null
/usr/bin/time -f "%e s wall, %M KB peak RSS (--model ihn-2s, --refine ecc)" ihn align --engine torch examples/coffee_src.jpg examples/coffee_tgt.jpg --model ihn-2s --refine ecc >/dev/null
echo "== align example pair, defaults, quick exit vs interpreter teardown (IHN_NO_QUICK_EXIT=1), alternating"
for i in 1 2 3 4; do
  /usr/bin/time -f "%e s wall (quick exit)" ihn align --engine torch examples/coffee_src.jpg examples/coffee_tgt.jpg --weights $W >/dev/null
  IHN_NO_QUICK_EXIT=1 /usr/bin/time -f "%e s wall (teardown)" ihn align --engine torch examples/coffee_src.jpg examples/coffee_tgt.jpg --weights $W >/dev/null
  /usr/bin/time -f "%e s wall (python -c 'import torch')" python -c "import torch"
done
echo "== align 4000x3000 pair"; /usr/bin/time -f "%e s wall, %M KB peak RSS" ihn align --engine torch /tmp/big_src.jpg /tmp/big_tgt.jpg --weights $W --refine none >/dev/null
/usr/bin/time -f "%e s wall, %M KB peak RSS" ihn align --engine torch /tmp/big_src.jpg /tmp/big_tgt.jpg --weights $W -o /tmp/big_w.jpg >/dev/null
echo "== ihn align, start to exit, the onnx and torch engines alternated (wall, peak RSS)"
for i in 1 2 3; do
  for e in onnx torch; do /usr/bin/time -f "$e example pair: %e s wall, %M KB peak RSS" ihn align --engine $e examples/coffee_src.jpg examples/coffee_tgt.jpg >/dev/null; done
done
for i in 1 2 3; do
  for e in onnx torch; do /usr/bin/time -f "$e 4000x3000: %e s wall, %M KB peak RSS" ihn align --engine $e /tmp/big_src.jpg /tmp/big_tgt.jpg >/dev/null; done
  for e in onnx torch; do /usr/bin/time -f "$e 4000x3000 --max-side 1024: %e s wall, %M KB peak RSS" ihn align --engine $e --max-side 1024 /tmp/big_src.jpg /tmp/big_tgt.jpg >/dev/null; done
done
echo "== ihn bench --fullres 1024x1024 --pairs 10 --threads 2"; ihn bench --fullres 1024x1024 --pairs 10 --threads 2
if [ -n "${VAL:-}" ]; then
  echo "== ihn bench --fullres 1024x1024 --pairs 10 --threads 2 --images VAL"; ihn bench --fullres 1024x1024 --pairs 10 --threads 2 --images "$VAL"
fi
} > /tmp/quiet.txt 2>&1
