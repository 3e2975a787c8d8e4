"""docs/reference.md against the code: its tables are parsed and checked.

* every fleet.toml key listed exists in the models, with the same default, type and
  range, and every model field is listed (both ways);
* every key listed for ``fleet analyze --json`` and ``fleet sim --json`` is in the
  output of the command, run in-process on examples/paper_physical.toml;
* every key expression listed is one the code builds (messages.py's and bus.py's key
  builders, the recorder's default subscription, the generated ACL), and every key
  builder of messages.py is listed; the wire messages' fields and the MCAP topics are
  those of the code.

Deterministic, and no network: no Zenoh session is opened.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re
import tomllib
import types
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

import annotated_types
import pytest
import zenoh
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from fleet.cli.main import main
from fleet.config import FleetConfig, FleetSection, Link, Robot, ZenohSection, load_config, to_toml
from fleet.net import messages
from fleet.net.bus import Bus
from fleet.net.survey import SurveyRequest
from fleet.recording import mcap_layout
from fleet.recording.recorder import Recorder
from fleet.security.acl import fleet_acl

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = ROOT / "docs" / "reference.md"
PAPER = ROOT / "examples" / "paper_physical.toml"

# -- reading the tables -------------------------------------------------------------------

Row = dict[str, str]


@dataclasses.dataclass
class Section:
    level: int
    title: str
    tables: list[list[Row]]


def _cells(line: str) -> list[str]:
    inner = line.strip()[1:-1]  # the outer pipes
    return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", inner)]


def read_sections(text: str) -> list[Section]:
    sections: list[Section] = [Section(0, "", [])]
    table: list[Row] | None = None
    header: list[str] = []
    for line in text.splitlines():
        heading = re.match(r"^(#+) (.*)$", line)
        if heading:
            sections.append(Section(len(heading[1]), heading[2].strip(), []))
            table = None
        elif line.startswith("|"):
            cells = _cells(line)
            if table is None:
                header, table = cells, []
                sections[-1].tables.append(table)
            elif not all(re.fullmatch(r":?-+:?", c) for c in cells):
                assert len(cells) == len(header), f"reference.md: a row of {len(cells)}: {line}"
                table.append(dict(zip(header, cells, strict=True)))
        else:
            table = None
    return sections


SECTIONS = read_sections(REFERENCE.read_text(encoding="utf-8"))


def under(title: str) -> Iterator[Section]:
    """The section titled ``title`` and the sections below it."""
    start = next(i for i, s in enumerate(SECTIONS) if s.title == title)
    yield SECTIONS[start]
    for s in SECTIONS[start + 1 :]:
        if s.level <= SECTIONS[start].level:
            return
        yield s


def rows(title: str) -> list[Row]:
    found = [row for s in under(title) for table in s.tables for row in table]
    assert found, f"reference.md: no table under {title!r}"
    return found


def code(cell: str) -> str:
    """The text of a cell that is one code span."""
    m = re.fullmatch(r"`([^`]+)`", cell)
    assert m, f"reference.md: expected one `code` span, got {cell!r}"
    return m[1]


def spans(cell: str) -> list[str]:
    return re.findall(r"`([^`]+)`", cell)


# -- fleet.toml ---------------------------------------------------------------------------


def _unwrap(annotation: Any) -> tuple[Any, list[Any]]:
    """The annotation without Annotated and ``| None``, and the metadata met on the way."""
    meta: list[Any] = []
    while True:
        origin = typing.get_origin(annotation)
        if origin is Annotated:
            annotation, *more = typing.get_args(annotation)
            meta += more
        elif origin is types.UnionType or origin is typing.Union:
            args = [a for a in typing.get_args(annotation) if a is not type(None)]
            assert len(args) == 1, annotation
            annotation = args[0]
        else:
            return annotation, meta


def _model_of(annotation: Any) -> type[BaseModel] | None:
    inner, _ = _unwrap(annotation)
    if typing.get_origin(inner) is tuple:
        inner, _ = _unwrap(typing.get_args(inner)[0])
    return inner if isinstance(inner, type) and issubclass(inner, BaseModel) else None


def table_models() -> dict[str, tuple[type[BaseModel], bool]]:
    """Every table of a fleet.toml: dotted path -> (model, is an array of tables)."""
    out: dict[str, tuple[type[BaseModel], bool]] = {}

    def walk(model: type[BaseModel], path: str) -> None:
        for name, field in model.model_fields.items():
            sub = _model_of(field.annotation)
            if sub is not None:
                key = f"{path}.{field.alias or name}" if path else field.alias or name
                inner, _ = _unwrap(field.annotation)
                out[key] = (sub, typing.get_origin(inner) is tuple)
                walk(sub, key)

    walk(FleetConfig, "")
    return out


def config_sections() -> dict[str, tuple[bool, list[Row]]]:
    """The documented tables: dotted path -> (written [[path]], its rows)."""
    out: dict[str, tuple[bool, list[Row]]] = {}
    for s in under("fleet.toml"):
        m = re.fullmatch(r"`(\[\[?)([a-z_.]+)\]\]?`", s.title)
        if m:
            assert len(s.tables) == 1, f"reference.md: {s.title} needs one table of keys"
            out[m[2]] = (m[1] == "[[", s.tables[0])
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return _plain(value.model_dump(by_alias=True, exclude_none=True))
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _bounds(field: FieldInfo) -> set[tuple[str, float]]:
    _, meta = _unwrap(field.annotation)
    found: set[tuple[str, float]] = set()
    for m in [*field.metadata, *meta]:
        parts = m.metadata if isinstance(m, FieldInfo) else [m]
        for part in parts:
            for kind, op in ((annotated_types.Gt, ">"), (annotated_types.Ge, "≥"),
                             (annotated_types.Lt, "<"), (annotated_types.Le, "≤")):
                if isinstance(part, kind):
                    found.add((op, float(getattr(part, kind.__name__.lower()))))
    return found


def _doc_bounds(cell: str) -> set[tuple[str, float]]:
    return {(op, float(n)) for op, n in re.findall(r"(≥|≤|>|<)\s*(-?\d+(?:\.\d+)?)", cell)}


def _doc_type(annotation: Any) -> Callable[[str], bool]:
    """A test of the type cell for a field of this annotation."""
    inner, _ = _unwrap(annotation)
    scalar = {bool: "boolean", int: "integer", float: "float", str: "string"}
    if inner in scalar:
        return lambda cell: cell == scalar[inner]
    if typing.get_origin(inner) is Literal:
        return lambda cell: cell == "string"
    if isinstance(inner, type) and issubclass(inner, BaseModel):
        return lambda cell: cell == "table"
    if typing.get_origin(inner) is tuple:
        args = typing.get_args(inner)
        if len(args) == 2 and args[1] is Ellipsis:
            item, _ = _unwrap(args[0])
            if item is str:
                return lambda cell: cell == "array of strings"
            return lambda cell: cell.startswith("array of") and cell.endswith("tables")
        item, _ = _unwrap(args[0])
        if typing.get_origin(item) is tuple:  # an array of points
            points = r"\[(\[[a-z_, ]+\](, )?){" + str(len(args)) + r"}\]"
            return lambda cell: re.fullmatch(points, cell) is not None
        return lambda cell: len(cell.strip("[]").split(",")) == len(args)
    raise AssertionError(f"no type rule for {annotation}")


def test_every_table_of_fleet_toml_is_documented_as_written() -> None:
    documented = config_sections()
    models = table_models()
    assert sorted(documented) == sorted(models)
    for path, (model, is_array) in models.items():
        assert documented[path][0] == is_array, f"[{path}] of {model.__name__}: [[ ]] or [ ]"


@pytest.mark.parametrize("path", sorted(table_models()))
def test_config_keys_defaults_types_and_ranges(path: str) -> None:
    model, _ = table_models()[path]
    _, table = config_sections()[path]
    fields = {field.alias or name: field for name, field in model.model_fields.items()}
    listed = [code(row["key"]) for row in table]
    assert len(listed) == len(set(listed)), f"[{path}]: a key listed twice"
    assert set(listed) == set(fields), f"[{path}]: listed {sorted(listed)}, not {sorted(fields)}"
    for row in table:
        key = code(row["key"])
        field = fields[key]
        where = f"[{path}] {key}"
        default = row["default"]
        if default == "required":
            assert field.is_required(), f"{where}: has a default"
        elif default == "(absent)":
            assert not field.is_required() and field.default is None, f"{where}: not absent"
        else:
            value = tomllib.loads("value = " + code(default))["value"]
            assert value == _plain(field.get_default(call_default_factory=True)), where
        assert _doc_type(field.annotation)(row["type"]), f"{where}: type {row['type']!r}"
        assert _doc_bounds(row["range"]) == _bounds(field), f"{where}: range {row['range']!r}"
        inner, _ = _unwrap(field.annotation)
        if typing.get_origin(inner) is Literal:
            allowed = {tomllib.loads(f"v = {s}")["v"] for s in spans(row["range"])}
            assert allowed == set(typing.get_args(inner)), f"{where}: allowed values"


# -- key expressions, wire messages, MCAP topics ------------------------------------------

PREFIX, RID, OTHER = "zz/prefix", "zz-robot", "zz-other"


def _generic(key: str) -> str:
    return key.replace(PREFIX, "<prefix>").replace(RID, "<id>")


def _builders() -> dict[str, str]:
    """messages.py's key builders, each with the expression it builds."""
    per_robot = (messages.state_key, messages.pose_key, messages.ping_key,
                 messages.survey_key, messages.diag_key, messages.alive_key,
                 messages.verdict_key)
    out = {f.__name__: _generic(f(PREFIX, RID)) for f in per_robot}
    out["all_states_key"] = _generic(messages.all_states_key(PREFIX))
    out["all_verdicts_key"] = _generic(messages.all_verdicts_key(PREFIX))
    return out


def built_keys(tmp_path: Path) -> set[str]:
    robots = (Robot(id=RID), Robot(id=OTHER))
    cfg = FleetConfig(
        fleet=FleetSection(prefix=PREFIX),
        robots=robots,
        links=(Link(from_=OTHER, to=RID, both_ways=True),),
        zenoh=ZenohSection(operators=("op",), routers=("rt",)),
    )
    found = set(_builders().values())
    bus = Bus(PREFIX, None, zenoh.Config())  # not opened
    found |= {_generic(k) for kind in ("state", "pose") for k in bus._state_keys(None, kind)}
    found.add(_generic(bus._alive_pattern()))
    found |= {_generic(k) for k in Recorder(cfg, zenoh.Config(), tmp_path / "r.mcap").keys}
    acl = fleet_acl(cfg, security="tls")
    found |= {_generic(k) for rule in acl["rules"] for k in rule["key_exprs"]}
    return found


def test_every_key_expression_listed_is_built_by_the_code(tmp_path: Path) -> None:
    listed = {code(row["key expression"]) for row in rows("Key expressions")}
    built = built_keys(tmp_path)
    assert listed <= built, f"listed but not built: {sorted(listed - built)}"
    missing = set(_builders().values()) - listed
    assert not missing, f"built by fleet.net.messages but not listed: {sorted(missing)}"
    for key in listed:
        if key.startswith("<prefix>/<id>/") and not key.endswith("**"):
            concrete = key.replace("<prefix>", PREFIX).replace("<id>", RID)
            assert messages.robot_of_key(PREFIX, concrete) == (RID, key.rsplit("/", 1)[1])


def test_wire_message_fields() -> None:
    state = {code(r["key"]) for r in rows("State (`/state`, `/pose`)")}
    assert state == {f.name for f in dataclasses.fields(messages.State)}
    ping = rows("Ping query and reply (`/ping`)")
    for kind, cls in (("query", messages.PingQuery), ("reply", messages.PingReply)):
        listed = {code(r["key"]) for r in ping if r["message"] == kind}
        assert listed == {f.name for f in dataclasses.fields(cls)}, kind
    survey = rows("Survey request and reply (`/survey`)")
    listed = {code(r["key"]) for r in survey if r["message"] == "request"}
    assert listed == set(SurveyRequest.model_fields)


def test_mcap_topics_and_schemas() -> None:
    table = rows("MCAP files")
    topics = {spans(r["topic"])[0] for r in table}
    built = {
        "<key>",
        mcap_layout.RAW_PREFIX + "<key>",
        mcap_layout.POSES_TOPIC,
        mcap_layout.TF_TOPIC,
        mcap_layout.ALIVE_TOPIC,
        *mcap_layout.agent_topics("<id>"),
    }
    assert topics == built
    schemas = {s for r in table for s in spans(r["encoding, schema"]) if "." in s}
    assert schemas <= set(mcap_layout.SCHEMAS), sorted(schemas - set(mcap_layout.SCHEMAS))


# -- --json keys ---------------------------------------------------------------------------


def run(*argv: str) -> tuple[int, dict[str, Any]]:
    """``fleet ARGV`` in this process: its exit status and the JSON it printed."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = main(list(argv))
    return status, json.loads(out.getvalue())


@pytest.fixture(scope="module")
def analyze_outputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[dict[str, Any]]]:
    split = tmp_path_factory.mktemp("analyze") / "no_links.toml"
    split.write_text(to_toml(load_config(PAPER).model_copy(update={"links": ()})))
    status, plain = run("analyze", "-C", str(PAPER), "--json")
    assert status == 0  # the paper's delays are stable
    _, suggested = run("analyze", "-C", str(PAPER), "--json", "--suggest")
    status, no_tree = run("analyze", "-C", str(split), "--json")
    assert status == 3 and no_tree["spanning_tree"] is False
    _, ideal = run("analyze", "-C", str(PAPER), "--json", "--plant", "ideal")
    return {
        "always": [plain, suggested, no_tree, ideal],
        "with a spanning tree and ≥ 2 robots": [plain, suggested, ideal],
        "as built": [plain, suggested],
        "without a spanning tree": [no_tree],
        "with --suggest": [suggested],
    }


@pytest.fixture(scope="module")
def sim_outputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[dict[str, Any]]]:
    plot = tmp_path_factory.mktemp("sim") / "sim.png"
    status, short = run("sim", "-C", str(PAPER), "--json", "--duration", "2")
    assert status == 3 and short["converged"] is False  # 2 s is too short to converge
    _, more = run("sim", "-C", str(PAPER), "--json", "--duration", "1", "--runs", "2",
                  "--plot", str(plot))
    return {"always": [short, more], "with --runs > 1": [more], "with --plot": [more]}


def has_path(obj: Any, parts: list[str]) -> bool:
    if not parts:
        return True
    if not isinstance(obj, dict):
        return False
    head, rest = parts[0], parts[1:]
    if head == "<id>":
        return bool(obj) and all(has_path(v, rest) for v in obj.values())
    return head in obj and has_path(obj[head], rest)


def check_json_keys(title: str, outputs: dict[str, list[dict[str, Any]]]) -> None:
    table = rows(title)
    for row in table:
        key, present = code(row["key"]), row["present"]
        assert present in outputs, f"{title}: {key}: unknown condition {present!r}"
        for out in outputs[present]:
            assert has_path(out, key.split(".")), f"{title}: {key} ({present}) not in the output"


def test_analyze_json_keys(analyze_outputs: dict[str, list[dict[str, Any]]]) -> None:
    check_json_keys("fleet analyze --json", analyze_outputs)


def test_sim_json_keys(sim_outputs: dict[str, list[dict[str, Any]]]) -> None:
    check_json_keys("fleet sim --json", sim_outputs)
