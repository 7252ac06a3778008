"""Fast help, typos, --version, one exit code per class, JSON errors and the same flag spelt the
same in every command (issue 24 items 2 and 3).

The help tests look at what was imported, not at a clock: ``moirs --help`` that imports no
command module is fast on any machine (bench/bench_cli.py prints the times).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from importlib import metadata

import pytest

from common.fabric.exceptions import SequenceError
from common.fabric.service import NoAnswerError, ReplyError
from common.fabric.session import RouterUnreachable
from moirs.cli import COMMANDS, build_parser
from moirs.exits import EXIT_TABLE, ExitCode, Refused, error_document, exit_code_of
from tests.conftest import REPO, run_moirs

#: modules a light answer must not pay for
HEAVY = ("zenoh", "numpy", "pinocchio", "coal", "ompl", "jsonschema", "tqdm")


def _imported_after(argv: list[str]) -> tuple[int, set[str], str, str]:
    """Run ``moirs ARGV`` in a fresh interpreter; its code, the heavy/command modules it
    imported, its stdout and stderr."""
    code = (
        "import sys, json\n"
        "from moirs.cli import main\n"
        "try:\n"
        f"    rc = main({argv!r})\n"
        "except SystemExit as e:\n"
        "    rc = e.code\n"
        "mods = [m for m in sys.modules if m.split('.')[0] in "
        f"{HEAVY!r} or m.startswith(('moirs.commands.', 'services.', 'simulator.', 'viewer.'))]\n"
        "print('@@' + json.dumps([rc, mods]), file=sys.stderr)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60
    )
    tail = [line for line in out.stderr.splitlines() if line.startswith("@@")]
    assert tail, out.stderr
    rc, mods = json.loads(tail[-1][2:])
    err = "\n".join(line for line in out.stderr.splitlines() if not line.startswith("@@"))
    return int(rc or 0), set(mods), out.stdout, err


def test_help_imports_no_command_and_lists_every_command_and_the_exit_codes() -> None:
    rc, mods, out, _ = _imported_after(["--help"])
    assert rc == 0 and mods == set(), mods
    for name in COMMANDS:
        assert f"\n    {name}" in out, name
    for code, _text in EXIT_TABLE:
        assert f"  {code:>3}  " in out


def test_a_bare_moirs_shows_the_commands_and_exits_2() -> None:
    rc, mods, out, err = _imported_after([])
    assert rc == ExitCode.USAGE and mods == set() and out == ""
    assert "plan" in err and "design" in err and "usage: moirs" in err


def test_a_typo_suggests_the_command_without_importing_any() -> None:
    rc, mods, _, err = _imported_after(["pln", "--joints", "1,2,3"])
    assert rc == ExitCode.USAGE and mods == set()
    assert err.strip().splitlines() == [
        "moirs: error: unknown command 'pln'; did you mean 'plan' or 'planner' or 'plug'? "
        "(`moirs --help` lists them)"
    ]


def test_a_command_help_imports_that_command_only() -> None:
    rc, mods, out, _ = _imported_after(["plug", "--help"])
    assert rc == 0 and "--from FILE" in out
    assert {m for m in mods if m.startswith("moirs.commands.")} == {"moirs.commands.plug"}


def test_version_is_the_package_metadata() -> None:
    out = run_moirs("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"moirs {metadata.version('moirs')}"


def test_a_usage_error_with_json_is_json_on_stdout_too() -> None:
    out = run_moirs("plan", "--joints", "x,y", "--json")
    assert out.returncode == 2 and "'x,y'" in out.stderr
    doc = json.loads(out.stdout)["error"]
    assert doc["kind"] == "usage" and "'x,y'" in doc["message"] and doc["exit_code"] == 2


def test_no_router_fails_before_the_heavy_imports_with_its_own_code_and_json() -> None:
    # port 9 (discard) on loopback: nothing listens there
    rc, mods, out, err = _imported_after(
        ["plan", "--joints", "0,0,0", "--json", "--connect", "tcp/127.0.0.1:9"]
    )
    assert rc == ExitCode.UNREACHABLE
    assert not {"pinocchio", "coal", "ompl"} & {m.split(".")[0] for m in mods}, mods
    doc = json.loads(out)["error"]
    assert doc["kind"] == "router_unreachable" and "tcp/127.0.0.1:9" in doc["message"]
    assert err.strip().startswith("moirs plan: error: cannot reach the Zenoh router")


@pytest.mark.parametrize(
    ("exc", "code"),
    [
        (RouterUnreachable("no router"), ExitCode.UNREACHABLE),
        (NoAnswerError("no planner answered"), ExitCode.UNREACHABLE),
        (ReplyError("no_model", "no model yet"), ExitCode.REFUSED),
        (ReplyError("goal_in_collision", "j3 - tray"), ExitCode.REFUSED),
        (ReplyError("unreachable", "out of reach"), ExitCode.REFUSED),
        (Refused("bus_refused", "busy"), ExitCode.REFUSED),
        (ReplyError("bad_request", "a bad field"), ExitCode.USAGE),
        (SequenceError("bad token", token="Q3", token_index=2), ExitCode.USAGE),
    ],
)
def test_every_error_class_has_its_code(exc: Exception, code: int) -> None:
    assert exit_code_of(exc) == code
    doc = error_document(exc)["error"]
    assert doc["exit_code"] == code and doc["message"]
    assert set(doc) == {"kind", "message", "details", "exit_code"}


def test_the_error_document_carries_the_offending_token() -> None:
    doc = error_document(SequenceError("bad token", token="Q3", token_index=2))["error"]
    assert doc["details"] == {"token": "Q3", "token_index": 2}


def _parse(command: str, argv: list[str]) -> argparse.Namespace:
    parser = build_parser(only=command)
    return parser.parse_args([command, *argv])


def test_joint_values_and_degrees_are_spelt_alike_in_plan_and_render() -> None:
    spellings = (
        ["--joints", "60,-30,45", "--deg"],
        ["--q", "60", "-30", "45", "--degrees"],
        ["--joints", "60", "-30", "45", "--degrees"],
        ["--q", "60,-30,45", "--deg"],
    )
    for argv in spellings:
        plan = _parse("plan", argv)
        render = _parse("render", ["H1-L1", "-o", "x.png", *argv])
        assert plan.joints == render.joints == [60.0, -30.0, 45.0], argv
        assert plan.deg is True and render.deg is True


def test_a_negative_first_value_is_a_value_not_a_flag() -> None:
    assert _parse("plan", ["--joints", "-30,45,-10", "--deg"]).joints == [-30.0, 45.0, -10.0]
    assert _parse("plan", ["--joints", "-2.5,0"]).joints == [-2.5, 0.0]
    assert _parse("render", ["H1-L1", "-o", "x.png", "--q", "-1", "-2"]).joints == [-1.0, -2.0]


def test_old_flag_names_keep_working_beside_the_clearer_ones() -> None:
    assert _parse("plan", ["--q", "0", "--wait", "3"]).reply_timeout == 3.0
    assert _parse("plan", ["--q", "0", "--reply-timeout", "3"]).reply_timeout == 3.0
    design = ["--scene", "farm_cell", "--inventory", "H:1"]
    assert _parse("design", [*design, "--wait", "7"]).plug_timeout == 7.0
    assert _parse("design", [*design, "--plug-timeout", "7"]).plug_timeout == 7.0
    assert _parse("design", [*design, "--target", "a,b"]).targets == "a,b"
    assert _parse("plug", ["H1", "--wait", "9"]).plug_timeout == 9.0


def test_a_bad_joint_value_names_it() -> None:
    out = run_moirs("render", "H1-L1", "-o", "x.png", "--q", "1", "nan")
    assert out.returncode == 2 and "'nan'" in out.stderr and out.stderr.count("\n") == 1
