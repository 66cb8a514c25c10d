"""docs/python.md runs as written: its python blocks, in order, in one namespace and an empty folder; each block's
printed output matches the text block under it, numbers with a decimal point to 1 % (the page states which figures
are seeded results and which are fixed), integers and words exactly."""

import contextlib
import io
import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "python.md"
NUMBER = re.compile(r"-?\d+\.\d+(?:e-?\d+)?|-?\d+")


def blocks() -> list[tuple[str, str | None]]:
    """(code, expected output or None) for every python block."""
    parts = re.findall(r"```(python|text)\n(.*?)```", DOC.read_text(), flags=re.S)
    out = []
    for i, (kind, body) in enumerate(parts):
        if kind == "python":
            nxt = parts[i + 1] if i + 1 < len(parts) else None
            out.append((body, nxt[1] if nxt and nxt[0] == "text" else None))
    return out


def same(printed: str, expected: str) -> bool:
    got, want = printed.split(), expected.split()
    if len(got) != len(want):
        return False
    for g, w in zip(got, want, strict=True):
        gn, wn = NUMBER.findall(g), NUMBER.findall(w)
        if NUMBER.sub("#", g) != NUMBER.sub("#", w) or len(gn) != len(wn):
            return False
        for a, b in zip(gn, wn, strict=True):
            if "." in b:
                if abs(float(a) - float(b)) > 0.01 * abs(float(b)) + 1e-12:
                    return False
            elif a != b:
                return False
    return True


def test_the_checker_tells_a_figure_off_by_more_than_its_tolerance():
    assert same("ISE 0.0121 (trial 43)", "ISE 0.0120 (trial 43)")
    assert not same("ISE 0.0125 (trial 43)", "ISE 0.0120 (trial 43)")
    assert not same("ISE 0.0120 (trial 44)", "ISE 0.0120 (trial 43)")


def test_every_block_runs_and_prints_what_the_page_says(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = blocks()
    assert len(code) >= 5
    ns: dict = {}
    for i, (body, expected) in enumerate(code):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            exec(compile(body, f"{DOC.name} block {i + 1}", "exec"), ns)
        if expected is not None:
            assert same(buf.getvalue(), expected), f"block {i + 1} printed:\n{buf.getvalue()}\nthe page says:\n" \
                                                   f"{expected}"
    assert (tmp_path / "tuned_errors.png").exists() and (tmp_path / "bsmc-s2.yaml").exists()
    from checks import assert_png

    assert_png(tmp_path / "tuned_errors.png")


if __name__ == "__main__":  # print what each block prints (to write the page)
    ns: dict = {}
    for body, _ in blocks():
        exec(body, ns)
        print("----")
    pytest.main([__file__])
