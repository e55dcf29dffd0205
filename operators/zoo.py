"""Published world models: ``cards/<name>/`` folders (card, config, safetensors weights)."""
from __future__ import annotations

from pathlib import Path

from .base import ModelError, WorldModel, load

#: the repository's model zoo (beside the packages in a source or editable install)
CARDS = Path(__file__).resolve().parent.parent / "cards"


def resolve(name_or_path: str | Path) -> Path:
    """The folder of a zoo name (e.g. ``fno-pensim-v1``) or of a checkpoint path."""
    p = Path(name_or_path)
    if p.is_dir():
        return p
    q = CARDS / str(name_or_path)
    if q.is_dir():
        return q
    known = sorted(d.name for d in CARDS.iterdir() if d.is_dir()) if CARDS.is_dir() else []
    raise ModelError(f"{name_or_path!r} is neither a checkpoint folder nor a zoo model"
                     + (f" (zoo: {', '.join(known)})" if known else ""))


def load_pretrained(name_or_path: str | Path) -> WorldModel:
    """A frozen, eval-mode world model from the zoo or any checkpoint folder."""
    model = load(resolve(name_or_path))
    for p in model.parameters():
        p.requires_grad_(False)
    return model
