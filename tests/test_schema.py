"""The one strict YAML -> dataclass loader: every type rule, unions, overrides, suggestions, files."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import pytest

from nerf import schema
from nerf.errors import UserError


class LoadError(UserError):
    """The caller's error class: the loader raises exactly it."""


@dataclass(kw_only=True)
class Point:
    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "point"
    TAG_ALIASES: ClassVar[tuple[str, ...]] = ("dot",)
    position: tuple[float, float, float]
    """Required."""


@dataclass(kw_only=True)
class Sun:
    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "sun"
    power: float = 1.0
    """Must be positive."""

    def __post_init__(self) -> None:
        if self.power <= 0:
            raise ValueError(f"power must be > 0, got {self.power}")


@dataclass(kw_only=True)
class Placed:
    shape: Point | Sun = field(metadata=schema.INLINE)
    """Written inline."""
    label: str = ""
    """The holder's own key."""


@dataclass(kw_only=True)
class Inner:
    width: int = 4
    """An int."""
    rate: float = 0.5
    """A float."""


@dataclass(kw_only=True)
class Root:
    count: int = 1
    """An int."""
    rate: float = 1.0
    """A float."""
    flag: bool = False
    """A bool."""
    name: str = "x"
    """A str."""
    maybe: int | None = None
    """An int or null."""
    mode: Literal["fast", "slow"] = "fast"
    """A literal."""
    sizes: list[int] = field(default_factory=list)
    """A list."""
    many: tuple[float, ...] = ()
    """A variadic tuple."""
    pair: tuple[int, str] = (0, "a")
    """A fixed tuple."""
    scale: float | tuple[float, float, float] = 1.0
    """A scalar or a 3-vector."""
    colour: str | list[float] = "white"
    """A name or an RGB list."""
    light: Point | Sun = field(default_factory=Sun)
    """A tagged union."""
    lights: list[Point | Sun] = field(default_factory=list)
    """A list of a tagged union."""
    placed: list[Placed] = field(default_factory=list)
    """Holders of an inline union."""
    extra: Any = None
    """Anything."""
    inner: Inner = field(default_factory=Inner)
    """A section."""
    learning: float = 0.1
    """Elsewhere-suggestion target (``inner.learnin`` -> ``learning``)."""


def load(data: Any, source: str = "file.yaml") -> Root:
    return schema.load(Root, data, source=source, error=LoadError)


def assert_load_fails(data: Any, *fragments: str) -> str:
    with pytest.raises(LoadError) as info:
        load(data)
    message = str(info.value)
    assert message.startswith("file.yaml: ") and "\n" not in message
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_defaults_and_every_plain_type():
    assert load({}) == Root()
    root = load(
        {
            "count": 3,
            "rate": 2,
            "flag": True,
            "name": "n",
            "maybe": 5,
            "mode": "slow",
            "sizes": [1, 2],
            "many": [1, 2.5],
            "pair": [1, "b"],
            "scale": [1, 2, 3],
            "colour": [0.5, 0.5, 0.5],
            "extra": {"any": ["thing"]},
            "inner": {"width": 8},
        }
    )
    assert root.count == 3 and root.rate == 2.0 and isinstance(root.rate, float)
    assert root.flag is True and root.name == "n" and root.maybe == 5 and root.mode == "slow"
    assert root.sizes == [1, 2] and root.many == (1.0, 2.5) and root.pair == (1, "b")
    assert root.scale == (1.0, 2.0, 3.0) and root.colour == [0.5, 0.5, 0.5]
    assert root.extra == {"any": ["thing"]} and root.inner == Inner(width=8)


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        ({"count": True}, "key 'count' expects int, got bool True"),
        ({"count": 1.5}, "key 'count' expects int, got float 1.5"),
        ({"flag": 1}, "key 'flag' expects bool, got int 1"),
        ({"name": 3}, "key 'name' expects str, got int 3"),
        ({"rate": "fast"}, "key 'rate' expects float, got str 'fast'"),
        ({"rate": False}, "key 'rate' expects float, got bool False"),
        ({"maybe": "x"}, "key 'maybe' expects int or null, got str 'x'"),
        ({"sizes": 3}, "key 'sizes' expects a list of int, got int 3"),
        ({"sizes": [1, "a"]}, "key 'sizes[1]' expects int, got str 'a'"),
        ({"pair": [1]}, "key 'pair' expects [int, str], got list [1]"),
        ({"pair": [1, 2]}, "key 'pair[1]' expects str, got int 2"),
        ({"inner": 3}, "key 'inner' expects a mapping, got int 3"),
        ({"inner": {"width": "w"}}, "key 'inner.width' expects int"),
        ({"scale": None}, "key 'scale' expects float or [float, float, float], got null"),
    ],
)
def test_wrong_types_name_the_key_and_the_type(data, fragment):
    assert_load_fails(data, fragment)


def test_floats_take_numeric_strings_and_must_be_finite():
    # PyYAML reads 5e-4 (no dot) as a string.
    assert load({"rate": "5e-4"}).rate == 5e-4
    assert load({"many": ["1e3", 2]}).many == (1000.0, 2.0)
    for bad in (math.inf, -math.inf, math.nan, "inf", "nan"):
        assert_load_fails({"rate": bad}, "key 'rate' expects a finite number")
    assert_load_fails({"scale": math.inf}, "key 'scale' expects a finite number")


def test_literal_suggests_the_nearest_value():
    assert_load_fails({"mode": "slwo"}, "key 'mode' has unknown value 'slwo'; did you mean 'slow'?")
    assert_load_fails({"mode": 3}, "key 'mode' has unknown value 3 (one of 'fast', 'slow')")


def test_plain_union_reports_the_alternative_of_the_values_kind():
    # A list goes to the 3-vector: its item error is reported, not "expects float or ...".
    assert_load_fails({"scale": [1, "a", 3]}, "key 'scale[1]' expects float, got str 'a'")
    # A wrong-length list is a mismatch of the whole union.
    assert_load_fails(
        {"scale": [1, 2]}, "key 'scale' expects float or [float, float, float], got list"
    )
    assert_load_fails({"colour": ["r", 0, 0]}, "key 'colour[0]' expects float, got str 'r'")
    assert_load_fails({"colour": 3}, "key 'colour' expects str or a list of float, got int 3")
    assert load({"colour": "black"}).colour == "black"


def test_tagged_unions_choose_by_the_tag():
    root = load(
        {
            "light": {"type": "point", "position": [0, 0, 1]},
            "lights": [{"type": "sun", "power": 2}, {"type": "dot", "position": [1, 1, 1]}],
        }
    )
    assert root.light == Point(position=(0.0, 0.0, 1.0))
    assert root.lights == [Sun(power=2.0), Point(position=(1.0, 1.0, 1.0))]
    assert_load_fails({"light": {"power": 1}}, "key 'light' needs 'type' (one of 'point', 'sun')")
    assert_load_fails(
        {"light": {"type": "sn"}}, "key 'light.type' has unknown value 'sn'; did you mean 'sun'?"
    )
    assert_load_fails({"light": {"type": ["sun"]}}, "key 'light.type' has unknown value ['sun']")
    assert_load_fails(
        {"light": "sun"}, "key 'light' expects a mapping with type: point|sun, got str 'sun'"
    )
    assert_load_fails({"lights": [{"type": "point"}]}, "missing required key 'lights[0].position'")
    assert_load_fails({"lights": [{"type": "sun", "powr": 1}]}, "unknown key 'lights[0].powr'")


def test_inline_union_takes_the_holders_other_keys():
    root = load({"placed": [{"type": "sun", "power": 3, "label": "a"}]})
    assert root.placed == [Placed(shape=Sun(power=3.0), label="a")]
    assert schema.dump(root)["placed"] == [{"type": "sun", "power": 3.0, "label": "a"}]
    assert_load_fails({"placed": [{"label": "a"}]}, "key 'placed[0]' needs 'type'")
    assert_load_fails(
        {"placed": [{"type": "sun", "lable": "a"}]},
        "unknown key 'placed[0].lable'; did you mean 'placed[0].label'?",
    )


@dataclass
class Pair:
    low: float = 0.0
    high: float = 1.0

    def __post_init__(self):
        if not self.low < self.high:
            raise ValueError(f"need low < high, got {self.low}, {self.high}")


@dataclass
class Holder:
    pair: Pair = field(default_factory=Pair)


def test_post_init_errors_name_the_key_or_the_section():
    """A check's message that starts with a field name is about that key; any other names the
    section it failed in."""
    assert_load_fails({"light": {"type": "sun", "power": -1}}, "key 'light.power' must be > 0")

    with pytest.raises(LoadError, match=r"^src: invalid value in 'pair': need low < high"):
        schema.load(Holder, {"pair": {"low": 2}}, source="src", error=LoadError)


def test_unknown_keys_suggest_a_sibling_or_a_clearly_better_key_elsewhere():
    assert_load_fails({"cuont": 1}, "unknown key 'cuont'; did you mean 'count'?")
    assert_load_fails(
        {"inner": {"widht": 1}}, "unknown key 'inner.widht'; did you mean 'inner.width'?"
    )
    assert_load_fails(
        {"inner": {"learnin": 1}}, "unknown key 'inner.learnin'; did you mean 'learning'?"
    )
    message = assert_load_fails({"zzzzzz": 1}, "unknown key 'zzzzzz'; valid keys: count, rate")
    assert "did you mean" not in message
    assert_load_fails({1: 2}, "unknown key '1'")


def test_the_top_level_must_be_a_mapping():
    assert_load_fails([1, 2], "the top level must be a mapping, got list [1, 2]")


def test_unsupported_annotations_are_schema_bugs():
    @dataclass
    class Bad:
        value: set[int] = field(default_factory=set)

    with pytest.raises(TypeError, match="unsupported annotation"):
        schema.load(Bad, {"value": [1]}, source="s", error=LoadError)


def test_dump_inverts_load():
    root = load(
        {
            "pair": [2, "z"],
            "many": [1, 2],
            "light": {"type": "dot", "position": [1, 2, 3]},
            "placed": [{"type": "point", "position": [0, 0, 0]}],
        }
    )
    data = schema.dump(root)
    assert data["light"] == {"type": "point", "position": [1.0, 2.0, 3.0]}
    assert data["pair"] == [2, "z"] and data["many"] == [1.0, 2.0]
    assert load(data) == root


def test_type_names():
    assert schema.type_name(int | None) == "int or null"
    assert schema.type_name(list[float]) == "a list of float"
    assert schema.type_name(tuple[float, float]) == "[float, float]"
    assert schema.type_name(Point | Sun | None) == "null or a mapping with type: point|sun"
    assert schema.type_name(Literal["a", "b"]) == "one of 'a', 'b'"


# --------------------------------------------------------------------------------------------
# Overrides
# --------------------------------------------------------------------------------------------


def override(tree: dict, *items: str) -> dict:
    return schema.apply_overrides(tree, items, Root, error=LoadError)


def test_overrides_set_dotted_keys_with_yaml_values():
    tree = override({"inner": {"rate": 0.1}}, "inner.width=16", "sizes=[1, 2]", "maybe=null")
    assert tree == {"inner": {"rate": 0.1, "width": 16}, "sizes": [1, 2], "maybe": None}
    assert override({}, "name=a b", "rate=5e-4") == {"name": "a b", "rate": "5e-4"}
    assert load(override({}, "rate=5e-4")).rate == 5e-4
    assert override({"inner": None}, "inner.width=2") == {"inner": {"width": 2}}


@pytest.mark.parametrize(
    ("item", "fragment"),
    [
        ("inner.widht=1", "override 'inner.widht=1': unknown key 'inner.widht'; did you mean"),
        ("cuont=1", "unknown key 'cuont'; did you mean 'count'?"),
        ("count", "expected key.sub=value"),
        ("=1", "expected key.sub=value"),
        ("count.x=1", "'count' is not a section, it has no 'x'"),
        ("light.power=1", "'light' is not a section"),
    ],
)
def test_bad_overrides_name_the_override(item, fragment):
    with pytest.raises(LoadError) as info:
        override({}, item)
    assert str(info.value).startswith("command-line override ") and fragment in str(info.value)


# --------------------------------------------------------------------------------------------
# YAML files
# --------------------------------------------------------------------------------------------


def read(path: Path) -> Any:
    return schema.read_yaml(path, what="thing", error=LoadError)


def test_read_yaml(tmp_path):
    path = tmp_path / "a.yaml"
    path.write_text("count: 3\ninner: {width: 2}\n")
    assert load(read(path), str(path)) == Root(count=3, inner=Inner(width=2))
    for empty in ("", "# only a comment\n\n", "~\n"):
        path.write_text(empty)
        with pytest.raises(LoadError, match=r"a\.yaml: the thing file is empty"):
            read(path)
    path.write_text("count: 3\ninner:\n  width: 2\n  width: 3\n")
    with pytest.raises(LoadError, match=r"line 4.*'width' appears twice.*first at line 3"):
        read(path)


def test_yaml_file_errors_are_one_line_naming_the_file(tmp_path):
    with pytest.raises(LoadError, match=r"absent\.yaml: no such thing file$"):
        read(tmp_path / "absent.yaml")
    with pytest.raises(LoadError, match=r": is a folder, expected a YAML thing file$"):
        read(tmp_path)
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: 1\nb: [1, 2\n")
    with pytest.raises(LoadError) as info:
        read(bad)
    assert str(info.value).startswith(f"{bad}: malformed YAML at line 3, column 1: ")
    assert "\n" not in str(info.value)
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(LoadError, match=r"binary\.yaml: cannot read \("):
        read(binary)
