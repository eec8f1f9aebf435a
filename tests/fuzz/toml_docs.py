"""Hypothesis strategies for hostile TOML files: mutations of a real document (missing, extra
and wrongly typed sections and fields; NaN, inf, huge and negative numbers), text-level damage
of its TOML (truncation, byte flips, duplicated lines, integer literals too long for Python or
for a double, arrays nested deeper than the parser can recurse), TOML-like junk and random
bytes. Shared by the gains, vehicle and mission fuzz tests."""

from __future__ import annotations

import copy
import datetime
import math
import re

import tomli_w
from hypothesis import strategies as st

HUGE_INT = 10**400  # a TOML integer literal Python reads, but no double can hold
HOSTILE_SCALARS = [math.nan, math.inf, -math.inf, 0, 0.0, -0.0, -1, -1.0, 1, 1e308, -1e308, 5e-324, 1e-300,
                   HUGE_INT, -HUGE_INT, 2**63 - 1, -(2**63), 2**64, True, False, "", "text", "nan", "1.0",
                   datetime.date(2020, 1, 1), datetime.time(12, 0)]
SCALARS = (st.sampled_from(HOSTILE_SCALARS) | st.floats() | st.integers(-(2**70), 2**70) | st.booleans()
           | st.text(max_size=20))
VALUES = st.recursive(SCALARS, lambda kids: st.lists(kids, max_size=5) | st.dictionaries(
    st.text(min_size=1, max_size=10), kids, max_size=4), max_leaves=12)


def _paths(doc, prefix=()):
    """Every (path, value) in a document, tables and arrays included."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for k, v in items:
        out.append((prefix + (k,), v))
        out += _paths(v, prefix + (k,))
    return out


def _parent(doc, path):
    node = doc
    for k in path[:-1]:
        node = node[k]
    return node


@st.composite
def mutated_doc(draw, base: dict, names: list[str]) -> dict:
    """``base`` with 1-4 mutations; ``names`` are field and section names to add by mistake."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 4))):
        paths = _paths(doc)
        op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add", "element", "wrap", "retype"]))
        if not paths:
            doc[draw(st.sampled_from(names))] = draw(VALUES)
            continue
        path, value = draw(st.sampled_from(paths))
        parent = _parent(doc, path)
        key = path[-1]
        if op == "replace":
            parent[key] = draw(st.sampled_from(HOSTILE_SCALARS) | VALUES)
        elif op == "delete":
            del parent[key]
        elif op == "add":
            target = parent if isinstance(parent, dict) else doc
            target[draw(st.sampled_from(names) | st.text(min_size=1, max_size=8))] = draw(VALUES)
        elif op == "element" and isinstance(value, list):
            choice = draw(st.sampled_from(["append", "pop", "set"]))
            if choice == "append":
                value.append(draw(SCALARS))
            elif choice == "pop" and value:
                value.pop(draw(st.integers(0, len(value) - 1)))
            elif value:
                value[draw(st.integers(0, len(value) - 1))] = draw(st.sampled_from(HOSTILE_SCALARS))
        elif op == "wrap":
            parent[key] = [value]
        elif op == "retype":  # a table where a value belongs and the reverse
            parent[key] = {"value": value} if not isinstance(value, dict) else draw(SCALARS)
    return doc


def dumps(doc: dict) -> str | None:
    """TOML text of ``doc``; None when the mutations made a document TOML cannot express
    (tomli_w refuses, e.g., a key path that is both a table and a value)."""
    try:
        return tomli_w.dumps(doc)
    except (TypeError, ValueError):
        return None


_NUMBER = re.compile(r"(?<=[=\[,] )-?\d[\d._eE+-]*")


@st.composite
def damaged_text(draw, text: str) -> bytes:
    """TOML text with 1-3 of: truncation, byte flips, a duplicated or deleted line, a number
    replaced by a huge literal (over Python's 4300-digit limit, or a long hex one), a value
    replaced by deeply nested arrays or inline tables."""
    data = text
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "dupline", "delline", "hugeint", "hexint", "nest", "nan"]))
        lines = data.splitlines(keepends=True)
        if op == "truncate" and data:
            data = data[: draw(st.integers(0, len(data) - 1))]
        elif op == "flip" and data:
            raw = bytearray(data.encode("utf-8", "surrogatepass"))
            raw[draw(st.integers(0, len(raw) - 1))] ^= 1 << draw(st.integers(0, 7))
            data = raw.decode("utf-8", "replace")
        elif op in ("dupline", "delline") and lines:
            i = draw(st.integers(0, len(lines) - 1))
            lines[i:i + 1] = [lines[i]] * (2 if op == "dupline" else 0)
            data = "".join(lines)
        elif op in ("hugeint", "hexint", "nest", "nan"):
            spots = [m.span() for m in _NUMBER.finditer(data)]
            if not spots:
                continue
            a, b = draw(st.sampled_from(spots))
            if op == "hugeint":
                new = "9" * draw(st.sampled_from([20, 310, 4300, 4301, 6000]))
            elif op == "hexint":
                new = "0x" + "f" * draw(st.sampled_from([16, 17, 300, 4000]))
            elif op == "nan":
                new = draw(st.sampled_from(["nan", "+nan", "-nan", "inf", "-inf", "+inf", "1e999", "-1e999"]))
            else:
                depth = draw(st.sampled_from([2, 50, 200, 400, 1000, 5000]))
                new = ("[" * depth + "1" + "]" * depth if draw(st.booleans())
                       else "{a = " * depth + "1" + "}" * depth)
            data = data[:a] + new + data[b:]
    return data.encode("utf-8", "surrogatepass")


def toml_like(names: list[str]):
    """Lines of ``[section]`` and ``key = value`` over the schema's own names, and junk lines."""
    key = st.sampled_from(names) | st.text(alphabet="abcdefghijklmnopqrstuvwxyz_.\"' ", min_size=1, max_size=10)
    value = st.sampled_from(["1", "-1", "0.5", "nan", "inf", "-inf", "1e999", "true", '"x"', "[1, 2]", "[]",
                             "[1, 2, 3, 4]", "[nan, 1]", "{a = 1}", "0x7fffffffffffffff", "99999999999999999999",
                             "1979-05-27", "'''", '"""', "[", "="])
    line = (st.builds(lambda k, v: f"{k} = {v}\n", key, value) | st.builds(lambda k: f"[{k}]\n", key)
            | st.builds(lambda k: f"[[{k}]]\n", key) | st.text(max_size=30).map(lambda t: t + "\n"))
    return st.lists(line, max_size=30).map("".join)


@st.composite
def file_bytes(draw, base: dict, base_text: str, names: list[str]) -> bytes:
    """Bytes of a hostile file derived from a real document (``base``, its text ``base_text``)."""
    kind = draw(st.sampled_from(["doc", "doc", "doc", "text", "text", "like", "random", "utf8"]))
    if kind == "doc":
        text = dumps(draw(mutated_doc(base, names)))
        if text is None:
            text = base_text
        if draw(st.booleans()):
            return draw(damaged_text(text))
        return text.encode("utf-8", "surrogatepass")
    if kind == "text":
        return draw(damaged_text(base_text))
    if kind == "like":
        return draw(toml_like(names)).encode("utf-8", "surrogatepass")
    if kind == "utf8":
        return draw(st.text(max_size=300)).encode("utf-8", "surrogatepass")
    return draw(st.binary(max_size=400))


def schema_names(doc: dict) -> list[str]:
    return sorted({str(p[-1]) for p, _ in _paths(doc) if isinstance(p[-1], str)}) + ["extra", "segment", "meta"]
