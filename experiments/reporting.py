"""Shared output of the experiment scripts."""
from __future__ import annotations

import json
import os


def emit_report(report: dict, out: str = "") -> None:
    """Print `report` as indented JSON and, when `out` is set, also write it there (folders made)."""
    text = json.dumps(report, indent=1)
    if out:
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with open(out, "w") as f:
            f.write(text + "\n")
    print(text)
