"""The knowledge base: its document model and validation, its compiled table, inference."""

from kb.document import (
    KnowledgeBaseDocument,
    KnowledgeBaseError,
    default_document,
    dump_document,
    load_document,
    parse_document,
    validate_document,
)
from kb.inference import Inference, check_band_widths, infer, wrap_angle
from kb.table import GAIN_NAMES, RuleTable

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
