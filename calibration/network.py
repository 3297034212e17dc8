"""Trained network files: weights that cannot run code when loaded, and the model card beside them.

A model is two files: NAME.pt, a torch state_dict read with weights_only=True, and
NAME.json, its card (architecture, what it was trained for, how, and its validation
figures).  The card decides which requests the model may serve: modes, pixel scale,
image size and planes must match, or the model is refused.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from aoctl.core.errors import InputError, describe_validation_error
from aoctl.core.files import atomic_write
from aoctl.core.optics.pupil import coordinates
from aoctl.core.optics.zernike import fit_zernike

from .unet import UNet, UNetSpec, pupil_mask

MODELS_DIR = Path(__file__).with_name("models")


class ModelCard(BaseModel):
    """What a trained network is, what it serves and how it was made."""

    model_config = ConfigDict(extra="forbid")

    format: str = "aoctl-unet/1"
    network: UNetSpec
    modes: int = Field(ge=4, description="Noll modes of the training protocol")
    pixel_scale: float = Field(gt=0, description="lambda F/D per pixel")
    diversity: tuple[float, float] = Field(description="waves of Z_4 of the two input planes")
    protocol: str = "Rodimkov et al. sec. 3.1: a_j ~ U(-1,1)/n_j, j >= 4, times s ~ U(0,1)"
    training_pupil_pixels: int
    samples_seen: int = 0
    steps: int = 0
    wall_seconds: float = 0.0
    hardware: str = ""
    seed: int = 0
    validation: dict[str, float] = {}
    notes: str = ""


class NetworkMismatchError(InputError):
    """The model was not trained for this request."""


def save_model(model: UNet, card: ModelCard, path: str | Path) -> Path:
    """Write PATH.pt (state_dict) and PATH.json (card); returns the .pt path."""
    pt = Path(path).with_suffix(".pt")
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    atomic_write(pt, lambda f: torch.save(state, f))
    atomic_write(pt.with_suffix(".json"), lambda f: f.write(card.model_dump_json(indent=2).encode()))
    return pt


def shipped_model(modes: int) -> Path | None:
    """The shipped model for `modes` (calibration/models/unet<modes>.pt), or None."""
    p = MODELS_DIR / f"unet{modes}.pt"
    return p if p.exists() else None


def resolve_model_path(name_or_path: str | Path | None, modes: int) -> Path:
    """A path as given, a shipped model's name ('unet25'), or the shipped default for `modes`."""
    if name_or_path is None:
        p = shipped_model(modes)
        if p is None:
            shipped = sorted(q.stem for q in MODELS_DIR.glob("*.pt"))
            raise NetworkMismatchError(
                f"no shipped network for {modes} modes (shipped: {', '.join(shipped) or 'none'}); "
                "train one with `aoctl train` and pass --model, or use --method misell (no network)"
            )
        return p
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = MODELS_DIR / f"{p.name}.pt"
    return p.with_suffix(".pt") if p.suffix == ".json" else p


class TrainedNetwork:
    """A loaded model: first guesses of Noll coefficients from the two network planes."""

    def __init__(self, path: str | Path, device: str | torch.device = "cpu") -> None:
        pt = Path(path)
        card_path = pt.with_suffix(".json")
        if not pt.is_file():
            raise InputError(f"{pt}: no such model file")
        try:
            self.card = ModelCard.model_validate(json.loads(card_path.read_text()))
        except FileNotFoundError:
            raise InputError(f"{card_path}: model card missing (a model is NAME.pt plus NAME.json)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(f"{card_path}: unreadable model card ({e})") from None
        except ValidationError as e:
            raise InputError(f"{card_path}: {describe_validation_error(e)}") from None
        try:
            state = torch.load(pt, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise InputError(f"{pt}: no such model file") from None
        except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
            raise InputError(f"{pt}: not a weights-only torch state_dict ({type(e).__name__}: {e})") from None
        self.net = UNet(self.card.network)
        try:
            self.net.load_state_dict(state)
        except (RuntimeError, TypeError) as e:
            first = str(e).strip().splitlines()[0]
            raise InputError(f"{pt}: weights do not match the card's architecture ({first})") from None
        self.device = torch.device(device)
        self.net.to(self.device).eval()
        self.path = pt
        size = self.card.network.size
        c = coordinates(size)
        self._y, self._x = np.meshgrid(c, c, indexing="ij")
        self._mask = pupil_mask(size).numpy().astype(bool)

    def check(self, modes: int, pixel_scale: float, shape: tuple[int, int], diversity) -> list[int]:
        """Refuse a request the model was not trained for; returns the indices of its two planes."""
        card, name = self.card, self.path.name
        size = card.network.size
        if modes != card.modes:
            raise NetworkMismatchError(f"{name} was trained for {card.modes} modes, the request has {modes}")
        if not np.isclose(pixel_scale, card.pixel_scale, rtol=1e-6):
            raise NetworkMismatchError(
                f"{name} was trained at {card.pixel_scale} lambda F/D per pixel, the images have {pixel_scale}"
            )
        if tuple(shape) != (size, size):
            raise NetworkMismatchError(f"{name} takes {size} x {size} images, got {shape[0]} x {shape[1]}")
        alphas = [float(a) for a in np.asarray(diversity, float)]
        planes = []
        for want in card.diversity:
            hits = [i for i, a in enumerate(alphas) if abs(a - want) < 1e-9]
            if not hits:
                raise NetworkMismatchError(
                    f"{name} takes the planes {list(card.diversity)} waves of Z_4; the input has {alphas}"
                )
            planes.append(hits[0])
        return planes

    @torch.no_grad()
    def wavefront(self, amplitudes: np.ndarray, planes: list[int], batch: int = 64) -> np.ndarray:
        """Predicted maps (S, H, W) in waves from amplitudes (S, K, H, W)."""
        a = np.asarray(amplitudes, np.float32)[:, planes]
        out = []
        for lo in range(0, len(a), batch):
            x = torch.as_tensor(a[lo : lo + batch], device=self.device)
            x = x / x.flatten(2).amax(dim=2).clamp_min(1e-30)[..., None, None]
            out.append(self.net.wavefront_waves(x).cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, *self._mask.shape))

    def coefficients(self, amplitudes: np.ndarray, diversity, n_modes: int, pixel_scale: float) -> np.ndarray:
        """First guesses (S, n_modes) in waves: the predicted map projected on Noll modes, j < 4 set to 0."""
        planes = self.check(n_modes, pixel_scale, np.asarray(amplitudes).shape[-2:], diversity)
        maps = self.wavefront(amplitudes, planes)
        c = fit_zernike(maps, self._mask, n_modes, self._x, self._y)
        c[:, :3] = 0.0
        return c
