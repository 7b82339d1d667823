"""Every run option has one bound (sim.params), and every layer shows and enforces that same
bound: the CLI's help and its flag, the REST schema (the OpenAPI of POST /api/sessions and
POST /api/compare) and RunOptions, and the engine's own check (sim's validation, which names
the option in a ParameterError). At each edge, a value just outside (the next float beyond
an inclusive bound, or the bound itself when it is exclusive) is refused by each layer, and a
value just inside is accepted by each.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from app.cli import build_parser
from app.flags import CliError, flag_of, join_negative_lists, run_options
from app.main import create_app
from app.options import OPTION_PARAMS, RunOptions
from app.settings import Settings
from sim.controllers import TRADITIONAL_GAINS
from sim.expert import RuleTable
from sim.params import PARAMS, Param, ParameterError
from sim.scenarios import build_case

NUMERIC = [n for n, p in OPTION_PARAMS.items() if p.kind in ("number", "integer")]
CHOICES = [n for n, p in OPTION_PARAMS.items() if p.kind == "choice"]

CONTEXT: dict[str, dict[str, Any]] = {
    # 32 control periods of latency, and 1e5 s of simulation, fit only a period of 1 s
    "latency_s": {"dt_s": 1.0},
    "duration_s": {"dt_s": 1.0},
    # the engine checks the traditional PID's gains when the PID runs
    "pid_gains": {"controller": "pid"},
}
"""Other options an edge needs to be reachable at all (the cross-field rules are checked by
their own tests)."""

ONE_RULE = RuleTable.single_rule(TRADITIONAL_GAINS)
"""The engine's checks run with a table without thresholds, so that a smoothing band's own
bound is what is checked (with thresholds, a band must also fit between them)."""

Bounds = tuple[float | None, bool, float | None, bool]  # low, low_open, high, high_open


def _param_bounds(p: Param) -> Bounds:
    return p.low, p.low_open, p.high, p.high_open


# --- the value at an edge ------------------------------------------------------------------


def _edges(p: Param) -> Iterator[tuple[str, Any, Any]]:
    """(edge, just inside, just outside) at each bound of p."""
    for side, bound, is_open, inward in (("low", p.low, p.low_open, 1),
                                         ("high", p.high, p.high_open, -1)):  # fmt: skip
        if bound is None:
            continue
        if p.kind == "integer":
            b = int(bound)
            yield side, (b + inward if is_open else b), (b if is_open else b - inward)
        else:
            b = float(bound)
            toward, away = b + inward, b - inward
            inside = math.nextafter(b, toward) if is_open else b
            outside = b if is_open else math.nextafter(b, away)
            yield side, inside, outside


def _with(name: str, value: Any, component: int = 0) -> dict[str, Any]:
    """The options of a run with `name` at value (for a vector, one component at it)."""
    p = OPTION_PARAMS[name]
    if p.size > 1:
        v = list(p.default)
        v[component] = value
        value = tuple(v)
    return {**CONTEXT.get(name, {}), name: value}


CASES = [
    pytest.param(name, component, side, inside, outside,
                 id=f"{name}{f'[{component}]' if OPTION_PARAMS[name].size > 1 else ''}-{side}")
    for name in NUMERIC
    for component in sorted({0, OPTION_PARAMS[name].size - 1})
    for side, inside, outside in _edges(OPTION_PARAMS[name])
]  # fmt: skip


def _yaw_margin(name: str, component: int, side: str, outside: float) -> float:
    # The engine holds the start's yaw in radians: one float beyond 1e4 degrees can be the
    # same float in radians. Its edge is tested one part in 1e12 outside instead.
    if name == "start" and component == 2:
        return outside * (1 + 1e-12)
    return outside


# --- each layer's verdict ------------------------------------------------------------------


def _rest_options(values: dict[str, Any]) -> ValidationError | None:
    try:
        RunOptions.model_validate(values)
    except ValidationError as exc:
        return exc
    return None


def _cli_text(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(repr(v) for v in value)
    return repr(value)


def _cli(values: dict[str, Any]) -> CliError | None:
    argv = ["run"]
    for name, value in values.items():
        if OPTION_PARAMS[name].kind == "choice":
            argv += [flag_of(name), value]
        else:
            argv.append(f"{flag_of(name)}={_cli_text(value)}")  # a negative value too
    args = build_parser().parse_args(join_negative_lists(argv))
    try:
        run_options(args)
    except CliError as exc:
        return exc
    return None


def _engine(values: dict[str, Any]) -> ParameterError | None:
    """The engine's own check, on options that did not pass through RunOptions' check."""
    options = RunOptions.model_construct(**values)
    try:
        build_case(options.to_run_spec(), ONE_RULE)
    except ParameterError as exc:
        return exc
    return None


@pytest.mark.parametrize(("name", "component", "side", "inside", "outside"), CASES)
def test_just_inside_is_accepted_and_just_outside_refused_by_every_layer(
    name: str, component: int, side: str, inside: Any, outside: Any
) -> None:
    outside = _yaw_margin(name, component, side, outside)
    good, bad = _with(name, inside, component), _with(name, outside, component)
    assert _rest_options(good) is None
    assert _cli(good) is None
    assert _engine(good) is None

    refused = _rest_options(bad)
    assert refused is not None and refused.errors()[0]["loc"][0] == name
    cli = _cli(bad)
    assert cli is not None and str(cli).startswith(flag_of(name)), cli
    engine = _engine(bad)
    assert engine is not None and engine.field == name, engine


@pytest.mark.parametrize("name", CHOICES)
def test_a_name_outside_the_choices_is_refused_by_every_layer(name: str) -> None:
    p = OPTION_PARAMS[name]
    for choice in p.choices:
        assert _rest_options({name: choice}) is None and _engine({name: choice}) is None
        assert _cli({name: choice}) is None
    assert _rest_options({name: "lqr"}) is not None
    engine = _engine({name: "lqr"})
    assert engine is not None and engine.field == name
    with pytest.raises(SystemExit) as exc:  # argparse's choices: its own message, exit 2
        build_parser().parse_args(["run", flag_of(name), "lqr"])
    assert exc.value.code == 2


# --- what each layer says the bound is ----------------------------------------------------

_INTERVAL = re.compile(r"in ([\[(])(\S+), (\S+?)([\])])")


def _help_segments() -> dict[str, str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    text = " ".join(sub.choices["run"].format_help().split())  # lines unwrapped
    out = {}
    flags = [flag_of(n) for n in OPTION_PARAMS]
    for name, flag in zip(OPTION_PARAMS, flags, strict=True):
        start = text.index(f" {flag} ")
        ends = [text.find(f" {f} ", start + 1) for f in flags if f != flag]
        end = min([e for e in ends if e > start] or [len(text)])
        out[name] = text[start:end]
    return out


def _help_bounds(segment: str) -> Bounds:
    m = _INTERVAL.search(segment)
    assert m, segment
    low, high = (float(v) for v in (m.group(2), m.group(3)))
    return low, m.group(1) == "(", high, m.group(4) == ")"


def _schema_bounds(prop: dict[str, Any]) -> Bounds:
    if "anyOf" in prop:  # a nullable number
        prop = next(p for p in prop["anyOf"] if p.get("type") != "null")
    if "prefixItems" in prop:  # a vector: each component's bound
        items = prop["prefixItems"]
        assert all(item == items[0] for item in items), prop
        prop = items[0]
    low = prop.get("exclusiveMinimum", prop.get("minimum"))
    high = prop.get("exclusiveMaximum", prop.get("maximum"))
    return low, "exclusiveMinimum" in prop, high, "exclusiveMaximum" in prop


@pytest.fixture(scope="module")
def openapi(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    db = tmp_path_factory.mktemp("bounds") / "kb.db"
    with TestClient(create_app(Settings(db_url=f"sqlite:///{db}", scene_view=False))) as c:
        spec: dict[str, Any] = c.get("/openapi.json").json()
    return spec


def _body_properties(spec: dict[str, Any], path: str) -> dict[str, Any]:
    body = spec["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]
    if "$ref" in body:
        body = spec["components"]["schemas"][body["$ref"].rsplit("/", 1)[1]]
    props: dict[str, Any] = body["properties"]
    return props


def test_the_cli_help_and_the_rest_schema_show_the_engines_bound_of_every_option(
    openapi: dict[str, Any],
) -> None:
    helps = _help_segments()
    sessions = _body_properties(openapi, "/api/sessions")
    compare = _body_properties(openapi, "/api/compare")
    for name in NUMERIC:
        want = _param_bounds(PARAMS[name])
        assert _help_bounds(helps[name]) == want, (name, helps[name])
        assert _schema_bounds(sessions[name]) == want, (name, sessions[name])
        assert _schema_bounds(compare[name]) == want, (name, compare[name])
    for name in CHOICES:
        assert sessions[name]["enum"] == compare[name]["enum"] == list(PARAMS[name].choices)
        assert "{" + ",".join(PARAMS[name].choices) + "}" in helps[name]


def test_rest_refuses_just_outside_naming_the_field(tmp_path: Any) -> None:
    db = tmp_path / "kb.db"
    with TestClient(create_app(Settings(db_url=f"sqlite:///{db}", scene_view=False))) as c:
        for name, component, _side, _inside, outside in (case.values for case in CASES):
            body = {k: list(v) if isinstance(v, tuple) else v
                    for k, v in _with(name, outside, component).items()}  # fmt: skip
            for path in ("/api/sessions", "/api/compare"):
                r = c.post(path, json=body)
                assert r.status_code == 422, (path, body, r.text)
                assert any(p.startswith(name) for p in r.json()["problems"]), (path, r.text)
