"""The error type of every input that fails validation: all problems listed at once."""

from __future__ import annotations


class ProblemsError(ValueError):
    """Bad input; `problems` lists each problem as ``field: message``, `source` names the file."""

    what = "input"

    def __init__(self, problems: list[str], source: str | None = None):
        self.problems = list(problems)
        self.source = source
        head = f"{source}: " if source else ""
        n = len(self.problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{head}{n} problem{'s' if n != 1 else ''} in {self.what}:\n{lines}")
