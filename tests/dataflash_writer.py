"""Minimal ArduPilot DataFlash ``.bin`` writer for tests (pymavlink only reads them).

Every message is ``0xA3 0x95 <type>`` followed by its fields packed little-endian with
:mod:`struct`.  Message type 128 (``FMT``, 89 bytes, format ``BBnNZ``) defines the others.
Format characters follow the DataFlash convention: ``c`` = int16 × 0.01, ``C`` = uint16 × 0.01,
``e`` = int32 × 0.01, ``E`` = uint32 × 0.01, ``L`` = int32 × 1e-7 (lat/lon), ``n`` = char[4],
``N`` = char[16], ``Z`` = char[64]; the other letters are the plain :mod:`struct` types.
Scaled and integer fields are rounded to the nearest step, as the firmware's casts would.
"""

from __future__ import annotations

import struct
from pathlib import Path

__all__ = ["DataFlashWriter", "STRUCT_CODES", "FIELD_SCALE"]

#: DataFlash format character → :mod:`struct` code.
STRUCT_CODES = {
    "B": "B",
    "b": "b",
    "h": "h",
    "H": "H",
    "i": "i",
    "I": "I",
    "f": "f",
    "d": "d",
    "Q": "Q",
    "q": "q",
    "c": "h",
    "C": "H",
    "e": "i",
    "E": "I",
    "L": "i",
    "n": "4s",
    "N": "16s",
    "Z": "64s",
}
#: Stored integer = round(value × scale) for the scaled format characters.
FIELD_SCALE = {"c": 100.0, "C": 100.0, "e": 100.0, "E": 100.0, "L": 1e7}


class DataFlashWriter:
    """Append DataFlash messages to a byte buffer (test helper).

    ``define(name, fmt, columns)`` emits the FMT message of a new type; ``write(name, **values)``
    appends one message (missing columns are 0); ``save(path)`` writes the buffer.
    """

    def __init__(self) -> None:
        self.buf = bytearray()
        self.formats: dict[str, tuple[int, str, list[str]]] = {}
        self._next_type = 129

    def define(self, name: str, fmt: str, columns: str) -> None:
        typ = self._next_type
        self._next_type += 1
        length = 3 + struct.calcsize("<" + "".join(STRUCT_CODES[c] for c in fmt))
        self.formats[name] = (typ, fmt, columns.split(","))
        body = struct.pack(
            "<BB4s16s64s", typ, length, name.encode(), fmt.encode(), columns.encode()
        )
        self.buf += bytes([0xA3, 0x95, 0x80]) + body

    def write(self, name: str, **values: float) -> None:
        typ, fmt, cols = self.formats[name]
        packed = []
        for c, col in zip(fmt, cols, strict=True):
            v = values.get(col, 0)
            if c in "nNZ":
                packed.append(str(v).encode() if v else b"")
            elif c in FIELD_SCALE:
                packed.append(int(round(float(v) * FIELD_SCALE[c])))
            elif c in "fd":
                packed.append(float(v))
            else:
                packed.append(int(round(float(v))))
        self.buf += bytes([0xA3, 0x95, typ]) + struct.pack(
            "<" + "".join(STRUCT_CODES[c] for c in fmt), *packed
        )

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_bytes(bytes(self.buf))
        return path
