"""moirs/progress.py: a bar on a terminal, plain lines otherwise, one line for a slow step."""

from __future__ import annotations

import io
import threading

from moirs.progress import Progress, announce_if_slow


def test_piped_progress_is_plain_lines_at_most_one_per_interval() -> None:
    out = io.StringIO()
    with Progress("moirs design", "candidates", 120, stream=out, every_s=3600) as bar:
        bar.line("searching")
        bar.update(0, label="class 1/2 H-L (exhaustive)")
        bar.update(64, "best so far H1-L1")  # within the interval: no line
    lines = out.getvalue().splitlines()
    assert lines == [
        "moirs design: searching",
        "moirs design: class 1/2 H-L (exhaustive): 0 of 120 candidates",
    ]
    assert "\r" not in out.getvalue()


def test_every_update_is_a_line_when_the_interval_is_zero() -> None:
    out = io.StringIO()
    with Progress("moirs replay", "messages", None, stream=out, every_s=0) as bar:
        bar.update(3)
        bar.update(7, "at 0.5x")
    assert out.getvalue().splitlines() == [
        "moirs replay: 3 messages",
        "moirs replay: 7 messages; at 0.5x",
    ]


def test_a_terminal_gets_a_bar() -> None:
    out = io.StringIO()
    with Progress("moirs plan", "s of motion", 4.0, stream=out, terminal=True) as bar:
        bar.update(2.0, "executing")
    text = out.getvalue()
    assert "\r" in text and "moirs plan" in text and "2.0/4.0" in text and "executing" in text


def test_a_disabled_progress_says_nothing() -> None:
    out = io.StringIO()
    with Progress("moirs plan", "s", 1.0, stream=out, enabled=False) as bar:
        bar.line("x")
        bar.update(1.0)
    assert out.getvalue() == ""


class _Signalling(io.StringIO):
    def __init__(self) -> None:
        super().__init__()
        self.written = threading.Event()

    def write(self, text: str) -> int:
        self.written.set()
        return super().write(text)


def test_a_slow_step_is_announced_once_and_a_fast_one_not_at_all() -> None:
    slow = _Signalling()
    with announce_if_slow("moirs design: compiling", after_s=0.01, stream=slow):
        assert slow.written.wait(10.0)  # the step outlasts after_s: the line comes
    assert slow.getvalue() == "moirs design: compiling\n"
    fast = _Signalling()
    with announce_if_slow("moirs design: compiling", after_s=3600, stream=fast):
        pass
    assert fast.getvalue() == ""
