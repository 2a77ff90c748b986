#!/usr/bin/env bash
# Stage 1 speed in one window (benches/README.md, "Stage 1 training step"): the training step
# beside PyTorch, `cptrl train` beside SB3, each reference also with our malloc settings.
# Needs a `--features tch` release build; run it with nothing else on the machine. The venv:
#   python3 -m venv runs/venv-torch && runs/venv-torch/bin/pip install torch==2.9.0 numpy stable-baselines3 gymnasium pyrvo
set -u
cd "$(dirname "$0")/.."
VENV=${TORCH_VENV:-runs/venv-torch}
export LIBTORCH_USE_PYTORCH=1 PATH=$PWD/$VENV/bin:$PATH
export LD_LIBRARY_PATH=$(python -c 'import torch,os;print(os.path.join(os.path.dirname(torch.__file__),"lib"))')
TUNED="MALLOC_MMAP_THRESHOLD_=268435456 MALLOC_TRIM_THRESHOLD_=1073741824 MALLOC_TOP_PAD_=67108864"
echo "== start $(date -u +%T) loadavg $(cat /proc/loadavg)"
for round in 1 2; do
  echo "== round $round: cargo bench --bench train (flex + libtorch)"
  cargo bench --bench train --features tch -- --noplot 2>&1 | grep -E "ppo_train_step|thrpt"
  echo "== round $round: PyTorch reference, glibc defaults"
  python benches/pytorch_reference.py
  echo "== round $round: PyTorch reference, the same malloc settings as ours"
  env $TUNED python benches/pytorch_reference.py
  for b in flex libtorch; do
    rm -rf runs/t-$b && mkdir -p runs/t-$b
    echo "== round $round: cptrl train --backend $b (10 updates)"
    /usr/bin/time -f "time %e s user %U sys %S minflt %R" target/release/cptrl train --preset cpu --steps 3000000 --stop-at-steps 10240 --backend $b --out runs/t-$b/stage1.onnx 2>&1 >/dev/null | grep "^time"
    python -c "
import json,statistics
c=[json.loads(l) for l in open('runs/t-$b/stage1.onnx.curve.jsonl')]
r=[x['steps_per_s'] for x in c[1:]]
print('$b env-steps/s per update (first left out):', [round(v) for v in r], 'median', round(statistics.median(r)), 'network share', round(statistics.median([x['network_share'] for x in c[1:]]),3))"
  done
  for m in default tuned; do
    [ $m = tuned ] && E="env $TUNED" || E=env
    echo "== round $round: SB3 PPO on the Python CrowdSim, malloc $m"
    $E python -c "
import sys; sys.path.insert(0, 'benches')
import numpy as np, python_env as p
from stable_baselines3.common.vec_env import DummyVecEnv
e = DummyVecEnv([lambda: p.PyCrowdSim(obs_dtype=np.uint8) for _ in range(p.ENVS)])
print('SB3 PPO env-steps/s', round(1e6 / p.sb3_seconds_per_million(e, 10240)))"
  done
done
echo "== end $(date -u +%T)"
