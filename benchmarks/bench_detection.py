"""How often the detector finds people, in simulation and on real captures, and how fast it is.

Run ``python benchmarks/bench_detection.py`` (``--quick`` for fewer cases). Simulated people are of parts
(1.50-1.95 m, any heading, walking or standing, arms out or dark clothes now and then) rendered with the
Kinect v2's artefacts; the real captures are tests/data/real, scored as ``pfd detect`` scores them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pfd.allocator import keep_arrays_in_heap
from pfd.config import PfdConfig
from pfd.evaluation.detection_rates import groups, single_person
from pfd.evaluation.detection_scores import score_frame, total
from pfd.formats.captures import read_captures
from pfd.perception.detector import detect
from pfd.perception.floor import Floor

REAL = Path(__file__).resolve().parent.parent / "tests" / "data" / "real"


def bench_real(cfg: PfdConfig, height_error: float | None) -> None:
    """The development set with the manifest's floor, or with no tilt and the height ``height_error`` off."""
    scores = []
    for capture, frame in read_captures(REAL):
        assert capture.camera_height is not None and capture.tilt is not None and capture.people is not None
        prior = Floor.from_mount(capture.camera_height, capture.tilt) if height_error is None else Floor.from_mount(capture.camera_height + height_error, 0.0)
        found = detect(frame, prior, cfg.detector)
        scores.append(score_frame([(p.x, p.y) for p in found.people], [(q.x, q.y) for q in capture.people]))
    how = "the manifest's height and tilt" if height_error is None else f"no tilt, height {height_error:+.1f} m off"
    print(f"real captures, {how}: {total(scores).describe()} (targets: >= 95 % found with the manifest's, >= 90 % without; <= 0.1 false a frame; <= 10 cm)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer simulated cases")
    args = p.parse_args(argv)
    keep_arrays_in_heap()  # as every pfd command does
    cfg = PfdConfig()
    n = 200 if args.quick else 1000
    t0 = time.perf_counter()
    print(f"simulated person anywhere in view (0.8-4.5 m): {single_person(cfg, n, seed=7).describe()} (target >= 98 %) [{time.perf_counter() - t0:.1f} s]")
    t0 = time.perf_counter()
    print(f"simulated group of three shoulder to shoulder, all three found: {groups(cfg, n // 4, seed=8).describe()} (target >= 95 %) [{time.perf_counter() - t0:.1f} s]")
    for error in (None, -0.3, 0.3):
        bench_real(cfg, error)
    return 0


if __name__ == "__main__":
    sys.exit(main())
