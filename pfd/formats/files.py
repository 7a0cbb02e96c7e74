"""Reading a capture's or a map's bytes: a regular file of a bounded size, or one line saying why not."""

from __future__ import annotations

import os
import stat
import struct
from pathlib import Path

from pfd.errors import DataFormatError


def read_file_bytes(path: Path, limit: int, what: str) -> bytes:
    """The bytes of ``path``, at most ``limit`` of them; ``what`` ("a PCD capture") names the file in errors.

    The file is looked at before it is opened (opening a pipe waits for a writer) and read no further than
    the limit, should it have grown since.
    """
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise DataFormatError(f"{path}: not a regular file ({what} is a file)")
        if st.st_size > limit:
            raise DataFormatError(f"{path}: {st.st_size} bytes, more than the {limit >> 20} MiB {what} may be")
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except FileNotFoundError:
        raise DataFormatError(f"{path}: no such file") from None
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if len(data) > limit:
        raise DataFormatError(f"{path}: more than the {limit >> 20} MiB {what} may be")
    return data


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_chunk_problem(data: bytes) -> str | None:
    """Why a PNG's chunks do not fit in its bytes (None when they do, or when it is no PNG at all).

    Pillow takes a chunk's length on trust and reads that much: a flipped byte in an IDAT's length had it
    ask for a gigabyte of a 120 kB file. Checked on the bytes before Pillow sees them.
    """
    if not data.startswith(PNG_SIGNATURE):
        return None  # not a PNG: Pillow says what it is
    pos = len(PNG_SIGNATURE)
    while pos + 8 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        left = len(data) - pos - 12
        if length > left:
            return f"its {kind!r} chunk claims {length} bytes, {max(left, 0)} follow"
        if kind == b"IEND":
            return None
        pos += 12 + length
    return None
