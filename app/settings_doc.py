"""Generate docs/settings.md from the pydantic models, so the reference cannot drift."""

from __future__ import annotations

from typing import Any

from annotated_types import Ge, Gt, Le, Lt, MaxLen, MinLen
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from app.config import Settings

HEADER = """# Settings reference

Generated from the pydantic models by `rooflander settings --reference > docs/settings.md`;
a test fails when this file and the models disagree.

Settings come from, lowest to highest precedence: the models' defaults,
`settings/defaults.toml`, the profile given with `--settings NAME|FILE`, then environment
variables `ROOFLANDER_<SECTION>__<KEY>` (for example
`ROOFLANDER_GUIDANCE__SWITCH_DISTANCE_M=5`). Unknown keys and out-of-range values are
refused at start with a message naming the key, the value and the rule.
"""


def _range(info: FieldInfo) -> str:
    parts: list[str] = []
    for m in info.metadata:
        if isinstance(m, Ge):
            parts.append(f">= {m.ge}")
        elif isinstance(m, Gt):
            parts.append(f"> {m.gt}")
        elif isinstance(m, Le):
            parts.append(f"<= {m.le}")
        elif isinstance(m, Lt):
            parts.append(f"< {m.lt}")
        elif isinstance(m, MinLen):
            parts.append(f"len >= {m.min_length}")
        elif isinstance(m, MaxLen):
            parts.append(f"len <= {m.max_length}")
        elif getattr(m, "pattern", None):
            parts.append(f"matches `{m.pattern}`")
    return ", ".join(parts)


def _default(info: FieldInfo) -> str:
    if info.default_factory is not None:
        try:
            value: Any = info.default_factory()  # type: ignore[call-arg]
        except TypeError:
            return "(computed)"
    else:
        value = info.default
    if isinstance(value, BaseModel):
        return "(section)"
    if hasattr(value, "value"):
        value = value.value
    return f"`{value!r}`" if not isinstance(value, str) else f'`"{value}"`'


def _type_name(info: FieldInfo) -> str:
    ann = info.annotation
    name = getattr(ann, "__name__", None) or str(ann)
    return name.replace("typing.", "")


def _section(title: str, model: type[BaseModel], lines: list[str], prefix: str) -> None:
    doc = (model.__doc__ or "").strip().splitlines()
    lines.append(f"\n## [{title}]\n")
    if doc:
        lines.append(doc[0] + "\n")
    lines.append("| key | type | default | allowed | meaning |")
    lines.append("| --- | --- | --- | --- | --- |")
    nested: list[tuple[str, type[BaseModel]]] = []
    for name, info in model.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            nested.append((f"{title}.{name}", ann))
            continue
        desc = (info.description or "").replace("|", "\\|").replace("\n", " ")
        allowed = _range(info).replace("|", "\\|")
        lines.append(f"| `{name}` | {_type_name(info)} | {_default(info)} | {allowed} | {desc} |")
    for sub_title, sub in nested:
        _section(sub_title, sub, lines, prefix)


def settings_reference() -> str:
    """The whole reference as Markdown."""
    lines = [HEADER]
    for name, info in Settings.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            _section(name, ann, lines, name)
    return "\n".join(lines).rstrip() + "\n"
