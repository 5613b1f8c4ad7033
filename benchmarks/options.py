"""Command-line pieces the benchmark scripts share."""

from __future__ import annotations

import argparse
import json
from typing import Any


def parse_assignments(items: list[str], parser: argparse.ArgumentParser) -> dict[str, Any]:
    """``--set`` items, ``["a=1", "b=[64, 64]"]`` -> ``{"a": 1, "b": [64, 64]}``: TrainConfig
    fields (dashes or underscores), values as JSON, else as plain text."""
    out = {}
    for item in items:
        field, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set takes FIELD=VALUE, got {item!r}")
        try:
            out[field.replace("-", "_")] = json.loads(value)
        except json.JSONDecodeError:
            out[field.replace("-", "_")] = value  # a plain string
    return out
