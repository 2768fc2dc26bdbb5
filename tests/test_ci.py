"""`.ci/run` runs README.md's two commands verbatim: the extraction and the exit codes."""

import shutil
import subprocess
from pathlib import Path

import pytest
from _load import load_script

ROOT = Path(__file__).resolve().parents[1]


def _module():
    return load_script("readme_commands", ".ci/readme_commands.py")


def test_the_readme_commands_are_the_ones_shown():
    cmds = _module().readme_commands((ROOT / "README.md").read_text(encoding="utf-8"))
    assert set(cmds) == {"main", "test"}
    # Exactly the first two bash blocks of the README, in the order the README shows them.
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = text.split("```bash\n")[1:3]
    shown = [b.split("\n```")[0].strip() for b in blocks]
    assert shown == [cmds["main"], cmds["test"]]
    assert cmds["main"].endswith("fdsjax run --out out/demo")
    assert "pytest" in cmds["test"]


@pytest.mark.parametrize(
    "text, message",
    [
        ("<!-- ci:main -->\nno block\n", "not followed by a fenced code block"),
        ("<!-- ci:main -->\n```bash\nls\n", "not closed"),
        ("<!-- ci:main -->\n```bash\n```\n", "empty"),
        ("<!-- ci:a -->\n```\nls\n```\n<!-- ci:a -->\n```\npwd\n```\n", "used twice"),
    ],
)
def test_a_malformed_marker_is_an_error(text, message):
    with pytest.raises(ValueError, match=message):
        _module().readme_commands(text)


def test_extraction_keeps_the_command_verbatim():
    text = "intro\n\n<!-- ci:x (note) -->\n\n```bash\n  a && b | c 'q'  \n```\n```bash\nother\n```\n"
    assert _module().readme_commands(text) == {"x": "a && b | c 'q'"}


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
@pytest.mark.parametrize("test_cmd, expected", [("exit 5", 5), ("true", 0), ("false && true", 1)])
def test_ci_run_propagates_exit_codes(tmp_path, test_cmd, expected):
    """.ci/run in a throwaway repository whose README's commands are stand-ins."""
    repo = tmp_path / "repo"
    (repo / ".ci").mkdir(parents=True)
    for f in ("run", "readme_commands.py"):
        shutil.copy2(ROOT / ".ci" / f, repo / ".ci" / f)
    (repo / "README.md").write_text(
        "<!-- ci:main -->\n```bash\ntest ! -e .venv && touch .venv && echo main-ran\n```\n\n"
        f"<!-- ci:test -->\n```bash\ntest ! -e .venv && touch .venv && {test_cmd}\n```\n"
    )
    (repo / ".gitignore").write_text(".venv\n")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run([*git, "-C", str(repo), "add", "-A"], check=True)
    subprocess.run([*git, "-C", str(repo), "commit", "-qm", "x"], check=True)
    (repo / ".venv").write_text("the developer's venv: .ci/run must not touch it")
    r = subprocess.run([str(repo / ".ci" / "run")], check=False, capture_output=True, text=True)
    assert r.returncode == expected, r.stdout + r.stderr
    # Each command ran in its own clone: neither saw the other's (or the developer's) .venv.
    assert ("main-ran" in r.stdout) == (expected == 0)
    assert (repo / ".venv").read_text().startswith("the developer's venv")
