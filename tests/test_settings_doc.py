"""docs/settings.md is generated from the models and must match them."""

from __future__ import annotations

from pathlib import Path

from app.config import Settings
from app.settings_doc import settings_reference

DOC = Path(__file__).resolve().parent.parent / "docs" / "settings.md"


def test_reference_lists_every_setting() -> None:
    text = settings_reference()
    for section, info in Settings.model_fields.items():
        model = info.annotation
        if model is None or not hasattr(model, "model_fields"):
            continue
        assert f"## [{section}]" in text
        for key in model.model_fields:
            assert f"| `{key}` |" in text, f"{section}.{key} missing from the reference"


def test_committed_reference_is_current() -> None:
    assert DOC.read_text() == settings_reference(), (
        "docs/settings.md is stale: run `rooflander settings --reference > docs/settings.md`"
    )
