#!/usr/bin/env bash
# The prepared GPU run of issue 16, for a session that is lent a device machine:
#
#   bash bench/gpu/wheels.sh                       # here, once: the wheels the device lacks, in .whl/
#   device run, carry [".whl"], timeout_s 600:  bash bench/gpu/train_unet100.sh
#
# It trains bench/gpu/unet100_w16.toml for TRAIN_SECONDS (default 420) of wall time, with
# the step count fitted to the machine first (bench/gpu/fit_steps.py), so the cosine
# schedule ends where the run does; a run that still overruns is stopped at a step boundary
# by SIGINT (the trainer saves that step) and exported as it is. $OUT gets the model as
# float16 (under the 16 MiB a file may bring back), its card, the settings and the training
# log (bench/gpu/transfer.py pack). Back here: python bench/gpu/transfer.py unpack DIR DEST.pt
# (DIR: the files' folder) writes the float32 model and card that `--model` loads.
set -uo pipefail
OUT=${OUT:-runs/gpu_out}
RUN=${RUN:-/tmp/unet100_w16}
SETTINGS=${SETTINGS:-bench/gpu/unet100_w16.toml}
BUDGET=${TRAIN_SECONDS:-420}
PY=${PYTHON:-python3}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if compgen -G ".whl/*.whl" >/dev/null; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl || exit 1
    export PYTHONPATH="/tmp/site:$PYTHONPATH"
fi
log="$OUT/log.txt"
{ nvidia-smi -L 2>&1 || true; "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"; } | tee "$log"
steps=$("$PY" bench/gpu/fit_steps.py "$SETTINGS" "$BUDGET" 2> >(tee -a "$log" >&2)) || exit 1
echo "steps: $steps" | tee -a "$log"
timeout -s INT -k 60 $((BUDGET + 60)) "$PY" -m aoctl train "$RUN" --settings "$SETTINGS" --steps "$steps" --quiet 2>&1 | tee -a "$log"
echo "train exit: ${PIPESTATUS[0]}" | tee -a "$log"
"$PY" -m aoctl train "$RUN" --export 2>&1 | tee -a "$log" || exit 1
"$PY" bench/gpu/transfer.py pack "$RUN" "$OUT" 2>&1 | tee -a "$log"
