"""The config explained: every key with its default, range and help, as commented TOML
(``errloop config --defaults``, which loads back) and as Markdown (``docs/config.md``,
written by ``python -m errloop.core.runtime.config_docs``). Both come from the section dataclasses
of :mod:`errloop.core.runtime.config`, so they cannot drift from what the loader accepts.
"""

from __future__ import annotations

import sys
import typing
from pathlib import Path
from typing import Any, get_args, get_origin

import tomli_w

from errloop.core.runtime.config import SessionConfig, config_fields

__all__ = ["commented_toml", "render_markdown", "toml_value"]

_TYPE_NAMES = {int: "integer", float: "number", str: "string", bool: "boolean"}


def _type_name(tp: Any) -> str:
    if get_origin(tp) is list:
        return f"list of {_TYPE_NAMES[get_args(tp)[0]]}s"
    return _TYPE_NAMES.get(tp, str(tp))


def toml_value(value: Any) -> str:
    """One TOML value on one line, as tomli-w writes it (its own arrays span lines)."""
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(item) for item in value) + "]"
    return tomli_w.dumps({"v": value})[len("v = "):].removesuffix("\n")


def _limits(meta: dict[str, Any]) -> str:
    if meta.get("choices") is not None:
        return "one of " + ", ".join(toml_value(c) for c in meta["choices"])
    low, high = meta.get("min"), meta.get("max")
    if low is not None and high is not None:
        return f"{low:g} to {high:g}"
    if low is not None:
        return f">= {low:g}"
    if high is not None:
        return f"<= {high:g}"
    return ""


def _section_doc(name: str) -> str:
    cls = typing.get_type_hints(SessionConfig)[name]
    doc = (cls.__doc__ or "").strip()
    return "" if doc.startswith(f"{cls.__name__}(") else doc  # dataclass' generated signature


def commented_toml(config: SessionConfig | None = None) -> str:
    """``config`` (default: the defaults) as TOML with each key's help and limits as comments."""
    intro = ("# errloop session config: every key, its default and what it means.\n"
             "# Keys left out of a config take these values.\n" if config is None else
             f"# {config.source}, validated: every key, those it leaves out at their defaults.\n")
    config = config or SessionConfig()
    parts = [intro]
    for section, fields in config_fields():
        values = getattr(config, section)
        if doc := _section_doc(section):
            parts.append(f"# {doc}")
        parts.append(f"[{section}]")
        for f in fields:
            limits = _limits(dict(f.metadata))
            help_text = f.metadata.get("help", "")
            parts.append(f"# {help_text}" + (f" [{limits}]" if limits else ""))
            parts.append(f"{f.name} = {toml_value(getattr(values, f.name))}")
        parts.append("")
    return "\n".join(parts)


def render_markdown() -> str:
    defaults = SessionConfig()
    parts = ["# Session config", "",
             "Generated from the section dataclasses in `core/runtime/config.py` by "
             "`python -m errloop.core.runtime.config_docs`; do not edit by hand. "
             "`errloop config --defaults` prints the same as a TOML file to start from.", ""]
    for section, fields in config_fields():
        parts += [f"## [{section}]", ""]
        if doc := _section_doc(section):
            parts += [doc, ""]
        parts += ["| key | type | default | allowed | meaning |", "|---|---|---|---|---|"]
        hints = typing.get_type_hints(type(getattr(defaults, section)))
        for f in fields:
            value = getattr(getattr(defaults, section), f.name)
            meaning = f.metadata.get("help", "").replace("|", "\\|")
            parts.append(f"| `{f.name}` | {_type_name(hints[f.name])} | `{toml_value(value)}` "
                         f"| {_limits(dict(f.metadata))} | {meaning} |")
        parts.append("")
    return "\n".join(parts)


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("docs/config.md")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_markdown(), encoding="utf-8")
    print(out)
