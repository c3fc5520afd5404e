"""One declarative schema for every setting: scenario sections and controller settings.

A :class:`Field` declares one key once — its kind, default, unit, bounds, allowed values and doc —
and everything else follows from it: validation (every problem in one pass, each with its dotted
path), the defaults, the documentation tables (:meth:`Section.doc_table`) and the list of documented
keys (:meth:`Section.keys`) that the tests compare with what is parsed.

Kinds (numeric kinds reject booleans, NaN and ±inf by construction):

======== ==============================================================================
``float``  a finite number, returned as float
``int``    an integer (not a bool)
``bool``   true or false
``str``    a string
``floats`` a list of finite numbers (``length``: the allowed lengths; ``scalar=True``: one number
           stands for ``length`` copies), returned as a tuple of floats
``table``  a TOML table (dict), passed through
``any``    anything (the ``convert`` hook checks it)
======== ==============================================================================

Bounds ``min``/``max`` are inclusive unless ``min_exclusive``/``max_exclusive``; for ``floats`` they
apply to every element. ``nullable=True`` accepts ``false`` (TOML has no null) or ``"none"`` as None.
``convert(value)`` turns an accepted value into the stored one or raises ``ValueError(message)``;
``check(value)`` returns a message or None for any further rule.

A controller's settings are a frozen dataclass whose fields are declared with :func:`setting`;
:func:`settings_section` turns it into a :class:`Section` and :func:`parse_settings` validates a
table into an instance.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from districtfr.core.errors import InputError

__all__ = ["REQUIRED", "KINDS", "Field", "Section", "SchemaError", "setting", "settings_section",
           "parse_settings", "validate_settings", "doc_table", "array_of_tables", "is_finite_number"]


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


#: default of a field that must be given
REQUIRED: Any = _Required()

KINDS = ("float", "int", "bool", "str", "floats", "table", "any")


class SchemaError(InputError):
    """Settings that do not validate; ``problems`` lists each one as ``"dotted.path: what is wrong"``."""

    def __init__(self, problems: list[str], what: str = "settings") -> None:
        super().__init__(f"invalid {what}: " + "; ".join(problems), problems=problems, source=what)


def array_of_tables(v) -> str | None:
    """A ``check`` for an ``any`` field holding ``[[…]]`` tables (validated further by their user)."""
    if isinstance(v, (list, tuple)) and all(isinstance(e, Mapping) for e in v):
        return None
    return f"must be an array of tables ([[…]]), got {v!r}"


def is_finite_number(v) -> bool:
    """The project's one test of "a finite number": an int or float (numpy's too), not a bool, not
    NaN, not ±inf."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_)) \
        and math.isfinite(v)



@dataclasses.dataclass(frozen=True)
class Field:
    """One key of a section (see the module docstring for the kinds and hooks)."""

    name: str
    kind: str
    default: Any = None
    unit: str = ""
    doc: str = ""
    min: float | None = None
    max: float | None = None
    min_exclusive: bool = False
    max_exclusive: bool = False
    choices: tuple | None = None
    length: int | tuple[int, ...] | None = None
    scalar: bool = False
    nullable: bool = False
    increasing: bool = False
    convert: Callable[[Any], Any] | None = None
    check: Callable[[Any], str | None] | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"field {self.name!r}: kind {self.kind!r} is not one of {KINDS}")

    # -- description ------------------------------------------------------------------------------

    @property
    def lengths(self) -> tuple[int, ...] | None:
        if self.length is None:
            return None
        return (self.length,) if isinstance(self.length, int) else tuple(self.length)

    def type_text(self) -> str:
        """The kind as a reader sees it, e.g. ``2 numbers``, ``integer ≥ 1``, ``"fmu" | "python"``."""
        if self.choices is not None:
            text = " | ".join(_toml(c) for c in self.choices)
        elif self.kind == "floats":
            n = self.lengths
            text = ("numbers" if n is None else " or ".join(map(str, n)) + " numbers")
            if self.scalar and 1 not in (n or ()):
                text += " (or one)"
        else:
            text = {"float": "number", "int": "integer", "bool": "true | false", "str": "string",
                    "table": "table", "any": "value"}[self.kind]
        bound = self.bound_text()
        if bound:
            text += " " + bound
        if self.nullable:
            text += ", or false"
        return text

    def bound_text(self) -> str:
        parts = []
        if self.min is not None:
            parts.append(("> " if self.min_exclusive else "≥ ") + f"{self.min:g}")
        if self.max is not None:
            parts.append(("< " if self.max_exclusive else "≤ ") + f"{self.max:g}")
        return ", ".join(parts)

    # -- validation -------------------------------------------------------------------------------

    def validate(self, value: Any) -> Any:
        """The stored value of an accepted ``value``; raises ``ValueError(message)`` otherwise."""
        if self.nullable and (value is None or value is False or value == "none"):
            return None
        k = self.kind
        if k == "float":
            if not is_finite_number(value):
                raise ValueError(f"must be a finite number, got {value!r}")
            value = float(value)
            self._bounds(value)
        elif k == "int":
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"must be an integer, got {value!r}")
            self._bounds(value)
        elif k == "bool":
            if not isinstance(value, bool):
                raise ValueError(f"must be true or false, got {value!r}")
        elif k == "str":
            if not isinstance(value, str):
                raise ValueError(f"must be a string, got {value!r}")
        elif k == "floats":
            value = self._floats(value)
        elif k == "table":
            if not isinstance(value, Mapping):
                raise ValueError(f"must be a table, got {value!r}")
            value = dict(value)
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"must be one of {', '.join(_toml(c) for c in self.choices)}, got {value!r}")
        if self.convert is not None:
            value = self.convert(value)
        if self.check is not None:
            msg = self.check(value)
            if msg:
                raise ValueError(msg)
        return value

    def _floats(self, value) -> tuple[float, ...]:
        n = self.lengths
        if self.scalar and is_finite_number(value):
            value = [value] * (n[0] if n else 1)
        want = ("a list of " + (" or ".join(map(str, n)) if n else "") + " finite numbers").replace("  ", " ")
        if self.scalar:
            want += " or one number"
        if not (isinstance(value, (list, tuple)) and all(is_finite_number(v) for v in value)):
            raise ValueError(f"must be {want}, got {value!r}")
        if n is not None and len(value) not in n:
            raise ValueError(f"must be {want}, got {len(value)} numbers")
        out = tuple(float(v) for v in value)
        for v in out:
            self._bounds(v)
        if self.increasing and any(b <= a for a, b in zip(out, out[1:])):
            raise ValueError(f"must be increasing (lo < hi), got {list(out)}")
        return out

    def _bounds(self, v) -> None:
        lo, hi = self.min, self.max
        if lo is not None and (v <= lo if self.min_exclusive else v < lo):
            raise ValueError(f"must be {'>' if self.min_exclusive else '≥'} {lo:g}, got {v!r}")
        if hi is not None and (v >= hi if self.max_exclusive else v > hi):
            raise ValueError(f"must be {'<' if self.max_exclusive else '≤'} {hi:g}, got {v!r}")



@dataclasses.dataclass(frozen=True)
class Section:
    """A table of keys: ``fields``, nested ``sections``; ``array=True`` for an array of tables
    (``[[name]]``, parsed into a list of dicts). ``extra``: what keys not declared may be — None
    (rejected, listing the known ones), a :class:`Field` (each validated as it, e.g. model
    parameters by name), or True (passed through unchecked). ``checks``: cross-field rules
    ``fn(values, path) -> list of problems`` run when the fields themselves are valid."""

    name: str
    fields: tuple[Field, ...] = ()
    doc: str = ""
    sections: tuple[Section, ...] = ()
    array: bool = False
    extra: Field | bool | None = None
    checks: tuple[Callable[[dict, str], list[str]], ...] = ()
    required: bool = False

    def __post_init__(self) -> None:
        names = [f.name for f in self.fields] + [s.name for s in self.sections]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"section {self.name!r}: keys declared twice: {sorted(dup)}")

    def field(self, name: str) -> Field:
        return next(f for f in self.fields if f.name == name)

    def section(self, name: str) -> Section:
        return next(s for s in self.sections if s.name == name)

    def with_(self, *, fields=(), sections=()) -> Section:
        """This section with more fields and sections (how another module adds its keys)."""
        return dataclasses.replace(self, fields=self.fields + tuple(fields),
                                   sections=self.sections + tuple(sections))

    def known(self) -> list[str]:
        return [f.name for f in self.fields] + [s.name for s in self.sections]

    def keys(self, prefix: str = "") -> list[str]:
        """Every declared key as a dotted path (arrays of tables as ``name[].key``)."""
        out = []
        for f in self.fields:
            out.append(prefix + f.name)
        for s in self.sections:
            p = prefix + s.name + ("[]." if s.array else ".")
            out += s.keys(p) or [p.rstrip(".")]
        return out

    def parse(self, raw: Any, path: str, problems: list[str]) -> Any:
        """Validate ``raw`` (this section's table, or list of tables if ``array``); defaults filled in.

        Every problem is appended to ``problems`` as ``"<path><key>: message"``; an invalid value
        is replaced by its default so that the rest can still be checked. ``path`` ends with a dot
        (``""`` for the root).
        """
        where = path.rstrip(".") or "scenario"
        if self.array:
            if raw is None:
                return []
            if not (isinstance(raw, list) and all(isinstance(e, Mapping) for e in raw)):
                problems.append(f"{where}: must be an array of tables ([[{where}]]), got {raw!r}")
                return []
            return [self._parse_table(e, f"{path.rstrip('.')}[{i}].", problems) for i, e in enumerate(raw)]
        if raw is None:
            raw = {}
        if not isinstance(raw, Mapping):
            problems.append(f"{where}: must be a table, got {type(raw).__name__} {raw!r}")
            raw = {}
        return self._parse_table(raw, path, problems)

    def _parse_table(self, raw: Mapping, path: str, problems: list[str]) -> dict:
        out: dict[str, Any] = {}
        known = set(self.known())
        n_before = len(problems)
        unknown = []
        for key, value in raw.items():
            if key in known:
                continue
            if isinstance(self.extra, Field):
                try:
                    out[key] = self.extra.validate(value)
                except ValueError as exc:
                    problems.append(f"{path}{key}: {exc}")
            elif self.extra is True:
                out[key] = value
            else:
                unknown.append(str(key))
        for key in sorted(unknown):   # every unknown key, sorted
            problems.append(f"{path}{key}: unknown key (known: {', '.join(sorted(known))})")
        for f in self.fields:
            if f.name not in raw:
                if f.default is REQUIRED:
                    problems.append(f"{path}{f.name}: missing" + (f" ({f.doc})" if f.doc else ""))
                    out[f.name] = None
                else:
                    out[f.name] = f.default
                continue
            try:
                out[f.name] = f.validate(raw[f.name])
            except ValueError as exc:
                problems.append(f"{path}{f.name}: {exc}")
                out[f.name] = None if f.default is REQUIRED else f.default
        for s in self.sections:
            sub = raw.get(s.name)
            if sub is None and s.required:   # one problem for the section, not one per required key
                problems.append(f"{path}{s.name}: missing section" + (f" ({s.doc})" if s.doc else ""))
                out[s.name] = s.parse(sub, f"{path}{s.name}.", [])
                continue
            out[s.name] = s.parse(sub, f"{path}{s.name}.", problems)
        if len(problems) == n_before:
            for chk in self.checks:
                problems.extend(chk(out, path))
        return out

    def doc_table(self, prefix: str = "") -> str:
        """The keys as a reStructuredText table: key, kind and bounds, unit, default, doc."""
        return doc_table(self, prefix)


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:g}"
    if v is None:
        return "—"
    return str(v)


def _rows(section: Section, prefix: str) -> list[tuple[str, str, str, str, str]]:
    rows = []
    for f in section.fields:
        default = "required" if f.default is REQUIRED else _toml(f.default)
        rows.append((f"``{prefix}{f.name}``", f.type_text(), f.unit, default, f.doc))
    for s in section.sections:
        p = prefix + s.name + ("[]." if s.array else ".")
        if not s.fields and not s.sections:
            rows.append((f"``{p.rstrip('.')}``", "table", "", "", s.doc))
        rows += _rows(s, p)
    return rows


def doc_table(section: Section, prefix: str = "") -> str:
    """reStructuredText table of a section's keys (see :meth:`Section.doc_table`)."""
    head = ("key", "kind", "unit", "default", "meaning")
    rows = _rows(section, prefix)
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(4)]
    rule = "  ".join("=" * w for w in widths) + "  " + "=" * 40
    lines = [rule, "  ".join(h.ljust(w) for h, w in zip(head, widths)) + "  " + head[4], rule]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[4] for r in rows]
    lines.append(rule)
    return "\n".join(line.rstrip() for line in lines)


# --------------------------------------------------------------------------------------------------
# settings dataclasses
# --------------------------------------------------------------------------------------------------

_SCHEMA_KEY = "schema"


def setting(default: Any, kind: str, **kw) -> Any:
    """A dataclass field declared with its schema: ``x: float = setting(1.0, "float", unit="s", doc=…)``.

    Mutable defaults are not needed: ``floats`` are tuples, tables are passed as None by default.
    """
    spec = Field("", kind, default, **kw)
    if default is REQUIRED:
        return dataclasses.field(metadata={_SCHEMA_KEY: spec})
    return dataclasses.field(default=default, metadata={_SCHEMA_KEY: spec})


def settings_section(cls, name: str = "", doc: str = "", *, sections: tuple[Section, ...] = (),
                     checks=()) -> Section:
    """The :class:`Section` of a settings dataclass whose fields were declared with :func:`setting`
    (fields without a schema, ``init=False`` ones and names starting with ``_`` are not settings)."""
    fields = []
    for f in dataclasses.fields(cls):
        spec = f.metadata.get(_SCHEMA_KEY)
        if spec is None or not f.init or f.name.startswith("_"):
            continue
        fields.append(dataclasses.replace(spec, name=f.name))
    checks = tuple(checks) + tuple(getattr(cls, "schema_checks", ()))
    return Section(name, tuple(fields), doc=doc or (cls.__doc__ or "").strip().split("\n")[0],
                   sections=sections, checks=checks)


def validate_settings(obj) -> None:
    """Check a settings dataclass instance against its own declared fields, as a scenario's table of
    it is checked (kinds, bounds, choices, the class's ``schema_checks``), and store the converted
    values (a list of numbers becomes a tuple); raises :class:`SchemaError` listing every problem.
    Called from the class's ``__post_init__``, so a settings object made in Python is as valid as
    one parsed from a file. Values equal to their field's default are taken as they are."""
    section = settings_section(type(obj))
    raw = {}
    for f in section.fields:
        v = getattr(obj, f.name)
        try:
            same = v is f.default or bool(v == f.default)
        except (TypeError, ValueError):   # (an array compared element-wise)
            same = False
        if not same:
            raw[f.name] = v
    problems: list[str] = []
    values = section.parse(raw, "", problems)
    if problems:
        raise SchemaError(problems, type(obj).__name__)
    for name in raw:
        object.__setattr__(obj, name, values[name])


def parse_settings(cls, raw: Mapping[str, Any] | None, path: str = "", problems: list[str] | None = None,
                   *, section: Section | None = None):
    """Validate ``raw`` against the settings dataclass ``cls``; returns ``(instance, problems)``.

    ``instance`` is None when there are problems (each ``"<path>key: message"``). ``problems``, if
    given, is extended in place (one pass over several sections).
    """
    problems = [] if problems is None else problems
    n0 = len(problems)
    section = section or settings_section(cls)
    values = section.parse(dict(raw or {}), path, problems)
    if len(problems) > n0:
        return None, problems
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    try:
        inst = cls(**{k: v for k, v in values.items() if k in names})
    except (TypeError, ValueError) as exc:   # __post_init__ rules of the class itself
        problems.append(f"{path.rstrip('.') or 'settings'}: {exc}")
        return None, problems
    return inst, problems
