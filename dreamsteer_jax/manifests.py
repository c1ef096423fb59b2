"""Versioned JSON manifests (datasets, checkpoint bundles): atomic writes, loud reads."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def read_json(path: str | os.PathLike, filename: str, what: str, hint: str = "") -> Any:
    """``path/filename`` parsed; a missing file raises FileNotFoundError and bad JSON ValueError,
    both naming ``what`` (the folder's kind, e.g. "dataset"), the folder and the file."""
    p = Path(path) / filename
    if not p.exists():
        raise FileNotFoundError(f"{what} '{path}': no {filename}{hint}")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} '{path}': {filename} is not valid JSON ({e})") from e


def read_versioned_json(path: str | os.PathLike, filename: str, version: int, what: str, hint: str = "") -> dict:
    """``path/filename`` as a dict; clear errors for a missing file, bad JSON or a wrong
    ``format_version``. ``what`` names the folder's kind in messages (e.g. "dataset")."""
    manifest = read_json(path, filename, what, hint)
    if not isinstance(manifest, dict) or manifest.get("format_version") != version:
        got = manifest.get("format_version") if isinstance(manifest, dict) else type(manifest).__name__
        raise ValueError(f"{what} '{path}': format_version expected {version}, got {got}")
    return manifest


def write_json_atomic(path: str | os.PathLike, payload: Any) -> Path:
    """Writes JSON through a temporary file and a rename, so readers never see half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    os.replace(tmp, path)
    return path
