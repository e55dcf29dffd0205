"""The zoo: published artefacts, one folder each under ``cards/`` (world models and policies).

Each folder holds a card (README.md, whose front matter names its ``kind``),
``config.json`` and ``model.safetensors``. The kind is read from the config:
a world model's names its ``family``, a policy's its ``algo``. One resolver
serves both loaders (``operators.load_pretrained``, ``policies.load_pretrained``)
and refuses a name of the other kind. The folder installs with the package
(package data ``operators/cards``); a source or editable install reads the
repository's ``cards/``.
"""
from __future__ import annotations

import json
from pathlib import Path

from .base import ModelError, WorldModel, load

WORLD_MODEL, POLICY = "world-model", "policy"
KINDS = (WORLD_MODEL, POLICY)
_LOADER = {WORLD_MODEL: "operators.load_pretrained", POLICY: "policies.load_pretrained"}


def zoo_root() -> Path:
    """The zoo folder: the installed package data, else the repository's ``cards/``."""
    installed = Path(__file__).resolve().parent / "cards"
    return installed if installed.is_dir() else Path(__file__).resolve().parent.parent / "cards"


def kind_of(folder: Path) -> str | None:
    """``world-model``, ``policy``, or None for a folder that is neither."""
    try:
        cfg = json.loads((Path(folder) / "config.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(cfg, dict):
        return None
    if "family" in cfg:
        return WORLD_MODEL
    if "algo" in cfg:
        return POLICY
    return None


def published(kind: str | None = None) -> list[str]:
    """Names in the zoo (of one kind, or all)."""
    root = zoo_root()
    if not root.is_dir():
        return []
    return sorted(d.name for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")
                  and (kind_of(d) == kind if kind else kind_of(d) is not None))


def resolve(name_or_path: str | Path, kind: str = WORLD_MODEL, error: type[Exception] = ModelError) -> Path:
    """The folder of a zoo name (e.g. ``fno-pensim-v1``) or a checkpoint path, of the given kind."""
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r} (choose {', '.join(KINDS)})")
    p = Path(name_or_path)
    if not p.is_dir():
        q = zoo_root() / str(name_or_path)
        if not (q.is_dir() and str(name_or_path) and "/" not in str(name_or_path)):
            known = published(kind)
            raise error(f"{str(name_or_path)!r} is neither a checkpoint folder nor a zoo {kind}"
                        + (f" (zoo: {', '.join(known)})" if known else ""))
        p = q
    found = kind_of(p)
    if found is not None and found != kind:
        raise error(f"{str(name_or_path)!r} is a {found}, not a {kind}: load it with {_LOADER[found]}")
    return p


def load_pretrained(name_or_path: str | Path) -> WorldModel:
    """A frozen, eval-mode world model from the zoo or any checkpoint folder."""
    model = load(resolve(name_or_path, WORLD_MODEL))
    for p in model.parameters():
        p.requires_grad_(False)
    return model
