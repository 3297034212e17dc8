#!/usr/bin/env bash
# Here (with the package registry), once: the wheels `aoctl train` needs that the device
# image lacks (its Python 3.12 has torch, numpy and tqdm, not pydantic; typing-extensions goes too, since
# pydantic needs a recent one), into .whl/ (ignored),
# for `carry: [".whl"]`. Versions: those this repository is tested with.
set -euo pipefail
cd "$(dirname "$0")/../.."
mkdir -p .whl
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d .whl pydantic==2.14.4 pydantic-core==2.50.5 annotated-types==0.8.0 typing-inspection==0.4.5 \
    typing-extensions==4.16.0
ls .whl
