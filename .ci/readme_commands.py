"""Print a command README.md marks for CI, so .ci/run runs exactly what the README says.

A marker is an HTML comment ``<!-- ci:NAME ... -->`` on its own line; the command is the
body of the fenced code block that follows it. ``python3 .ci/readme_commands.py NAME``
prints that body; a missing or malformed marker is an error (exit 2), so the README and
CI cannot drift apart silently.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

_MARK = re.compile(r"^<!--\s*ci:(?P<name>[\w-]+)\b.*-->\s*$")
_FENCE = re.compile(r"^(```|~~~)")


def readme_commands(text: str) -> dict[str, str]:
    """Every ``ci:NAME`` marker of `text` and the code block that follows it.

    Raises:
        ValueError: a marker not followed by a fenced block, an empty or unclosed block,
            or a name used twice.
    """
    lines = text.splitlines()
    out: dict[str, str] = {}
    i = 0
    while i < len(lines):
        m = _MARK.match(lines[i].strip())
        i += 1
        if not m:
            continue
        name = m["name"]
        if name in out:
            raise ValueError(f"README: marker ci:{name} is used twice")
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines) or not _FENCE.match(lines[i].strip()):
            raise ValueError(f"README: marker ci:{name} is not followed by a fenced code block")
        fence = _FENCE.match(lines[i].strip())[1]
        i += 1
        body = []
        while i < len(lines) and not lines[i].strip().startswith(fence):
            body.append(lines[i])
            i += 1
        if i >= len(lines):
            raise ValueError(f"README: the code block after ci:{name} is not closed")
        i += 1
        cmd = "\n".join(body).strip()
        if not cmd:
            raise ValueError(f"README: the code block after ci:{name} is empty")
        out[name] = cmd
    return out


def main(argv: list[str]) -> int:
    if len(argv) not in (1, 2):
        print("usage: readme_commands.py NAME [README]", file=sys.stderr)
        return 2
    readme = Path(argv[1]) if len(argv) == 2 else Path(__file__).resolve().parents[1] / "README.md"
    try:
        cmds = readme_commands(readme.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        print(f"readme_commands: {e}", file=sys.stderr)
        return 2
    if argv[0] not in cmds:
        print(f"readme_commands: README has no ci:{argv[0]} marker (has: {sorted(cmds)})", file=sys.stderr)
        return 2
    print(cmds[argv[0]])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
