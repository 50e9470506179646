"""JSON written atomically, for everything a run writes beside its results."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON via a temporary file and rename, so a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)
