"""The error type of every input that fails validation: all problems listed at once."""

from __future__ import annotations

import math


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


def number_problem(v, *, gt=None, ge=None, le=None) -> tuple[str, str] | None:
    """Why `v` is not an acceptable number, or None when it is: the one number rule.

    The scenario validator and the plan contract's checker both use it. A number is an
    ``int`` or ``float`` (a boolean is not), finite, and within the given bounds (``> gt``,
    ``>= ge``, ``<= le``; the first bound that fails is named).

    Returns:
        None, or ``(kind, message)`` with kind ``"type"`` (message ``"expected a number"``;
        callers add what they got), ``"finite"`` or ``"range"``.
    """
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return "type", "expected a number"
    x = float(v)
    if not math.isfinite(x):
        return "finite", f"must be finite, got {v}"
    for bound, op, ok in ((gt, ">", lambda b: x > b), (ge, ">=", lambda b: x >= b),
                          (le, "<=", lambda b: x <= b)):
        if bound is not None and not ok(bound):
            return "range", f"must be {op} {bound:g}, got {x:g}"
    return None
