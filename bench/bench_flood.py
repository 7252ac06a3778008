"""Flood benchmark (issue 14 item 4): 10k/s invalid plug/unplug puts for 10 s, and what it costs.

* ``moirs up --only sim,discovery,modelgen`` runs as a subprocess; a client floods
  ``sim/plug`` and ``sim/unplug`` with the invalid commands of tests/security/test_flood.py (off the
  chain, wrong type, not JSON, bad unit, 1e400, 10,000 deep, oversize) at ``--rate`` for
  ``--seconds``. Downtime is the time during which a module token was gone, the sequence was
  shorter or ``model/info`` was deleted; log growth is what ``sim.log`` gained.
* The cost of one rejection, in this process: size check, decode and schema check until the
  ``MessageError``, and the rate-limited log's counter.

Run: ``python bench/bench_flood.py [--rate 10000] [--seconds 10]``.
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
import tempfile
import threading
import time
import timeit
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.canbus.zenoh_bus import decode_frame
from common.fabric import keys
from common.fabric.exceptions import CanProtocolError, MessageError
from common.fabric.messages import Plug, Unplug
from common.fabric.rejections import RejectionLog
from moirs.harness import UpProcess
from tests.security.test_flood import INVALID, flood


class Downtime:
    """Seconds during which the arm was not all there: a token gone, the model deleted."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.down_since: float | None = None
        self.total_s = 0.0
        self.events: list[str] = []
        self.missing: set[str] = set()
        self.entities = [
            session.declare_subscriber(keys.model_info(), self._on_sample),
            session.liveliness().declare_subscriber(keys.modules_all(), self._on_sample),
        ]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now, key = time.monotonic(), str(sample.key_expr)
        with self.lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.missing.add(key)
                self.events.append(f"{key} gone")
            else:
                self.missing.discard(key)
            if self.missing and self.down_since is None:
                self.down_since = now
            elif not self.missing and self.down_since is not None:
                self.total_s += now - self.down_since
                self.down_since = None

    def close(self) -> float:
        for entity in self.entities:
            entity.undeclare()
        with self.lock:
            if self.down_since is not None:
                self.total_s += time.monotonic() - self.down_since
            return self.total_s


class Heartbeats:
    """Gaps between each module's CAN heartbeats (COB 0x700 + node) on the simulated bus."""

    def __init__(self, session: zenoh.Session) -> None:
        self.last: dict[int, float] = {}
        self.gaps: list[float] = []
        # heartbeats travel on the NMT function key (docs/can-protocol.md), one frame each
        self.sub = session.declare_subscriber(keys.can_function(function="nmt"), self._on_frame)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            _, msg = decode_frame(sample.payload.to_bytes())
        except CanProtocolError:
            return
        node = msg.arbitration_id - 0x700
        if 1 <= node <= 127 and len(msg.data) == 1:
            if node in self.last:
                self.gaps.append(now - self.last[node])
            self.last[node] = now

    def take(self) -> list[float]:
        gaps, self.gaps = self.gaps, []
        return gaps

    def close(self) -> None:
        self.sub.undeclare()


def _gap_summary(gaps: list[float]) -> str:
    if not gaps:
        return "no heartbeats"
    ordered = sorted(gaps)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return f"{len(gaps)} gaps, p99 {p99 * 1e3:.0f} ms, max {ordered[-1] * 1e3:.0f} ms"


def rejection_cost_us() -> dict[str, float]:
    """Microseconds per rejected payload, per kind of invalid payload (median of 5 runs)."""
    log = RejectionLog(logging.getLogger("bench.flood"), interval_s=3600.0)
    log.report("k", logging.WARNING, "first")  # later ones are only counted
    out = {}
    for key, payload in INVALID:
        message_type = Plug if key.endswith("plug") and "unplug" not in key else Unplug
        data = payload.encode()

        def reject(message_type: type = message_type, data: bytes = data) -> None:
            try:
                message_type.check_size(len(data))
                message_type.from_json(data)  # schema-valid ones: the chain refuses them next
            except MessageError as exc:
                log.report("k", logging.WARNING, str(exc))

        number = 200 if len(data) > 1000 else 2000
        runs = timeit.repeat(reject, number=number, repeat=5)
        out[f"{key.rsplit('/', 1)[-1]} {payload[:28]!r}"] = sorted(runs)[2] / number * 1e6
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=10_000.0, help="puts per second")
    parser.add_argument("--seconds", type=float, default=10.0, help="flood length")
    args = parser.parse_args()
    print(subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    print(time.strftime("%Y-%m-%d %H:%M:%S %Z"))
    for what, us in rejection_cost_us().items():
        print(f"rejection cost {what:<48} {us:8.1f} us")
    with tempfile.TemporaryDirectory() as tmp:
        logs = Path(tmp)
        up = UpProcess(logs, only=("sim", "discovery", "modelgen"))
        try:
            before = up.wait_info(lambda i: i.get("dof") == 3, timeout_s=120)
            sim_log = logs / "sim.log"
            beats = Heartbeats(up.session)
            # The same time without a flood first: on a loaded shared box, load alone can
            # cut the chain (issue 11 item 4), and that is not the flood's doing.
            watch = Downtime(up.session)
            time.sleep(args.seconds + 2.0)
            print(
                f"no flood, {args.seconds:.0f} s: downtime {watch.close():.2f} s; "
                f"heartbeats {_gap_summary(beats.take())}"
            )
            size0 = sim_log.stat().st_size
            watch = Downtime(up.session)
            started = time.monotonic()
            sent = flood(up.session, args.rate, args.seconds)
            elapsed = time.monotonic() - started
            gaps = beats.take()
            time.sleep(2.0)  # past discovery's loss detection
            downtime = watch.close()
            beats.close()
            after = up.wait_info(lambda i: i.get("dof") == 3, timeout_s=10)
            growth = sim_log.stat().st_size - size0
            print(f"flood: {sent} invalid puts in {elapsed:.1f} s ({sent / elapsed:.0f}/s)")
            print(
                f"flood: downtime {downtime:.2f} s; heartbeats {_gap_summary(gaps)}; "
                f"events: {watch.events[:5]}"
            )
            print(f"model kept: {after['model_id'] == before['model_id']}")
            print(f"sim.log growth: {growth} bytes ({growth / 1024:.1f} KB)")
        finally:
            up.stop()


if __name__ == "__main__":
    main()
