"""Every code block of README.md and docs/*.md is a test, and every link of them resolves.

Each fenced block is classified by :func:`kind_of`; a block no rule knows fails
:func:`test_every_block_has_a_test`, so a new block in the docs needs a test. Blocks that need
a running system run in ``tests/docs/test_docs_live.py`` against one ``moirs up``; blocks that
cannot run here are listed in :data:`CANNOT_RUN` with the reason. ``docs/cli.md`` is generated
from ``--help`` and checked by ``tests/cli/test_cli_docs.py``.

The checks are what a reader relies on (exit 0, the facts of the output), not the exact
wording, which other commands' owners may improve.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

from tests.conftest import MOIRS, REPO, run_moirs

DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
GENERATED = {REPO / "docs" / "cli.md"}  # checked against --help by tests/cli/test_cli_docs.py
_FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
_LINK = re.compile(r"(?<!\!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


@dataclass(frozen=True)
class Block:
    """One fenced code block: its page, index on the page, language and text."""

    path: Path
    index: int
    lang: str
    text: str

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(REPO)}#{self.index}"

    @property
    def first(self) -> str:
        return self.text.splitlines()[0] if self.text.strip() else ""


def blocks(path: Path) -> list[Block]:
    text = path.read_text()
    return [Block(path, i, m.group(1), m.group(2)) for i, m in enumerate(_FENCE.finditer(text))]


ALL_BLOCKS = [b for page in DOCS if page not in GENERATED for b in blocks(page)]

#: blocks a test cannot run on this machine, by (page, first line's start): the reason
CANNOT_RUN = {
    ("docs/ros2.md", "export RMW_IMPLEMENTATION"): "needs a ROS 2 Jazzy shell with rmw_zenoh "
    "(the bridge's wire format is tested by tests/ros2/test_ros2*.py)",
    ("docs/ros2.md", "ros2 topic echo"): "needs a ROS 2 Jazzy shell with rmw_zenoh",
}
#: blocks that run in tests/docs/test_docs_live.py against a live `moirs up`, by (page, first line)
LIVE = {
    ("README.md", "moirs up: Zenoh router"): "the banner of moirs up",
    ("README.md", "moirs plan --scene farm_cell"): "the tour, in its order",
    ("README.md", "import json, zenoh"): "the plug snippet",
    ("docs/planner.md", "moirs planner "): "plan lines against the live planner",
    ("docs/design.md", "moirs design --scene farm_cell --inventory H:3,L:3,links:3 --json"): (
        "`moirs plug SEQ` back to the default arm (the --json search it feeds: see SEARCH)"
    ),
}
#: blocks run by another test (a second, differently configured system, or a page's own
#: example test): that test, and what it must hold to be running this block
ELSEWHERE = {
    ("docs/security.md", "moirs certs certs/"): (
        "tests/security/test_security_system.py",
        "secure=",
    ),
    ("docs/architecture.md", "with UpProcess(log_dir)"): (
        "tests/system/test_system.py",
        "UpProcess(",
    ),
    ("docs/testing.md", "@pytest.mark.moirs_system"): (
        "tests/docs/test_testing_example.py",
        "moirs_system",
    ),
    ("docs/testing.md", "moirs up --record plug.mcap"): (
        "tests/docs/test_testing_example.py",
        "record=path",
    ),
    ("docs/testing.md", "import json"): ("tests/docs/test_testing_example.py", "testing.md"),
}
#: blocks of a long search (minutes of CPU on 2 cores): their commands' flags are checked here
#: and the search itself by tests/planner/test_design.py on small inventories
SEARCH = {
    ("README.md", "moirs design --scene farm_cell"),
    ("docs/design.md", "moirs design --scene farm_cell --inventory H:3,L:3,links:3\n"),
    ("docs/design.md", "moirs design --scene farm_cell --inventory H:3,L:3,links:3 --json"),
    ("docs/design.md", "moirs design --scene farm_cell --inventory H:3,L:3,links:3 --render"),
}
#: sample outputs checked against what the command prints, by (page, first line)
OUTPUT = {
    ("docs/design.md", "moirs design: scene farm_cell"): "design",
    ("docs/planner.md", "numba cache"): "planner log",
    ("docs/model.md", "at q = 0, module 3"): "modelgen log",
    ("docs/sequence.md", "unit type 5 in token"): "parse errors",
    ("docs/sequence.md", "warning: module 2 port=45"): "grid warning",
}
#: text that is not a command: grammar, equations, a directory tree, an excerpt of a file
TEXT = {
    ("docs/sequence.md", "sequence := unit"): "the grammar: its examples parse (below)",
    (
        "docs/sequence.md",
        "A_i(q_i) = Trans",
    ): "the kinematics equations (tests/model/test_kinematics.py)",
    ("docs/architecture.md", "services/<name>/"): "a directory layout: checked against services/",
    ("docs/architecture.md", "# services/<name>/service.py"): "a service skeleton: it compiles",
    ("docs/model.md", "<robot name="): "an SRDF excerpt: the generated SRDF has these elements",
    ("README.md", "H1-L3(pivot=90,port=45)-L1"): "a sequence: it parses",
}


def _key(block: Block, table: Mapping[tuple[str, str], object] | set[tuple[str, str]]) -> bool:
    page = str(block.path.relative_to(REPO))
    return any(page == p and (block.text.startswith(s)) for p, s in table)


def kind_of(block: Block) -> str | None:
    """Which test runs ``block``: cannot, live, search, output, text, json, python, synopsis,
    offline; None if no rule knows it."""
    if _key(block, CANNOT_RUN):
        return "cannot"
    if _key(block, ELSEWHERE):
        return "elsewhere"
    if _key(block, LIVE):
        return "live"
    if _key(block, SEARCH):
        return "search"
    if _key(block, OUTPUT):
        return "output"
    if _key(block, TEXT):
        return "text"
    if block.path.name == "benchmarks.md":
        # measured output of a bench/ script (it varies with the machine): figures, which
        # the bench scripts print, not commands a reader runs
        return "figures"
    if block.lang == "json":
        return "json"
    if block.lang == "python":
        return "python"
    lines = command_lines(block)
    if lines and any("[" in line for line in lines):
        return "synopsis"
    if lines:
        return "offline"
    return None


def command_lines(block: Block) -> list[str]:
    """The block's ``moirs`` command lines, with continuation lines joined, comments cut."""
    out: list[str] = []
    for raw in block.text.splitlines():
        line = raw.split("  #")[0].rstrip()
        if out and raw.startswith(" ") and not line.lstrip().startswith("moirs "):
            out[-1] += " " + line.strip()
        elif line.startswith("moirs ") and not re.match(r"moirs [\w-]+:", line):
            out.append(line)  # (not a sample of output such as "moirs up: Zenoh router ...")
    return out


def test_blocks_run_elsewhere_are_run_there() -> None:
    for (page, start), (test, mark) in ELSEWHERE.items():
        assert mark in (REPO / test).read_text(), f"{test} does not run {page}: {start}"


def test_the_harness_snippet_names_real_methods() -> None:
    from moirs.harness import UpProcess

    snippet = _block_text("docs/architecture.md", "with UpProcess(log_dir)")
    for method in re.findall(r"up\.(\w+)\(", snippet):
        assert callable(getattr(UpProcess, method, None)), method


def _block_text(page: str, start: str) -> str:
    return next(
        b.text
        for b in ALL_BLOCKS
        if str(b.path.relative_to(REPO)) == page and b.text.startswith(start)
    )


def test_every_block_has_a_test() -> None:
    unknown = [b.name + ": " + b.first for b in ALL_BLOCKS if kind_of(b) is None]
    assert not unknown, (
        f"code blocks with no test (add a rule in tests/docs/test_docs.py): {unknown}"
    )
    assert len(ALL_BLOCKS) > 40  # the pages were read at all


def test_cannot_run_lists_only_blocks_that_exist() -> None:
    # A stale entry would hide a block that was rewritten into something runnable.
    for table in (CANNOT_RUN, ELSEWHERE, LIVE, OUTPUT, TEXT, SEARCH):
        for page, start in table:
            assert any(
                str(b.path.relative_to(REPO)) == page and b.text.startswith(start)
                for b in ALL_BLOCKS
            ), f"{page}: no block starts with {start!r}"


# -- links ---------------------------------------------------------------------------------------
def _anchors(path: Path) -> set[str]:
    """GitHub's heading anchors of a page."""
    out = set()
    for heading in re.findall(r"^#+\s+(.*)$", path.read_text(), re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        out.add(slug)
    return out


@pytest.mark.parametrize("page", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_links_resolve(page: Path) -> None:
    text = _FENCE.sub("", page.read_text())  # links in code blocks are not links
    broken = []
    for match in _LINK.finditer(text):
        target = match.group(1) or match.group(2)
        if re.match(r"[a-z]+:", target):  # http(s), mailto: not fetched (no network here)
            continue
        file_part, _, anchor = target.partition("#")
        resolved = (page.parent / file_part).resolve() if file_part else page
        if not resolved.exists():
            broken.append(f"{target}: no such file {resolved.relative_to(REPO.resolve())}")
        elif anchor and resolved.suffix == ".md" and anchor not in _anchors(resolved):
            broken.append(f"{target}: no heading #{anchor}")
    assert not broken, f"{page.relative_to(REPO)}: broken links: {broken}"


@pytest.mark.parametrize(
    "page", [p for p in DOCS if p not in GENERATED], ids=lambda p: str(p.relative_to(REPO))
)
def test_no_reference_to_the_unshipped_design_notes(page: Path) -> None:
    # "design.md §3" meant the design notes of the project's start, not the shipped
    # docs/design.md (which is `moirs design`): a reader cannot follow it.
    stale = re.findall(r".{0,30}design\.md §\d.{0,20}", page.read_text())
    assert not stale, f"{page.relative_to(REPO)} cites the unshipped design notes: {stale}"


# -- blocks that are data ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "block", [b for b in ALL_BLOCKS if kind_of(b) == "json"], ids=lambda b: b.name
)
def test_json_blocks(block: Block) -> None:
    doc = json.loads(block.text)
    if "$id" in doc:  # a schema: it must be the shipped one, word for word
        name = doc["$id"].split(":")[-2]
        shipped = json.loads((REPO / "common/fabric/schemas" / f"{name}.json").read_text())
        assert doc == shipped, f"{block.name} differs from common/fabric/schemas/{name}.json"
    elif block.path.name == "scene.md":
        from common.fabric.messages import Scene

        scene = Scene.from_dict(doc)
        assert [o.name for o in scene.obstacles] == ["tray", "pot_1", "lamp"]
    else:
        assert isinstance(doc, dict) and doc


@pytest.mark.parametrize(
    "block", [b for b in ALL_BLOCKS if kind_of(b) == "python"], ids=lambda b: b.name
)
def test_python_blocks_run(block: Block) -> None:
    exec(compile(block.text, block.name, "exec"), {"__name__": "doc_block"})


def test_shipped_example_files_load() -> None:
    from common.model.dh import load_dh
    from common.model.scene import load_scene, scene_targets

    assert len(load_dh(REPO / "examples/my_arm.csv")) == 3
    scene = load_scene(REPO / "examples/bench_cell.json")
    assert list(scene_targets(scene)) == ["pick_a", "pick_b"]


def test_text_blocks_hold_what_they_say() -> None:
    from common.model.sequence import parse_sequence

    grammar = next(b for b in ALL_BLOCKS if b.text.startswith("sequence := unit"))
    assert "pivot" in grammar.text and "port" in grammar.text
    for example in ("H3-L4", "H1-H4-L4", "H1-L3(pivot=90,port=45)-L1", " H1 - L1 (pivot = 15) "):
        assert parse_sequence(example).units
    layout = next(b for b in ALL_BLOCKS if b.text.startswith("services/<name>/"))
    for service in ("planner", "modelgen", "discovery"):
        for name in re.findall(r"^\s+(\w+\.py)", layout.text, re.M):
            assert (REPO / "services" / service / name).exists(), (service, name)
    skeleton = next(b for b in ALL_BLOCKS if b.text.startswith("# services/<name>/service.py"))
    compile(skeleton.text.replace("<name>", "name"), skeleton.name, "exec")


def test_srdf_excerpt_matches_the_generated_srdf() -> None:
    from common.model.robot import build_robot
    from common.model.sequence import parse_sequence
    from common.model.srdf import build_srdf

    excerpt = next(b for b in ALL_BLOCKS if b.text.startswith("<robot name="))
    srdf, _ = build_srdf(build_robot(parse_sequence("H1-L3(pivot=90,port=45)-L1")))
    for element in re.findall(r"<(\w+)[ >]", excerpt.text):
        assert f"<{element}" in srdf, element


def test_parse_errors_are_the_documented_ones() -> None:
    from common.fabric.exceptions import MoirsError
    from common.model.sequence import parse_sequence

    block = next(b for b in ALL_BLOCKS if b.text.startswith("unit type 5 in token"))
    # A sequence that gives each documented error: the bad token at its place after H1s.
    for line in block.text.splitlines():
        found = re.search(r"token (\d+) '([^']*)'", line) or re.search(r"token (\d+)", line)
        assert found, line
        place = int(found.group(1))
        token = found.group(2) if found.lastindex == 2 else ""
        text = "-".join(["H1"] * (place - 1) + [token] + ([] if token else ["L1"]))
        with pytest.raises(MoirsError) as caught:
            parse_sequence(text)
        assert str(caught.value) == line, (text, str(caught.value))


# -- commands that need nothing running ---------------------------------------------------------
@cache
def _help(command: str) -> str:
    result = run_moirs(*shlex.split(command), "--help")
    assert result.returncode == 0, result.stderr
    return result.stdout


@pytest.mark.parametrize(
    "block",
    [b for b in ALL_BLOCKS if kind_of(b) in ("synopsis", "search", "live", "offline", "elsewhere")],
    ids=lambda b: b.name,
)
def test_every_flag_of_a_documented_command_exists(block: Block) -> None:
    for line in command_lines(block):
        words = shlex.split(line.replace("[", " ").replace("]", " "))
        name = words[1]
        flags = [w.split("=")[0] for w in words if w.startswith("--")]
        helptext = _help(name)
        missing = [f for f in flags if f not in helptext]
        assert not missing, f"{block.name}: `moirs {name}` has no {missing} in its --help"


def _run_line(line: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    argv = shlex.split(line)
    assert argv[0] == "moirs", line
    return subprocess.run(
        [*MOIRS, *argv[1:]],
        cwd=cwd,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "HOME": str(cwd)},
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    """A directory like the repository's root for the docs' relative paths: examples/."""
    shutil.copytree(REPO / "examples", tmp_path / "examples")
    return tmp_path


def test_offline_commands_of_the_tour(workdir: Path) -> None:
    info = _run_line("moirs info 'H1-L3(pivot=90,port=45)-L1'", workdir)
    assert info.returncode == 0, info.stderr
    for fact in ("mod3-e151ce71faf8", "standard DH", "torque margins", "SRDF"):
        assert fact in info.stdout, fact
    # docs/sequence.md's warning, word for word as the page shows it
    warning = next(b for b in ALL_BLOCKS if b.text.startswith("warning: module 2 port=45"))
    assert warning.text.strip() in info.stderr

    dh = _run_line("moirs dh2seq examples/my_arm.csv", workdir)
    assert dh.returncode == 0, dh.stderr
    assert re.search(r"sequence\s+H1-\w3\(pivot=90,port=60\)-L1", dh.stdout), dh.stdout

    urdf = _run_line("moirs urdf 'H1-H4(pivot=90)-L4' -o arm.urdf", workdir)
    assert urdf.returncode == 0, urdf.stderr
    import pinocchio
    import yourdfpy

    text = (workdir / "arm.urdf").read_text()
    assert pinocchio.buildModelFromXML(text).nq == 3
    assert len(yourdfpy.URDF.load(str(workdir / "arm.urdf")).actuated_joint_names) == 3


def test_render_commands_of_the_readme(workdir: Path) -> None:
    from PIL import Image

    readme = (REPO / "README.md").read_text()
    pictures = re.findall(r"!\[([^\]]+)\]\(docs/img/(\w+)\.png\)", readme)
    sequences = [(alt, name) for alt, name in pictures if re.fullmatch(r"[HL][\w(),=.\-]*", alt)]
    assert len(sequences) == 6, pictures
    alt, name = sequences[-1]
    result = _run_line(f"moirs render '{alt}' -o {name}.png --width 480 --height 360", workdir)
    assert result.returncode == 0, result.stderr
    shipped = Image.open(REPO / "docs" / "img" / f"{name}.png")
    assert Image.open(workdir / f"{name}.png").size == shipped.size == (480, 360)


def test_certs_command_of_security_md(workdir: Path) -> None:
    block = next(b for b in ALL_BLOCKS if b.text.startswith("moirs certs certs/"))
    result = _run_line(command_lines(block)[0], workdir)
    assert result.returncode == 0, result.stderr
    assert (workdir / "certs" / "operator.json5").exists() or list((workdir / "certs").iterdir())
