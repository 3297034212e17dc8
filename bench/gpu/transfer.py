"""The device run's model across the 16 MiB a file may come back in: float16 there, float32 here.

    python bench/gpu/transfer.py pack RUN_DIR OUT        # on the device (train_unet100.sh does it)
    python bench/gpu/transfer.py unpack FILES_DIR runs/unet100_w16/model.pt   # here
    aoctl reconstruct INPUT --modes 100 --method hybrid --model runs/unet100_w16/model.pt

`pack` writes OUT/model_fp16.pt and its card OUT/model_fp16.json, with the run's settings
and training log;
`unpack` turns them back into a float32 model and card (`save_model`) that `--model` loads.
Both load the model through `TrainedNetwork`, so a card that does not match its weights is
refused before anything is written.  float16 keeps each weight to a relative 5e-4 (11
significant bits).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import torch

from calibration.network import TrainedNetwork, save_model

PACKED = "model_fp16.pt"


def pack(run: Path, out: Path) -> None:
    """RUN/model.pt and its card -> OUT/model_fp16.pt and .json, and the run's settings and log."""
    network = TrainedNetwork(run / "model.pt")
    state = {k: v.half() if v.is_floating_point() else v for k, v in network.net.state_dict().items()}
    out.mkdir(parents=True, exist_ok=True)
    torch.save(state, out / PACKED)
    shutil.copy(run / "model.json", (out / PACKED).with_suffix(".json"))
    for name in ("settings.toml", "log.jsonl"):
        if (run / name).exists():
            shutil.copy(run / name, out / name)


def unpack(files: Path, dest: Path) -> Path:
    """FILES/model_fp16.pt and its card -> DEST (.pt, float32) and its card beside it."""
    network = TrainedNetwork(files / PACKED)  # float32 weights, or a clear error
    dest.parent.mkdir(parents=True, exist_ok=True)
    return save_model(network.net.float(), network.card, dest)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="verb", required=True)
    a = sub.add_parser("pack", help="float16 copy of a run's exported model, for the way back")
    a.add_argument("run", type=Path)
    a.add_argument("out", type=Path)
    b = sub.add_parser("unpack", help="float32 model and card from what came back")
    b.add_argument("files", type=Path, help="the folder with model_fp16.pt and model_fp16.json")
    b.add_argument("dest", type=Path, help="the model.pt to write (its card goes beside it)")
    args = p.parse_args()
    if args.verb == "pack":
        pack(args.run, args.out)
        print(f"wrote {sorted(q.name for q in args.out.iterdir())}", file=sys.stderr)
    else:
        pt = unpack(args.files, args.dest)
        print(f"wrote {pt} and {pt.with_suffix('.json')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
