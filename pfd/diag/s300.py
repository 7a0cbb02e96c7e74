"""`pfd diag s300`: scan rate, CRC failure rate, protocol and range statistics of a SICK S300."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pfd.config import PfdConfig
from pfd.drivers.sick_s300 import S300Laser, S300Scan
from pfd.drivers.sleeper import WALL, Sleeper


def diagnose_s300(
    cfg: PfdConfig,
    *,
    count: int = 50,
    plot: str | Path | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleeper: Sleeper = WALL,
) -> dict[str, Any]:
    """Read ``count`` scans from the scanner described by ``cfg.s300``; raises a DeviceError on failure.

    The scan rate is that of their arrivals on ``clock`` (an emulated scanner's virtual clock).
    """
    s = cfg.s300
    report: dict[str, Any] = {"ok": False, "port": s.port, "baud": s.baud}
    with S300Laser(s, clock=clock, sleeper=sleeper) as laser:
        scans = [laser.read(s.timeout_s) for _ in range(count)]
        elapsed = scans[-1].received - scans[0].received
        health = laser.health()
    last = scans[-1]
    valid = np.concatenate([sc.ranges_m[np.isfinite(sc.ranges_m)] for sc in scans])
    report.update(
        scans=len(scans),
        scan_rate_hz=round((len(scans) - 1) / elapsed, 2) if elapsed > 0 and len(scans) > 1 else 0.0,
        crc_errors=health.crc_failures,
        crc_error_rate=round(health.crc_failures / max(1, health.crc_failures + health.telegrams), 5),
        dropped_scans=health.dropped_scans,
        bytes_discarded=health.bytes_discarded,
        protocol=health.variant,
        status=health.last_status,
        beams=len(last.ranges_m),
        valid_fraction=round(float(np.isfinite(last.ranges_m).mean()), 3),
        ranges_m=_range_stats(valid),
    )
    if plot:
        report["plot"] = str(plot_scan(last, plot))
    report["ok"] = health.last_status == "ok" and len(valid) > 0
    return report


def _range_stats(valid: np.ndarray) -> dict[str, float | None]:
    if not len(valid):
        return {"min": None, "max": None, "median": None}
    return {"min": round(float(valid.min()), 3), "max": round(float(valid.max()), 3), "median": round(float(np.median(valid)), 3)}


def plot_scan(scan: S300Scan, path: str | Path) -> Path:
    """The scan seen from above in the scanner's frame (x forward, y left), saved as an image."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = np.isfinite(scan.ranges_m)
    x = scan.ranges_m[ok] * np.cos(scan.angles[ok])
    y = scan.ranges_m[ok] * np.sin(scan.angles[ok])
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.scatter(y, x, s=3)
    ax.plot([0], [0], "r^")
    ax.set_xlabel("y, left (m)")
    ax.set_ylabel("x, forward (m)")
    ax.invert_xaxis()
    ax.set_aspect("equal")
    ax.set_title(f"S300 scan {scan.scan_number}: {int(ok.sum())} of {len(ok)} beams valid")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)
