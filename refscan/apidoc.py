"""docs/api.md written from the API's own signatures and docstrings: `python -m refscan.apidoc [OUT]`.

tests/refscan/test_api.py checks that docs/api.md is what this writes, so the page cannot drift from the code.
"""

from __future__ import annotations

import dataclasses
import inspect
import sys
from pathlib import Path

import refscan

HEADER = """# Python API (`import refscan`)

Written by `python -m refscan.apidoc` from the docstrings of `refscan/__init__.py`; every name below is in
`refscan.__all__` and typed (`py.typed`). A worked example that runs in the test suite is
[docs/example_api.py](example_api.py). Names outside `refscan` (the packages `app`, `drivers`, `estimation`,
`sim`) are the program's own and may change.
"""


def entry(name: str) -> str:
    """One API name as markdown: its signature or fields, and its docstring."""
    obj = getattr(refscan, name)
    doc = inspect.getdoc(obj) or ""
    if inspect.isfunction(obj):
        return f"## `{name}{inspect.signature(obj)}`\n\n{doc}\n"
    if inspect.isclass(obj):
        fields = ""
        if dataclasses.is_dataclass(obj):
            fields = "\n".join(f"- `{f.name}`: `{f.type}`" for f in dataclasses.fields(obj)) + "\n\n"
        return f"## class `{name}`\n\n{fields}{doc}\n"
    if isinstance(obj, (tuple, list)):
        return f"## `{name}`\n\n`{', '.join(map(str, obj))}`\n"
    return f"## `{name}`\n\n{doc}\n"


def api_markdown() -> str:
    """The whole page: the header, then every name of refscan.__all__ in alphabetical order."""
    return "\n".join([HEADER, *(entry(n) for n in sorted(refscan.__all__, key=str.lower))])


def main(argv: list[str] | None = None) -> int:
    """Write the page (default docs/api.md of this checkout)."""
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else Path(__file__).resolve().parents[1] / "docs" / "api.md"
    out.write_text(api_markdown(), encoding="utf-8")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
