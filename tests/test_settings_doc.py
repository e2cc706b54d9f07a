"""docs/settings.md is generated from the models and must match them."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel

from app.config import Settings
from app.settings_doc import settings_reference

DOC = Path(__file__).resolve().parent.parent / "docs" / "settings.md"


def _sections(title: str, model: type[BaseModel]) -> list[tuple[str, type[BaseModel]]]:
    out = [(title, model)]
    for key, info in model.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out += _sections(f"{title}.{key}", ann)
    return out


def test_reference_lists_every_setting() -> None:
    text = settings_reference()
    for section, info in Settings.model_fields.items():
        model = info.annotation
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            continue
        for title, sub in _sections(section, model):
            block = text.split(f"## [{title}]\n", 1)
            assert len(block) == 2, f"section [{title}] missing from the reference"
            body = block[1].split("\n## [", 1)[0]
            for key, field in sub.model_fields.items():
                ann = field.annotation
                if isinstance(ann, type) and issubclass(ann, BaseModel):
                    continue
                assert f"| `{key}` |" in body, f"{title}.{key} missing from the reference"


def test_committed_reference_is_current() -> None:
    assert DOC.read_text() == settings_reference(), (
        "docs/settings.md is stale: run `rooflander settings --reference > docs/settings.md`"
    )
