"""The knowledge base: its document model and validation, its storage; documents compile to
the simulation's `sim.expert.RuleTable`, and inference is `sim.expert`'s (re-exported here)."""

from kb.document import (
    KnowledgeBaseDocument,
    KnowledgeBaseError,
    default_document,
    dump_document,
    load_document,
    parse_document,
    validate_document,
)
from sim.expert import GAIN_NAMES, Inference, RuleTable, check_band_widths, infer, wrap_angle

__all__ = [
    "GAIN_NAMES",
    "Inference",
    "KnowledgeBaseDocument",
    "KnowledgeBaseError",
    "RuleTable",
    "check_band_widths",
    "default_document",
    "dump_document",
    "infer",
    "load_document",
    "parse_document",
    "validate_document",
    "wrap_angle",
]
