"""docs/protocol.md's field tables, generated from the schemas themselves (armctl/shared/messages/).

Each `<!-- schema module.Class -->` … `<!-- /schema -->` block of the doc is replaced by the table of
that schema: every field with its msgpack type, unit, bounds, default and meaning (the comment on the
field's line in the source), then the tables of the maps it nests. A tagged union (the goal request)
gets one table per kind. So a bound changed in the source changes the doc, and
tests/test_protocol_doc.py fails while the committed doc says otherwise.

    python -m tools.protocol_doc           # rewrite docs/protocol.md
    python -m tools.protocol_doc --check   # exit 1 when it is not what the schemas say
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import re
import sys
from pathlib import Path
from typing import Any

import msgspec
import msgspec.inspect as mi

from armctl.shared.messages.fields import MAX_COUNT

DOC = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"
BLOCK = re.compile(r"(<!-- schema (?P<name>[\w.]+) -->\n)(?P<body>.*?)(<!-- /schema -->)", re.S)
FIELD_COMMENT = re.compile(r"^ {4}(\w+): [^#\n]*#\s*(.+)$", re.M)
HEADER = "| field | type | unit | bounds | default | meaning |\n| --- | --- | --- | --- | --- | --- |\n"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _number(value: float) -> str:
    return f"{value:.6g}"


def _strip(t: Any) -> tuple[Any, str]:
    """The type under a Metadata wrapper, and its unit."""
    if isinstance(t, mi.Metadata):
        return t.type, (t.extra or {}).get("unit", "")
    return t, ""


def type_text(t: Any) -> str:
    t, _ = _strip(t)
    if isinstance(t, mi.UnionType):
        return " or ".join(type_text(member) for member in t.types)
    if isinstance(t, mi.LiteralType):
        return " | ".join(json.dumps(v) for v in t.values)
    if isinstance(t, mi.TupleType):
        items = [type_text(item) for item in t.item_types]
        return f"{items[0]}[{len(items)}]" if len(set(items)) == 1 else f"[{', '.join(items)}]"
    if isinstance(t, mi.ListType):
        item = type_text(t.item_type)
        base, _, dims = item.partition("[")
        base = base.removesuffix(" (map)")
        low, high = t.min_length, t.max_length
        size = "N" if low is None and high is None else f"{low or 0}..{high}" if high is not None else f"≥{low}"
        return f"{base}[{size}]" + (f"[{dims}" if dims else "")
    if isinstance(t, mi.DictType):
        key = "name" if isinstance(t.key_type, mi.LiteralType) else type_text(t.key_type)
        return f"map {key} → {type_text(t.value_type)}"
    if isinstance(t, mi.StructType):
        return f"{t.cls.__name__} (map)"
    names = {
        mi.FloatType: "float",
        mi.IntType: "int",
        mi.StrType: "str",
        mi.BoolType: "bool",
        mi.NoneType: "nil",
        mi.AnyType: "any",
    }
    return names.get(type(t), type(t).__name__)


def _leaves(t: Any) -> list[Any]:
    """The scalar types inside arrays and unions (nil left out), each with its Metadata."""
    bare, _ = _strip(t)
    if isinstance(bare, mi.UnionType):
        return [leaf for member in bare.types for leaf in _leaves(member)]
    if isinstance(bare, mi.TupleType):
        return [leaf for item in bare.item_types for leaf in _leaves(item)]
    if isinstance(bare, mi.ListType):
        return _leaves(bare.item_type)
    if isinstance(bare, mi.DictType):
        return _leaves(bare.value_type)
    if isinstance(bare, mi.NoneType):
        return []
    return [t]


def unit_text(t: Any) -> str:
    units = [_strip(leaf)[1] for leaf in _leaves(t)]
    units = [u for u in units if u]
    if not units:
        return "—"
    return units[0] if len(set(units)) == 1 else ", ".join(units)


def _bound(t: Any) -> str:
    t, _ = _strip(t)
    if isinstance(t, mi.FloatType | mi.IntType):
        low = f"[{_number(t.ge)}" if t.ge is not None else f"({_number(t.gt)}" if t.gt is not None else ""
        high = f"{_number(t.le)}]" if t.le is not None else f"{_number(t.lt)})" if t.lt is not None else ""
        if isinstance(t, mi.IntType) and t.le == MAX_COUNT:
            return f"≥ {t.ge}"
        return f"{low}, {high}" if low and high else (f"≥ {low[1:]}" if low else f"≤ {high[:-1]}" if high else "")
    if isinstance(t, mi.StrType) and (t.min_length or t.max_length):
        return f"{t.min_length or 0}..{t.max_length} chars"
    return ""


def bounds_text(t: Any) -> str:
    found = list(dict.fromkeys(b for b in (_bound(leaf) for leaf in _leaves(t)) if b))
    return "; ".join(found) or "—"


def _default(field: mi.Field) -> str:
    if field.required:
        return "required"
    if field.default_factory is not msgspec.NODEFAULT:
        return json.dumps(field.default_factory())
    return "nil" if field.default is None else json.dumps(field.default)


def _meanings(cls: type) -> dict[str, str]:
    """The comment on each field's line in the class's source: what the field means."""
    return dict(FIELD_COMMENT.findall(inspect.getsource(cls)))


def _nested(t: Any) -> list[type]:
    bare, _ = _strip(t)
    if isinstance(bare, mi.StructType):
        return [bare.cls]
    children: list[Any] = []
    if isinstance(bare, mi.UnionType):
        children = list(bare.types)
    elif isinstance(bare, mi.TupleType):
        children = list(bare.item_types)
    elif isinstance(bare, mi.ListType):
        children = [bare.item_type]
    elif isinstance(bare, mi.DictType):
        children = [bare.value_type]
    return [cls for child in children for cls in _nested(child)]


def struct_table(cls: type) -> tuple[str, list[type]]:
    """The table of one struct, and the structs its fields nest."""
    info = mi.type_info(cls)
    assert isinstance(info, mi.StructType)
    meanings = _meanings(cls)
    rows = []
    if info.tag_field is not None:
        rows.append(f"| `{info.tag_field}` | str | — | {json.dumps(info.tag)} | required | the kind of request |\n")
    nested: list[type] = []
    for field in info.fields:
        cells = (type_text(field.type), unit_text(field.type), bounds_text(field.type), _default(field))
        meaning = meanings.get(field.name, "")
        rows.append(f"| `{field.encode_name}` | " + " | ".join(_cell(c) for c in (*cells, meaning)) + " |\n")
        nested += _nested(field.type)
    own = cls.__dict__.get("__doc__")  # not the base class's
    doc = inspect.cleandoc(own).split("\n\n")[0].replace("\n", " ") if own else ""
    caption = f"`{cls.__name__}`" + (f": {doc}" if doc else "")
    return f"{caption}\n\n{HEADER}{''.join(rows)}", nested


def structs(target: Any) -> list[type]:
    """The structs of a schema (a struct or a union of tagged structs) and every struct they nest."""
    info = mi.type_info(target)
    queue = [m.cls for m in info.types] if isinstance(info, mi.UnionType) else [target]
    found: list[type] = []
    while queue:
        cls = queue.pop(0)
        if cls not in found:
            found.append(cls)
            queue += struct_table(cls)[1]
    return found


def render_schema(target: Any) -> str:
    """The tables of a schema and of every map it nests."""
    return "\n".join(struct_table(cls)[0] for cls in structs(target))


def documented(text: str) -> set[type]:
    """Every struct the doc's schema blocks show."""
    return {cls for m in BLOCK.finditer(text) for cls in structs(_resolve(m.group("name")))}


def _resolve(name: str) -> Any:
    module, _, attribute = name.rpartition(".")
    return getattr(importlib.import_module(module), attribute)


def render(text: str) -> str:
    """The doc with every schema block regenerated from the source."""
    return BLOCK.sub(lambda m: f"{m.group(1)}\n{render_schema(_resolve(m.group('name')))}\n{m.group(4)}", text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.protocol_doc", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 when the doc differs, change nothing")
    args = parser.parse_args(argv)
    text = DOC.read_text(encoding="utf-8")
    generated = render(text)
    if args.check:
        if generated != text:
            print(f"{DOC} differs from the schemas: run python -m tools.protocol_doc", file=sys.stderr)
            return 1
        return 0
    DOC.write_text(generated, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
