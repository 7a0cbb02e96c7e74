"""Constant tables of the robuLAB10's PURE protocol: request actions and response result codes.

Shared by the driver's codec and the emulator, which parse and build bytes with their own code.
"""

from __future__ import annotations

from enum import IntEnum


class Action(IntEnum):
    GET = 0x00
    QUERY = 0x01
    REPLACE = 0x02
    UPDATE = 0x03
    INSERT = 0x04
    DELETE = 0x05
    SUBMIT = 0x06


class Result(IntEnum):
    OK = 0x00
    SERVICE_NOT_FOUND = 0x01
    ACTION_NOT_SUPPORTED = 0x02
    UNKNOWN_ACTION = 0x03
    INVALID_LENGTH = 0x04
    INVALID_DATA = 0x05
