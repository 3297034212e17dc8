"""A model brought back from the device run (bench/gpu/train_unet100.sh) as float32 with its card.

    python bench/gpu/import_model.py FILES_DIR runs/unet100_w16/model.pt
    aoctl reconstruct INPUT --modes 100 --method hybrid --model runs/unet100_w16/model.pt

FILES_DIR holds model_fp16.pt and model.json; the card goes beside the model, as `--model`
expects.  float16 keeps each weight to a relative 5e-4 (11 significant bits); the weights
are checked to load into the card's architecture before anything is written.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import torch

from calibration.unet import UNet, UNetSpec


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", type=Path, help="the folder with model_fp16.pt and model.json")
    p.add_argument("dest", type=Path, help="the float32 model.pt to write (its card goes beside it)")
    args = p.parse_args()
    card = json.loads((args.files / "model.json").read_text())
    state = torch.load(args.files / "model_fp16.pt", map_location="cpu", weights_only=True)
    state = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
    UNet(UNetSpec(**card["network"])).load_state_dict(state)  # the card's architecture, or a clear error
    args.dest.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, args.dest)
    shutil.copy(args.files / "model.json", args.dest.with_suffix(".json"))
    print(f"wrote {args.dest} and {args.dest.with_suffix('.json')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
