"""The knowledge-base document: the JSON a person edits, the CLI's --kb file, the REST body.

Validated once, here, with messages that name the field and the reason; validation includes
compiling it to the immutable `RuleTable` that the simulation reads (what is accepted
compiles: 5e-324 deg is a number in (0, 180) but 0 rad once converted, and is refused naming
the threshold). Rows run over ascending distance e_l and columns over ascending heading error
|e_a|: ``rules[row][col]``.
"""

from __future__ import annotations

import json
import os
import stat
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from kb.problems import MAX_PROBLEMS, problems
from sim import params as P
from sim.expert import GAIN_PATHS, MAX_GAIN, MAX_THRESHOLDS, RuleTable

MAX_DISTANCE_M = P.MAX_DISTANCE_THRESHOLD_M
MAX_NAME = 100
MAX_CELLS_PER_AXIS = MAX_THRESHOLDS + 1
"""A table has at most 17 rows of 17 rules: its shape is checked before any cell is."""
MAX_RULE_NAME = 64
MAX_DESCRIPTION = 4000
MAX_NOTES = 8000
_MAX_TEXT = MAX_NAME + MAX_DESCRIPTION + MAX_NOTES + MAX_CELLS_PER_AXIS**2 * MAX_RULE_NAME
MAX_OBJECTS_IN_TEXT = 3 * MAX_CELLS_PER_AXIS**2 + 1 + _MAX_TEXT
"""Upper bound of the `{` in the text of any valid document (its objects, and braces
inside its strings): a text with more is refused before it is parsed into objects."""
MAX_ARRAYS_IN_TEXT = 5 + MAX_CELLS_PER_AXIS + MAX_CELLS_PER_AXIS**2 + _MAX_TEXT
"""A rejection lists at most this many problems, then says how many more there were."""

GainValue = Annotated[float, Field(ge=P.GAIN.low, le=MAX_GAIN, allow_inf_nan=False)]
Boundary = Literal["below", "above"]
GAIN_PATH_NAMES = tuple(f"{channel}.{term}" for channel, term in GAIN_PATHS)
GainPath = Literal[GAIN_PATH_NAMES]  # type: ignore[valid-type]


class Gains(BaseModel):
    """One PID channel's gains. Angular: rad/s per rad of e_a; linear: m/s per m of e_l
    (both in command units, scaled by the driver's command scale)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)
    kp: GainValue
    ki: GainValue
    kd: GainValue


class Rule(BaseModel):
    """One cell of the table: the gains of both channels while the errors lie in the cell."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)
    name: Annotated[str, Field(min_length=1, max_length=MAX_RULE_NAME)] | None = None
    angular: Gains
    linear: Gains
    inferred: list[GainPath] = Field(
        default_factory=list,
        max_length=6,
        description="Gains of this cell that are reconstructed rather than read in the source.",
    )


def _check_thresholds(values: list[float], param: P.Param) -> list[float]:
    if len(values) > MAX_THRESHOLDS:
        raise ValueError(f"at most {MAX_THRESHOLDS} thresholds (got {len(values)})")
    unit = param.unit
    for i, v in enumerate(values):
        if not param.contains(v):
            raise ValueError(f"threshold {i} is {v:g} {unit}, outside {param.bounds_text()}")
        if i and v <= values[i - 1]:
            raise ValueError(
                f"thresholds must be strictly increasing: threshold {i} ({v:g} {unit}) "
                f"is not above threshold {i - 1} ({values[i - 1]:g} {unit})"
            )
    return values


class KnowledgeBaseDocument(BaseModel):
    """A knowledge base: thresholds on e_l and |e_a|, which side each boundary belongs to,
    and the rule table ``rules[row][col]`` (rows: ascending e_l; columns: ascending |e_a|)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)

    schema_version: Literal[1] = 1
    name: Annotated[str, Field(min_length=1, max_length=MAX_NAME)]
    description: Annotated[str, Field(max_length=MAX_DESCRIPTION)] = ""
    distance_thresholds_m: list[float] = Field(
        max_length=MAX_THRESHOLDS,
        description="Ascending thresholds on e_l in metres; n thresholds make n + 1 rows.",
    )
    distance_boundaries: list[Boundary] = Field(
        max_length=MAX_THRESHOLDS,
        description="For each distance threshold, whether e_l equal to it belongs to the row "
        "'below' or 'above' it.",
    )
    angle_thresholds_deg: list[float] = Field(
        max_length=MAX_THRESHOLDS,
        description="Ascending thresholds on |e_a| in degrees, in (0, 180); n make n + 1 columns.",
    )
    angle_boundaries: list[Boundary] = Field(
        max_length=MAX_THRESHOLDS,
        description="For each angle threshold, whether |e_a| equal to it belongs to the column "
        "'below' or 'above' it.",
    )
    # Lengths are checked before the items: an impossible shape is refused at once.
    rules: list[Annotated[list[Rule], Field(max_length=MAX_CELLS_PER_AXIS)]] = Field(
        max_length=MAX_CELLS_PER_AXIS,
        description="rules[row][col]; rows by e_l, columns by |e_a|; at most 17 x 17.",
    )
    notes: Annotated[str, Field(max_length=MAX_NOTES)] = ""

    @model_validator(mode="before")
    @classmethod
    def _few_unknown_fields(cls, data: Any) -> Any:
        # Each unknown field is one problem; a body of thousands is refused as one.
        if isinstance(data, dict) and len(data) > MAX_PROBLEMS:
            unknown = [k for k in data if k not in cls.model_fields]
            if len(unknown) > MAX_PROBLEMS:
                names = ", ".join(repr(str(k)[:20]) for k in unknown[:5])
                raise ValueError(f"{len(unknown)} unknown fields ({names}, ...)")
        return data

    @field_validator("schema_version", mode="before")
    @classmethod
    def _schema_version_is_a_number(cls, v: Any) -> Any:
        if isinstance(v, bool):  # True == 1 in Python, but not in JSON
            raise ValueError("must be the number 1, not a boolean")
        return v

    @field_validator("name")
    @classmethod
    def _name_not_blank(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("must not be blank")
        return v

    @field_validator("distance_thresholds_m")
    @classmethod
    def _distance_thresholds(cls, v: list[float]) -> list[float]:
        return _check_thresholds(v, P.DISTANCE_THRESHOLD)

    @field_validator("angle_thresholds_deg")
    @classmethod
    def _angle_thresholds(cls, v: list[float]) -> list[float]:
        return _check_thresholds(v, P.ANGLE_THRESHOLD)

    @field_validator("distance_boundaries", "angle_boundaries")
    @classmethod
    def _one_side_per_threshold(cls, v: list[str], info: ValidationInfo) -> list[str]:
        key = (
            "distance_thresholds_m"
            if info.field_name == "distance_boundaries"
            else ("angle_thresholds_deg")
        )
        thresholds = info.data.get(key)
        if thresholds is not None and len(v) != len(thresholds):
            raise ValueError(
                f"needs one entry per threshold of {key}: {len(thresholds)} expected, got {len(v)}"
            )
        return v

    @field_validator("rules")
    @classmethod
    def _shape_matches_thresholds(
        cls, v: list[list[Rule]], info: ValidationInfo
    ) -> list[list[Rule]]:
        d = info.data.get("distance_thresholds_m")
        a = info.data.get("angle_thresholds_deg")
        if d is None or a is None:
            return v  # the thresholds' own error is reported
        rows, cols = len(d) + 1, len(a) + 1
        if len(v) != rows:
            raise ValueError(
                f"has {len(v)} rows, but {len(d)} distance thresholds make {rows} rows"
            )
        for i, row in enumerate(v):
            if len(row) != cols:
                raise ValueError(
                    f"row {i} has {len(row)} rules, but {len(a)} angle thresholds make "
                    f"{cols} columns"
                )
        return v

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.rules), len(self.rules[0])

    def rule_name(self, row: int, col: int) -> str:
        return self.rules[row][col].name or f"d{row}a{col}"

    @model_validator(mode="after")
    def _compiles(self) -> KnowledgeBaseDocument:
        # What is accepted compiles: the table is built here, once, and kept (a document
        # is immutable). sim's ParameterError names the field: "angle_thresholds_deg[0]: ...".
        _ = self.table
        return self

    @cached_property
    def table(self) -> RuleTable:
        """The immutable arrays the simulation and the inference engine read, compiled when
        the document was validated (a document built with model_copy(update=...) or
        model_construct is not validated: validate it to have its table)."""
        gains = np.array(
            [[[getattr(getattr(r, channel), term) for channel, term in GAIN_PATHS] for r in row]
             for row in self.rules],
            dtype=np.float64,
        )  # fmt: skip
        rows, cols = self.shape
        return RuleTable(
            distance_thresholds_m=np.array(self.distance_thresholds_m, dtype=np.float64),
            distance_above=np.array(
                [b == "above" for b in self.distance_boundaries], dtype=np.bool_
            ),
            angle_thresholds_rad=np.radians(np.array(self.angle_thresholds_deg, dtype=np.float64)),
            angle_above=np.array([b == "above" for b in self.angle_boundaries], dtype=np.bool_),
            gains=gains,
            rule_names=tuple(self.rule_name(i, j) for i in range(rows) for j in range(cols)),
        )

    def to_table(self) -> RuleTable:
        """The compiled rule table (`table`)."""
        return self.table


class KnowledgeBaseError(ValueError):
    """A knowledge-base file or body that cannot be used; `problems` are 'where: why' lines."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = problems
        super().__init__(f"{source}: " + "; ".join(problems))


def impossible_shape(text: str | bytes) -> str | None:
    """Why a JSON text cannot be a knowledge base by its size alone, or None: more objects
    or arrays than 17 x 17 rules can hold. Counted on the text (fast, in C), so that a body
    of a million cells is refused before it is parsed into a million objects."""
    opening = (b"{", b"[") if isinstance(text, bytes) else ("{", "[")
    objects, arrays = text.count(opening[0]), text.count(opening[1])  # type: ignore[arg-type]
    if objects > MAX_OBJECTS_IN_TEXT or arrays > MAX_ARRAYS_IN_TEXT:
        return (
            f"(document): {objects} objects and {arrays} arrays: more than any knowledge "
            f"base holds (at most {MAX_CELLS_PER_AXIS} x {MAX_CELLS_PER_AXIS} rules; "
            f"{MAX_THRESHOLDS} thresholds per axis)"
        )
    return None


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number a knowledge base accepts")


def parse_document(text: str, source: str = "knowledge base") -> KnowledgeBaseDocument:
    """Parse and validate a JSON document; raise KnowledgeBaseError naming what is wrong."""
    too_big = impossible_shape(text)
    if too_big:
        raise KnowledgeBaseError(source, [too_big])
    try:
        data: Any = json.loads(text, parse_constant=_reject_constant)
    except RecursionError:
        raise KnowledgeBaseError(source, ["(document): nested too deeply"]) from None
    except json.JSONDecodeError as exc:
        raise KnowledgeBaseError(
            source, [f"line {exc.lineno}, column {exc.colno}: not valid JSON ({exc.msg})"]
        ) from None
    except ValueError as exc:
        raise KnowledgeBaseError(source, [str(exc)]) from None
    return validate_document(data, source)


def validate_document(data: Any, source: str = "knowledge base") -> KnowledgeBaseDocument:
    if not isinstance(data, dict):
        raise KnowledgeBaseError(source, ["(document): must be a JSON object"])
    try:
        return KnowledgeBaseDocument.model_validate(data)
    except ValidationError as exc:
        raise KnowledgeBaseError(source, problems(exc)) from None


class FileRefused(ValueError):
    """A path that is not read: not a regular file, too large, or unreadable."""


_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def read_regular_file(path: str | Path, max_bytes: int) -> bytes:
    """The bytes of a regular file of at most max_bytes. Anything else is refused by its
    kind (a FIFO, /dev/zero, a directory) or its size, before a byte is read: opened without
    blocking (a FIFO with no writer does not hang), checked with fstat, then read up to the
    limit (a file that grows meanwhile is refused too)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise FileRefused(f"cannot read: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = next((name for test, name in _KINDS if test(st.st_mode)), "not a file")
            raise FileRefused(f"not a regular file ({kind}); give the path of a file")
        if st.st_size > max_bytes:
            raise FileRefused(f"{st.st_size} bytes, more than the limit of {max_bytes} bytes")
        chunks, size = [], 0
        while size <= max_bytes:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        data = b"".join(chunks)
    except OSError as exc:
        raise FileRefused(f"cannot read: {exc.strerror}") from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise FileRefused(f"more than the limit of {max_bytes} bytes")
    return data


MAX_FILE_BYTES = 4 << 20
"""A knowledge-base file larger than this is refused unread (a full 17 x 17 table is ~100 KB)."""


def load_document(path: str | Path) -> KnowledgeBaseDocument:
    """Read a knowledge-base JSON file (as the CLI's --kb and the export write it)."""
    p = Path(path)
    try:
        raw = read_regular_file(p, MAX_FILE_BYTES)
    except FileRefused as exc:
        raise KnowledgeBaseError(str(p), [str(exc)]) from None
    raw = raw.removeprefix(b"\xef\xbb\xbf")  # a byte order mark is ignored (RFC 8259)
    if not raw.strip():
        raise KnowledgeBaseError(str(p), ["the file is empty"])
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")) or b"\x00" in raw[:4]:
        raise KnowledgeBaseError(str(p), ["UTF-16 or UTF-32 text; JSON is UTF-8"])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise KnowledgeBaseError(str(p), ["not UTF-8 text (is it a JSON file?)"]) from None
    return parse_document(text, str(p))


DEFAULT_PATH = Path(__file__).with_name("data") / "table1.json"


def default_document() -> KnowledgeBaseDocument:
    """Table 1 of the paper as reconstructed in SPEC §4 (inferred cells are marked)."""
    return load_document(DEFAULT_PATH)


def dump_document(doc: KnowledgeBaseDocument) -> str:
    return json.dumps(doc.model_dump(mode="json"), indent=2) + "\n"
