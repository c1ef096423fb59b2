"""A small numpy reader/writer for the ``.safetensors`` format (no dependency on the
``safetensors`` package).

The format: an 8-byte little-endian unsigned header length ``N``; ``N`` bytes of UTF-8 JSON
mapping each tensor name to ``{"dtype": "F32", "shape": [...], "data_offsets": [begin, end]}``
(offsets relative to the start of the data buffer, which follows the header), plus an optional
``"__metadata__"`` dict of strings; then the raw little-endian, C-ordered tensor bytes.

``load_safetensors(path)`` returns ``{name: np.ndarray}`` (memory-mapped, read-only, unless
``mmap=False``); ``save_safetensors(path, tensors, metadata)`` writes one. ``BF16`` and the
``F8_*`` types map to the ``ml_dtypes`` numpy types that ship with JAX.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Mapping
from pathlib import Path

import ml_dtypes
import numpy as np

_DTYPES: dict[str, np.dtype] = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "BF16": np.dtype(ml_dtypes.bfloat16),
    "F8_E4M3": np.dtype(ml_dtypes.float8_e4m3fn),
    "F8_E5M2": np.dtype(ml_dtypes.float8_e5m2),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U64": np.dtype("<u8"),
    "U32": np.dtype("<u4"),
    "U16": np.dtype("<u2"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("?"),
}
_NAMES: dict[np.dtype, str] = {v: k for k, v in _DTYPES.items()}
_MAX_HEADER = 100 * 1024 * 1024  # the reference implementation's limit


class SafetensorsError(ValueError):
    """A malformed ``.safetensors`` file (the message names the file and the problem)."""


def read_header(path: str | os.PathLike) -> tuple[dict, int]:
    """(the JSON header, the byte offset where the data buffer starts)."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise SafetensorsError(f"{path}: file too short for a safetensors header ({size} bytes)")
        (n,) = struct.unpack("<Q", head)
        if n > min(_MAX_HEADER, size - 8):
            raise SafetensorsError(f"{path}: header length {n} exceeds the file ({size} bytes) or the 100 MiB limit")
        raw = f.read(n)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SafetensorsError(f"{path}: header is not valid UTF-8 JSON ({err})") from err
    if not isinstance(header, dict):
        raise SafetensorsError(f"{path}: header must be a JSON object, got {type(header).__name__}")
    return header, 8 + n


def load_safetensors(
    path: str | os.PathLike, mmap: bool = True, with_metadata: bool = False
) -> dict[str, np.ndarray] | tuple[dict[str, np.ndarray], dict[str, str]]:
    """Reads every tensor of a ``.safetensors`` file into numpy arrays.

    Raises ``SafetensorsError`` naming the tensor for an unknown dtype, offsets outside the data
    buffer, or a byte count that does not match ``prod(shape) * itemsize``.
    """
    path = Path(path)
    header, start = read_header(path)
    metadata = header.pop("__metadata__", None) or {}
    data_len = path.stat().st_size - start
    if mmap:
        buf = np.memmap(path, dtype=np.uint8, mode="r", offset=start, shape=(data_len,)) if data_len else np.zeros(0, np.uint8)
    else:
        with open(path, "rb") as f:
            f.seek(start)
            buf = np.frombuffer(f.read(), dtype=np.uint8)
    out: dict[str, np.ndarray] = {}
    for name, info in header.items():
        if not isinstance(info, dict) or not {"dtype", "shape", "data_offsets"} <= set(info):
            raise SafetensorsError(f"{path}: tensor {name!r}: expected dtype/shape/data_offsets, got {info!r}")
        code = info["dtype"]
        if code not in _DTYPES:
            raise SafetensorsError(f"{path}: tensor {name!r}: unsupported dtype {code!r}; known: {sorted(_DTYPES)}")
        dtype = _DTYPES[code]
        shape = tuple(int(s) for s in info["shape"])
        begin, end = (int(o) for o in info["data_offsets"])
        if not 0 <= begin <= end <= data_len:
            raise SafetensorsError(
                f"{path}: tensor {name!r}: data_offsets [{begin}, {end}] outside the data buffer of {data_len} bytes"
            )
        want = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if end - begin != want:
            raise SafetensorsError(
                f"{path}: tensor {name!r}: expected {want} bytes for {code}{list(shape)}, got {end - begin}"
            )
        out[name] = buf[begin:end].view(dtype).reshape(shape)
    return (out, metadata) if with_metadata else out


def save_safetensors(
    path: str | os.PathLike, tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str] | None = None
) -> None:
    """Writes ``tensors`` (name -> array) as a ``.safetensors`` file (tensors in sorted name order,
    header padded with spaces to a multiple of 8 bytes, as the reference writer does)."""
    header: dict = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    arrays = {}
    offset = 0
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
        a = a.astype(dt, copy=False)
        if np.dtype(dt) not in _NAMES:
            raise TypeError(f"save_safetensors: tensor {name!r}: unsupported dtype {a.dtype}")
        arrays[name] = a
        header[name] = {"dtype": _NAMES[np.dtype(dt)], "shape": list(a.shape), "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
    raw = json.dumps(header, separators=(",", ":")).encode("utf-8")
    raw += b" " * (-len(raw) % 8)
    tmp = Path(f"{path}.tmp")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(raw)))
        f.write(raw)
        for a in arrays.values():
            f.write(a.tobytes())
    os.replace(tmp, path)
