"""The one strict loader from YAML data to typed dataclasses, with overrides and "did you mean".

A schema is a tree of dataclasses; the annotations are the rules. The training config
(:mod:`nerf.config`) and the scene description (:mod:`nerf.scene.description`) both load through
:func:`load`, so a key, a number or a union means the same thing in either file.

Types (an annotation of another kind is a bug in the schema and raises ``TypeError``):

* a dataclass: a mapping of its fields; a field without a default is a *required* key; an unknown
  key is an error that suggests the nearest valid one; a ``ValueError`` (or ``TypeError``) of its
  ``__post_init__`` becomes an error naming the section;
* ``int``: integers, not ``true``/``false``; ``bool``: ``true``/``false`` only; ``str``: strings;
* ``float``: integers, floats and numeric strings (PyYAML reads ``5e-4`` without a dot as a
  string, a YAML 1.1 quirk), finite only;
* ``None``: ``null``; ``Any``: anything, unchecked;
* ``Literal[...]``: one of the listed values (an unknown one suggests the nearest);
* ``list[T]`` and ``tuple[T, ...]``: lists of any length; ``tuple[A, B, C]``: exactly three items;
* unions: ``null`` is accepted if ``None`` is an alternative. A mapping picks a *tagged* dataclass
  alternative by its tag key: dataclasses with ``TAG_KEY`` and ``TAG`` class variables (and
  optionally ``TAG_ALIASES``), e.g. ``{type: point, ...}``. Otherwise the first plain alternative
  that accepts the value wins; if none does and an alternative of the value's kind (list, mapping
  or scalar) failed below this key (an item, a field, an invalid value), that error is reported;
  else the error names all alternatives.

A dataclass field with ``metadata=INLINE`` (a tagged union) is written *inline*: the keys
of the section that are not the dataclass's own go to it, tag included. ``{shape: box, size: ...,
material: ...}`` is a surface whose ``shape`` field holds the box.

Errors are one line, raised as the caller's subclass of :class:`nerf.errors.UserError`, and name
the source (a file, or a command-line override) and the dotted key (``volumes[0].count``).
An unknown key suggests its nearest sibling, or a key of a similar name elsewhere in the schema
when that one is clearly better (``train.lr`` -> ``optimiser.lr``).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import os
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, NoReturn, TypeVar

import yaml

from nerf.errors import UserError

__all__ = [
    "INLINE",
    "apply_overrides",
    "dump",
    "load",
    "nearest",
    "parse_override_value",
    "read_yaml",
    "type_name",
]

T = TypeVar("T")

_INLINE = "schema_inline"
INLINE: Mapping[str, Any] = types.MappingProxyType({_INLINE: True})
"""``dataclasses.field(metadata=INLINE)``: the field (a tagged union) is written inline, its keys
next to those of the dataclass that holds it."""
_NONE = type(None)
_SUGGEST_CUTOFF = 0.4
"""Least similarity (``difflib`` ratio of the leaf names) of a suggested sibling key."""
_ELSEWHERE_CUTOFF = 0.8
"""Least similarity of a key suggested from another section of the schema."""


# --------------------------------------------------------------------------------------------
# Names, descriptions and suggestions
# --------------------------------------------------------------------------------------------


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _is_tagged(tp: Any) -> bool:
    return dataclasses.is_dataclass(tp) and getattr(tp, "TAG", None) is not None


def _tags(cls: type) -> tuple[str, ...]:
    return (cls.TAG, *getattr(cls, "TAG_ALIASES", ()))


def type_name(tp: Any) -> str:
    """What an annotation accepts, as error messages say it: ``int or null``, ``[float, float]``."""
    if tp is Any:
        return "anything"
    if tp is _NONE:
        return "null"
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if _is_union(tp) or _is_tagged(tp):
        options = args if _is_union(tp) else (tp,)
        tagged = [a for a in options if _is_tagged(a)]
        names = [type_name(a) for a in options if not _is_tagged(a)]
        if tagged:
            names.append(f"a mapping with {tagged[0].TAG_KEY}: {'|'.join(a.TAG for a in tagged)}")
        return " or ".join(names)
    if origin is Literal:
        return "one of " + ", ".join(map(repr, args))
    if origin is list or (origin is tuple and len(args) == 2 and args[1] is Ellipsis):
        return f"a list of {type_name(args[0])}"
    if origin is tuple:
        return "[" + ", ".join(type_name(a) for a in args) + "]"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return getattr(tp, "__name__", str(tp))


def _describe(value: Any) -> str:
    if value is None:
        return "null"
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) < 40 else text[:37] + '...'}"


def _join(where: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{where}[{key}]"
    return f"{where}.{key}" if where else key


def nearest(name: str, options: Iterable[str]) -> str | None:
    """The option most like ``name`` (``difflib`` ratio >= 0.5), or ``None``."""
    close = difflib.get_close_matches(name, list(options), n=1, cutoff=0.5)
    return close[0] if close else None


def _unknown_value(key: str, value: Any, options: Iterable[Any]) -> str:
    options = list(options)
    close = nearest(value, map(str, options)) if isinstance(value, str) else None
    hint = f"; did you mean {close!r}?" if close else ""
    listed = ", ".join(map(repr, options))
    return f"key '{key}' has unknown value {value!r}{hint} (one of {listed})"


def _fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init]


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


@functools.cache
def _static_keys(cls: type, prefix: str = "") -> tuple[str, ...]:
    """Every dotted key reachable through plain dataclass sections of ``cls``, sections included
    (not through lists or unions, whose keys need an index or a tag)."""
    keys: list[str] = []
    for f in _fields(cls):
        dotted = prefix + f.name
        keys.append(dotted)
        hint = _hints(cls)[f.name]
        if dataclasses.is_dataclass(hint) and not _is_tagged(hint):
            keys.extend(_static_keys(hint, dotted + "."))
    return tuple(keys)


def _suggest(key: str, where: str, siblings: list[str], root: type) -> str:
    """``; did you mean 'x.y'?`` for an unknown ``key`` in section ``where``: its nearest sibling,
    unless a key of a similar leaf name elsewhere in the schema is a clearly better match."""

    def score(candidate: str) -> float:
        return difflib.SequenceMatcher(None, key, candidate.rsplit(".", 1)[-1]).ratio()

    best = max(siblings, key=score, default=None)
    elsewhere = max(_static_keys(root), key=score, default=None)
    if elsewhere is not None and score(elsewhere) >= _ELSEWHERE_CUTOFF:
        if best is None or score(elsewhere) > score(best):
            return f"; did you mean '{elsewhere}'?"
    if best is not None and score(best) >= _SUGGEST_CUTOFF:
        return f"; did you mean '{_join(where, best)}'?"
    return "; valid keys: " + ", ".join(siblings)


# --------------------------------------------------------------------------------------------
# Conversion
# --------------------------------------------------------------------------------------------


class _Mismatch(Exception):
    """The value is not of the annotated type at this very key (the caller names the type)."""


def _kind(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "list"
    return "mapping" if isinstance(value, Mapping) else "scalar"


def _annotation_kind(tp: Any) -> str:
    if typing.get_origin(tp) in (list, tuple):
        return "list"
    return "mapping" if dataclasses.is_dataclass(tp) else "scalar"


class _Loader:
    def __init__(self, root: type, source: str, error: type[UserError]):
        self.root = root
        self.source = source
        self.error = error

    def fail(self, message: str) -> NoReturn:
        raise self.error(f"{self.source}: {message}")

    def value(self, tp: Any, value: Any, where: str, extra: tuple[str, ...] = ()) -> Any:
        """``value`` converted to ``tp``; a mismatch is an error naming ``where`` and ``tp``."""
        try:
            return self.convert(tp, value, where, extra)
        except _Mismatch:
            self.fail(f"key '{where}' expects {type_name(tp)}, got {_describe(value)}")

    def convert(self, tp: Any, value: Any, where: str, extra: tuple[str, ...] = ()) -> Any:
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if tp is Any:
            return value
        if _is_union(tp):
            return self.union(args, value, where, extra)
        if _is_tagged(tp):
            return self.union((tp,), value, where, extra)
        if dataclasses.is_dataclass(tp):
            return self.build(tp, value, where, extra)
        if origin is Literal:
            if not any(type(value) is type(a) and value == a for a in args):
                self.fail(_unknown_value(where, value, args))
            return value
        if origin in (list, tuple):
            if not isinstance(value, list | tuple):
                raise _Mismatch
            if origin is list or (len(args) == 2 and args[1] is Ellipsis):
                items = [self.value(args[0], v, _join(where, i)) for i, v in enumerate(value)]
                return items if origin is list else tuple(items)
            if len(value) != len(args):
                raise _Mismatch
            return tuple(
                self.value(a, v, _join(where, i))
                for i, (a, v) in enumerate(zip(args, value, strict=True))
            )
        if tp is float:
            return self.number(value, where)
        if tp is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise _Mismatch
            return value
        if tp in (bool, str):
            if not isinstance(value, tp):
                raise _Mismatch
            return value
        if tp is _NONE:
            if value is not None:
                raise _Mismatch
            return None
        raise TypeError(f"schema: unsupported annotation {tp!r} at {where or 'the top level'}")

    def number(self, value: Any, where: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise _Mismatch
        try:
            number = float(value)
        except (ValueError, OverflowError):
            raise _Mismatch from None
        if not math.isfinite(number):
            self.fail(f"key '{where}' expects a finite number, got {value!r}")
        return number

    def union(self, args: tuple, value: Any, where: str, extra: tuple[str, ...]) -> Any:
        if value is None:
            if _NONE in args:
                return None
            raise _Mismatch
        options = [a for a in args if a is not _NONE]
        tagged = [a for a in options if _is_tagged(a)]
        if tagged and isinstance(value, Mapping):
            return self.tagged(tagged, value, where, extra)
        deep = []
        for option in options:
            if _is_tagged(option):
                continue
            try:
                return self.convert(option, value, where)
            except _Mismatch:
                continue
            except self.error as error:  # failed below this key, or an invalid value
                if _annotation_kind(option) == _kind(value):
                    deep.append(error)
        if deep:
            raise deep[0]
        raise _Mismatch

    def tagged(self, tagged: list, value: Mapping, where: str, extra: tuple[str, ...]) -> Any:
        key = tagged[0].TAG_KEY
        by_tag = {tag: cls for cls in tagged for tag in _tags(cls)}
        names = [cls.TAG for cls in tagged]
        if key not in value:
            self.fail(f"key '{where}' needs '{key}' (one of {', '.join(map(repr, names))})")
        tag = value[key]
        if not isinstance(tag, str) or tag not in by_tag:
            self.fail(_unknown_value(_join(where, key), tag, names))
        rest = {k: v for k, v in value.items() if k != key}
        return self.build(by_tag[tag], rest, where, (*extra, key))

    def build(self, cls: type, value: Any, where: str, extra: tuple[str, ...] = ()) -> Any:
        if not isinstance(value, Mapping):
            raise _Mismatch
        fields = _fields(cls)
        hints = _hints(cls)
        inline = next((f for f in fields if f.metadata.get(_INLINE)), None)
        own = [f.name for f in fields if f is not inline]
        rest = {}
        for key, item in value.items():
            if isinstance(key, str) and key in own:
                continue
            if inline is not None:
                rest[key] = item
                continue
            siblings = [*own, *extra]
            self.fail(
                f"unknown key '{_join(where, str(key))}'"
                + _suggest(str(key), where, siblings, self.root)
            )
        kwargs = {}
        for f in fields:
            if f is inline:
                kwargs[f.name] = self.value(hints[f.name], rest, where, (*own, *extra))
            elif f.name in value:
                kwargs[f.name] = self.value(hints[f.name], value[f.name], _join(where, f.name))
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                self.fail(f"missing required key '{_join(where, f.name)}'")
        try:
            return cls(**kwargs)
        except (ValueError, TypeError) as error:
            self.fail(_invalid_message(str(error), where, own))


def _invalid_message(message: str, where: str, names: list[str]) -> str:
    """A dataclass's own check (``__post_init__``) as an error: a message that starts with one
    of its field names (``eps must be > 0, got -1``) is about that key and names it in full
    (``key 'optimiser.eps' must be > 0, got -1``); any other names the section."""
    first, _, rest = message.partition(" ")
    if first in names and rest:
        return f"key '{_join(where, first)}' {rest}"
    return f"invalid value in '{where}': {message}" if where else f"invalid value: {message}"


def load(schema: type[T], data: Any, *, source: str, error: type[UserError]) -> T:
    """Builds the dataclass ``schema`` from plain data (parsed YAML), strictly.

    Args:
        schema: the root dataclass.
        data: a mapping of its keys.
        source: names the origin in error messages (a file path, an override).
        error: the :class:`~nerf.errors.UserError` subclass to raise.

    Raises:
        error: unknown key, missing required key, wrong type or invalid value; one line naming
            ``source`` and the dotted key.
    """
    loader = _Loader(schema, source, error)
    if not isinstance(data, Mapping):
        loader.fail(f"the top level must be a mapping, got {_describe(data)}")
    return loader.build(schema, data, "")


def dump(obj: Any) -> Any:
    """A schema instance as plain data (tags included, inline fields flattened, tuples as lists):
    what :func:`load` turns back into an equal instance."""
    if dataclasses.is_dataclass(obj):
        out = {obj.TAG_KEY: obj.TAG} if _is_tagged(type(obj)) else {}
        for f in dataclasses.fields(obj):
            value = dump(getattr(obj, f.name))
            if f.metadata.get(_INLINE):
                out.update(value)
            else:
                out[f.name] = value
        return out
    if isinstance(obj, list | tuple):
        return [dump(v) for v in obj]
    return obj


# --------------------------------------------------------------------------------------------
# YAML files and command-line overrides
# --------------------------------------------------------------------------------------------


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader, but a key twice in one mapping is an error (not last-one-wins)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: dict[Any, yaml.Node] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if not isinstance(key, typing.Hashable):
                continue  # reported by the base class
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f"key {key!r} appears twice in one mapping (first at line "
                    f"{seen[key].start_mark.line + 1})",
                    key_node.start_mark,
                )
            seen[key] = key_node
        return super().construct_mapping(node, deep=deep)


def read_yaml(path: str | os.PathLike, *, what: str, error: type[UserError]) -> Any:
    """The parsed content of a YAML file.

    Args:
        path: the file.
        what: what the file is, for messages (``config``: "no such config file").
        error: the :class:`~nerf.errors.UserError` subclass to raise.

    Raises:
        error: the file is missing, a folder, unreadable, empty (nothing but comments), or
            malformed (with line and column), or a mapping in it has a key twice.
    """
    path = Path(path)
    if not path.exists():
        raise error(f"{path}: no such {what} file")
    if path.is_dir():
        raise error(f"{path}: is a folder, expected a YAML {what} file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as problem:
        raise error(f"{path}: cannot read ({problem})") from None
    try:
        data = yaml.load(text, Loader=_StrictLoader)
    except yaml.YAMLError as problem:
        mark = getattr(problem, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        reason = getattr(problem, "problem", None) or str(problem).splitlines()[0]
        raise error(f"{path}: malformed YAML{at}: {reason}") from None
    if data is None:  # nothing but comments (or a bare null)
        raise error(f"{path}: the {what} file is empty (write {{}} for all the defaults)")
    return data


def parse_override_value(text: str) -> Any:
    """YAML scalar/flow syntax: ``1e-3`` -> float, ``[1, 1, 1]`` -> list, ``null`` -> None; text
    that is not YAML stays text."""
    try:
        return yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError:
        return text


def apply_overrides(
    tree: dict[str, Any], overrides: Iterable[str], schema: type, *, error: type[UserError]
) -> dict[str, Any]:
    """Applies ``key.sub=value`` strings to plain data of ``schema`` (in place, also returned).

    Each part of the key is checked against the schema's sections (plain dataclass fields); the
    value is parsed as YAML and checked when the tree is loaded.

    Raises:
        error: an override without ``=``, naming an unknown key, or going into a non-section.
    """
    for override in overrides:
        source = f"command-line override {override!r}"
        key, sep, text = override.partition("=")
        key = key.strip()
        if not sep or not key:
            raise error(f"{source}: expected key.sub=value")
        _set_dotted(_Loader(schema, source, error), tree, key, parse_override_value(text))
    return tree


def _set_dotted(loader: _Loader, tree: dict[str, Any], dotted: str, value: Any) -> None:
    """Sets ``tree[a][b][c] = value`` for ``a.b.c``, checking each part against the schema."""
    parts = dotted.split(".")
    cls: Any = loader.root
    node, where = tree, ""
    for i, part in enumerate(parts):
        names = [f.name for f in _fields(cls)]
        if part not in names:
            loader.fail(
                f"unknown key '{_join(where, part)}'" + _suggest(part, where, names, loader.root)
            )
        if i == len(parts) - 1:
            node[part] = value
            return
        hint = _hints(cls)[part]
        if not dataclasses.is_dataclass(hint) or _is_tagged(hint):
            loader.fail(f"'{_join(where, part)}' is not a section, it has no '{parts[i + 1]}'")
        child = node.get(part)
        if not isinstance(child, dict):
            child = {} if not isinstance(child, Mapping) else dict(child)
            node[part] = child
        node, cls, where = child, hint, _join(where, part)
