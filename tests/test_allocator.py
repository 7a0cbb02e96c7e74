"""The heap setting every pfd command makes (pfd/allocator.py)."""

from __future__ import annotations

import sys

import pytest

from pfd.allocator import keep_arrays_in_heap


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt is Linux's")
def test_glibc_takes_the_thresholds_and_taking_them_again_is_harmless() -> None:
    assert keep_arrays_in_heap() is True
    assert keep_arrays_in_heap() is True


def test_elsewhere_nothing_changes(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "platform", "darwin")
    assert keep_arrays_in_heap() is False
