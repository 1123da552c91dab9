"""The documentation runs: every Python block of README.md and docs/*.md, and
every shell block marked runnable.

Convention (README, "Development"):

* every fenced ```` ```python ```` block runs; a file's blocks run in order in
  one namespace and one temporary working directory, so a later block uses the
  names and files of earlier ones. An illustrative snippet that cannot run is
  fenced ```` ```text ````;
* a shell block (```` ```bash ````, ``sh``, ``shell``, ``console``) runs only
  when the line just before its fence is ``<!-- runnable -->``; it runs with
  ``bash -euo pipefail`` in the same directory, interleaved with the Python
  blocks in document order. Installs, the 5-minute demo, training runs and
  real serial ports stay unmarked.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
MARKER = "<!-- runnable -->"
SHELLS = {"bash", "sh", "shell", "console"}
FENCE = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`]*)$")


@dataclass(frozen=True)
class Block:
    path: Path
    line: int  # 1-based line of the opening fence
    lang: str
    runnable: bool
    code: str

    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def blocks(path: Path) -> list[Block]:
    """The fenced code blocks of a markdown file, in order."""
    lines = path.read_text(encoding="utf-8").splitlines()
    out: list[Block] = []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, start = m["fence"], i
        lang = (m["info"].split() or [""])[0].lower()
        prev = next((lines[j].strip() for j in range(i - 1, -1, -1) if lines[j].strip()), "")
        i += 1
        body: list[str] = []
        while i < len(lines) and not lines[i].strip().startswith(fence):
            body.append(lines[i])
            i += 1
        i += 1
        out.append(Block(path, start + 1, lang, prev == MARKER, "\n".join(body) + "\n"))
    return out


def _path() -> str:
    """PATH with this interpreter's scripts first (the ``magrs`` command of this install)."""
    return os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])


def _run_shell(block: Block, cwd: Path) -> None:
    env = dict(os.environ, MPLBACKEND="Agg", PATH=_path())
    proc = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", block.code],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    if proc.returncode != 0:
        pytest.fail(
            f"{block.where()}: shell block exited with {proc.returncode}\n--- block\n{block.code}"
            f"--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}",
            pytrace=False,
        )


def _run_python(block: Block, namespace: dict[str, object]) -> None:
    # the block's own line numbers in tracebacks: pad so line 1 of the code is the line after the fence
    code = "\n" * block.line + block.code
    try:
        exec(compile(code, str(block.path), "exec"), namespace)
    except Exception as e:
        tb = "".join(traceback.format_exception(type(e), e, e.__traceback__)[-6:])
        message = f"{block.where()}: python block raised {type(e).__name__}: {e}\n{tb}"
    else:
        return
    pytest.fail(message, pytrace=False)


@pytest.mark.parametrize("path", DOCS, ids=[str(p.relative_to(ROOT)) for p in DOCS])
def test_doc_runs(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    todo = [b for b in blocks(path) if b.lang == "python" or (b.lang in SHELLS and b.runnable)]
    if not todo:
        pytest.skip(f"{path.name}: no python or runnable shell blocks")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict[str, object] = {"__name__": f"doc:{path.name}"}
    for block in todo:
        if block.lang == "python":
            _run_python(block, namespace)
        else:
            _run_shell(block, tmp_path)


def test_marker_only_on_shell_blocks() -> None:
    """A marker before a python block is redundant, before a text block a mistake."""
    wrong = [b.where() for p in DOCS for b in blocks(p) if b.runnable and b.lang not in SHELLS and b.lang != "python"]
    assert not wrong, f"{MARKER} before a block that is neither shell nor python: {wrong}"


def test_block_parser(tmp_path: Path) -> None:
    doc = tmp_path / "x.md"
    doc.write_text(
        "text\n\n<!-- runnable -->\n```bash\necho hi\n```\n\n```bash\nmagrs demo\n```\n"
        "```python\nx = 1\n```\n````text\n```python\nnot code\n```\n````\n",
        encoding="utf-8",
    )
    got = [(b.line, b.lang, b.runnable, b.code) for b in blocks(doc)]
    assert got == [
        (4, "bash", True, "echo hi\n"),
        (8, "bash", False, "magrs demo\n"),
        (11, "python", False, "x = 1\n"),
        (14, "text", False, "```python\nnot code\n```\n"),
    ]


def test_local_links_exist() -> None:
    """Every relative markdown link of the docs points at a file of the project."""
    missing = []
    for path in DOCS:
        text = path.read_text(encoding="utf-8")
        for m in re.finditer(r"\]\((?!https?:|#|mailto:)([^)#\s]+)", text):
            if not (path.parent / m[1]).exists():
                line = text.count("\n", 0, m.start()) + 1
                missing.append(f"{path.relative_to(ROOT)}:{line}: {m[1]}")
    assert not missing, "links to files that do not exist:\n  " + "\n  ".join(missing)


def test_ci_runs_the_readme_test_command() -> None:
    """.ci/run calls exactly the README's install-and-test command."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    i = next(i for i, line in enumerate(readme) if line.startswith("# install and run all tests"))
    command = readme[i + 1].strip()
    assert command.startswith("python3 -m pip install -e") and "pytest" in command
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert command in [line.strip() for line in ci], f".ci/run does not run the README's test command {command!r}"


def test_version_command() -> None:
    """``magrs --version`` prints ``magrs <magrs.__version__>`` (README, "Development")."""
    import magrs

    exe = shutil.which("magrs", path=_path())
    cmd = [exe] if exe else [sys.executable, "-m", "magrs.cli"]
    proc = subprocess.run([*cmd, "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"magrs {magrs.__version__}"
