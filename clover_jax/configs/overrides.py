"""Command-line overrides for ConfigDicts: `--config.a.b=value` (or `a.b=value`).

The value is parsed as a Python literal (ints, floats, bools, tuples, strings; `inf` is a float)
and must be compatible with the key's existing type; unknown keys are an error naming the key.
"""
from __future__ import annotations

import ast
import re
from typing import Iterable

import ml_collections

PREFIX = "--config."


def _parse_value(text: str, current):
    if isinstance(current, str):
        return text
    try:
        # "inf" / "-inf" as a float (D_R = inf turns replanning off); 1e999 parses to inf
        value = ast.literal_eval(re.sub(r"\binf\b", "1e999", text))
    except (ValueError, SyntaxError):
        value = text
    if isinstance(current, bool):
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        if not isinstance(value, bool):
            raise ValueError(f"expected a bool, got {text!r}")
        return value
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(current, (tuple, list)) and isinstance(value, (int, float)):
        return (value,)
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    if current is not None and not isinstance(value, type(current)):
        raise ValueError(f"expected {type(current).__name__}, got {text!r}")
    return value


def apply_overrides(config: ml_collections.ConfigDict, overrides: Iterable[str]) -> ml_collections.ConfigDict:
    """Apply `key.path=value` strings (an optional leading `--config.` is stripped) in place; returns config."""
    for item in overrides:
        text = item[len(PREFIX):] if item.startswith(PREFIX) else item
        if "=" not in text:
            raise ValueError(f"override {item!r} is not of the form --config.key=value")
        key, raw = text.split("=", 1)
        parts = key.split(".")
        node = config
        for p in parts[:-1]:
            if p not in node or not isinstance(node[p], ml_collections.ConfigDict):
                raise KeyError(f"unknown config section {key!r}")
            node = node[p]
        if parts[-1] not in node:
            raise KeyError(f"unknown config key {key!r}")
        try:
            value = _parse_value(raw, node[parts[-1]])
        except ValueError as err:
            raise ValueError(f"bad value for {key}: {err}") from None
        node[parts[-1]] = value
    return config
