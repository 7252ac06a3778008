"""Viewer timings: ``moirs render`` per picture, and the live view's model swap and redraw.

Run: ``PYTHONPATH=. python bench/bench_viewer.py``. Prints one line per figure.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from common.model.sequence import parse_sequence
from common.model.urdf import sequence_to_urdf
from viewer.model import ArmModel, tool_trace
from viewer.render import render_sequence
from viewer.scene import ArmScene, start_server

SEQUENCES = ("H3-L4", "H1-H4-L4", "H4(pivot=75)-H3(pivot=-45)-L1")


def _ms(samples: list[float]) -> str:
    return f"median {statistics.median(samples) * 1e3:.1f} ms (min {min(samples) * 1e3:.1f})"


def main() -> None:
    for text in SEQUENCES:
        seq = parse_sequence(text)
        for width, height in ((480, 360), (800, 600)):
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                render_sequence(seq, width=width, height=height)
                times.append(time.perf_counter() - t0)
            print(f"render {text} {width}x{height}: {_ms(times)}")

    server = start_server(0)
    scene = ArmScene(server)
    try:
        swaps = []
        for text in ("H1-L1", "H1-H4-L4") * 3:
            urdf = sequence_to_urdf(parse_sequence(text))
            t0 = time.perf_counter()
            scene.show_model(ArmModel.from_urdf(urdf))
            swaps.append(time.perf_counter() - t0)
        print(f"live view model swap (parse URDF + rebuild scene, no browser): {_ms(swaps)}")
        arm = scene.arm
        assert arm is not None
        redraws = []
        for i in range(50):
            t0 = time.perf_counter()
            scene._apply(np.full(arm.dof, 0.01 * i))  # what the draw thread does per tick
            redraws.append(time.perf_counter() - t0)
        print(f"live view redraw of {arm.dof} joints (one tick): {_ms(redraws)}")
        qs = np.linspace(0, 1, 500)[:, None] * np.ones(arm.dof)
        t0 = time.perf_counter()
        tool_trace(arm, qs)
        print(f"tool trace of a 500-point trajectory: {(time.perf_counter() - t0) * 1e3:.1f} ms")
    finally:
        scene.close()
        server.stop()


if __name__ == "__main__":
    main()
