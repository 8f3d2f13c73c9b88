"""README.md states only what the shipped data and commands give.

Its two generated tables sit between marker comments and are held here to their sources: Table 1 to
``mjbalance table1 --markdown`` (``analysis.table1.markdown`` of ``table1()``'s rows), the contact verdicts to the
shipped ``mjbalance/data/contact_validity.json``. The commands it names must parse, its links must exist, its test
command must be the one CI runs, and its prose stays short.

Run as a script to write the generated tables again: ``.venv/bin/python tests/test_readme.py [ROWS.json]``, where
``ROWS.json`` is the output of ``mjbalance table1 --json`` (without it Table 1 is computed, minutes).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CONTACT_REPORT = ROOT / "mjbalance" / "data" / "contact_validity.json"
ONLINE_BASELINE = ROOT / "mjbalance" / "data" / "online_baseline.json"
TEST_COMMAND = 'python3 -m venv .venv && .venv/bin/pip install -q -e ".[test]" && .venv/bin/python -m pytest'
MAX_PROSE_WORDS = 1500
HISTORY = re.compile(r"session [0-9]|the issue'?s|issue [0-9]", re.IGNORECASE)
"""What development history looks like in the tree (``git grep -niE`` of the same pattern must find nothing)."""
HISTORY_SUFFIXES = (".py", ".md", ".sh", ".json")


def block(text: str, name: str) -> str:
    """The text between ``<!-- name:begin -->`` and ``<!-- name:end -->``, without the surrounding newlines."""
    m = re.search(rf"<!-- {name}:begin -->\n(.*?)<!-- {name}:end -->", text, re.DOTALL)
    if m is None:
        raise AssertionError(f"README.md has no {name} block (<!-- {name}:begin --> ... <!-- {name}:end -->)")
    return m.group(1).strip("\n")


def with_block(text: str, name: str, body: str) -> str:
    """``text`` with the ``name`` block's contents replaced by ``body``."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    body = body.strip("\n")
    return f"{head}{begin}\n{body}\n{end}{tail}"


def contact_markdown(report: dict) -> str:
    """The README's verdict table from a ``mjbalance validate --foot-sweep`` report: per model, the table's pushes
    (those its pinned-foot gains balance pinned) run on the contact foot, and the shortest soles."""

    def sole(value: float | None, note: str | None = None) -> str:
        return f"{value:.3g}" if value is not None else (note or "-")

    lines = [
        "| model | table pushes | foot stays put | foot tilts, lifts or slides | falls, foot flat | smallest CoP margin"
        " (mm) | shortest sole, static (m) | shortest sole, under the pushes (m) | +-50 N.m keeps the foot flat |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for model, summary in report["summary"].items():
        t = summary["controllers"]["table"]
        sweep = report.get("foot_sweep", {}).get(model, {})
        static = sweep.get("static", {}).get("shortest_sole_m")
        pushed = sweep.get("under_pushes", {})
        lines.append(
            f"| {model} | {t['pinned_balanced_rows']} | {t['holds']} | {t['contact_violated']} | "
            f"{t['fell_with_flat_foot']} | {1000 * t['min_cop_margin_m']:.1f} | {sole(static)} | "
            f"{sole(pushed.get('shortest_sole_m'), pushed.get('note'))} | {'yes' if t['foot_flat'] else 'no'} |"
        )
    return "\n".join(lines)


def prose_words(text: str) -> int:
    """Words outside code (fenced blocks and inline spans), tables and HTML comments."""
    text = re.sub(r"```.*?```", " ", text, flags=re.DOTALL)
    text = re.sub(r"<!--.*?-->", " ", text, flags=re.DOTALL)
    text = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("|"))
    text = re.sub(r"`[^`]*`", " ", text)
    return len(re.findall(r"[A-Za-z0-9][\w'+./-]*", text))


def _readme() -> str:
    return README.read_text()


def _table1_rows() -> list[dict]:
    from mjbalance.analysis.table1 import table1

    return table1()


def test_block_round_trip() -> None:
    text = "a\n<!-- x:begin -->\nold\n<!-- x:end -->\nb\n"
    assert with_block(text, "x", "new\nlines") == "a\n<!-- x:begin -->\nnew\nlines\n<!-- x:end -->\nb\n"
    assert block(with_block(text, "x", "new"), "x") == "new"
    with pytest.raises(AssertionError, match="no y block"):
        block(text, "y")


def test_prose_words_leaves_out_code_tables_and_comments() -> None:
    text = "one two\n\n```bash\nthree four\n```\n| five | six |\n<!-- seven -->\n`eight nine` ten 10.5 N.m\n"
    assert prose_words(text) == 5  # one two ten 10.5 N.m


def test_markdown_cells() -> None:
    """The paper's figure on pinned rows only; a bound labelled by its method (an unknown one by its name)."""
    from mjbalance.analysis.table1 import markdown

    def row(foot: str, controller: str, **extra) -> dict:
        return {"model": "two_link", "foot": foot, "controller": controller, "kind": "constant", "site": "head",
                "direction": -1, "max": 36.254, "unit": "N", "paper": 35.0 if controller == "lqr" else 40.0,
                **extra}  # fmt: skip

    text = markdown([row("pinned", "lqr"), row("pinned", "optimized", bound=45.06, bound_method="trajopt"),
                     row("contact", "lqr"), row("contact", "optimized", bound=41.6, bound_method="grid")])  # fmt: skip
    lines = text.splitlines()
    assert lines[0] == "Largest push at the head to the left (-x):"
    assert lines[2] == "| model | foot | constant (N): paper | LQR | optimized | bound |"
    assert lines[4] == "| two_link | pinned | 40 (LQR 35) | 36.25 | 36.25 | 45.06 (found) |"
    assert lines[5] == "| two_link | contact | - | 36.25 | 36.25 | 41.6 (grid) |"


def test_prose_is_short() -> None:
    assert prose_words(_readme()) <= MAX_PROSE_WORDS


def test_contact_table_is_the_shipped_report() -> None:
    report = json.loads(CONTACT_REPORT.read_text())
    assert block(_readme(), "contact") == contact_markdown(report)


def test_rates_table_is_the_shipped_baseline() -> None:
    """The online controller's recovery rates in the README are the shipped measurement's
    (``analysis.rates.rates_markdown`` of ``data/online_baseline.json``)."""
    from mjbalance.analysis.rates import rates_markdown

    assert block(_readme(), "rates") == rates_markdown(json.loads(ONLINE_BASELINE.read_text()))


def test_contact_table_counts_add_up() -> None:
    """Every push of a model's table is counted once: it holds, violates the contact checks, or falls flat-footed."""
    report = json.loads(CONTACT_REPORT.read_text())
    for model, summary in report["summary"].items():
        t = summary["controllers"]["table"]
        assert t["holds"] + t["contact_violated"] + t["fell_with_flat_foot"] == t["pinned_balanced_rows"], model
        assert t["foot_flat"] == (t["contact_violated"] == 0), model


def test_table1_paper_and_bound_columns_are_the_sources(model_cache) -> None:
    """Fast part of the check below: with the README's own LQR and optimized figures put back into the rows, the
    paper's figures (``mjbalance.paper``) and the bounds (exact, or read from the shipped cache) give the same table."""
    from mjbalance import constants as C
    from mjbalance import paper
    from mjbalance.analysis.bounds.cache import viability_bound
    from mjbalance.analysis.table1 import markdown
    from mjbalance.errors import MjBalanceError

    shown = block(_readme(), "table1")
    cells: dict[tuple[int, str, str], list[str]] = {}
    direction = 0
    for line in shown.splitlines():
        if line.startswith("Largest push"):
            direction = 1 if "(+x" in line else -1
        elif line.startswith("| ") and not line.startswith("| model"):
            parts = [c.strip() for c in line.strip("|").split("|")]
            cells[direction, parts[0], parts[1]] = parts[2:]
    assert cells, "the table1 block has no rows"
    rows = []
    for (d, model, foot), values in cells.items():
        bm = model_cache(model, foot)
        for i, (kind, unit) in enumerate((("impulse", "N.s"), ("constant", "N"))):
            try:
                bound = viability_bound(bm, kind, "head", d)
            except MjBalanceError:
                bound = None
            for controller, cell in (("lqr", values[4 * i + 1]), ("optimized", values[4 * i + 2])):
                row = {"model": model, "foot": foot, "controller": controller, "kind": kind, "site": "head",
                       "direction": d, "unit": unit, "paper": paper.table1_value(model, controller, kind, d),
                       "max": None if cell == "-" else float(cell)}  # fmt: skip
                if bound is not None:
                    row.update(bound=float(bound.bound), bound_method=bound.method)
                rows.append(row)
    assert {m for _, m, _ in cells} == set(C.MODEL_NAMES)
    assert markdown(rows).strip("\n") == shown


@pytest.mark.slow
def test_table1_is_what_table1_markdown_prints() -> None:
    """No number typed twice: the README's Table 1 is ``markdown(table1())``, every max found again by simulation."""
    import difflib

    from mjbalance.analysis.table1 import markdown

    shown, computed = block(_readme(), "table1"), markdown(_table1_rows()).strip("\n")
    diff = difflib.unified_diff(shown.splitlines(), computed.splitlines(), "README.md", "table1", lineterm="")
    assert shown == computed, (
        "README.md's Table 1 is stale: write it again with `.venv/bin/python tests/test_readme.py` "
        "(or paste `mjbalance table1 --markdown` between the table1 markers)\n" + "\n".join(diff)
    )


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", _readme(), re.DOTALL)


@pytest.mark.parametrize("index", range(len(_python_blocks())))
def test_python_examples_run(index: int, capsys: pytest.CaptureFixture[str]) -> None:
    """Every Python example runs as written and prints something (they are the README's usage, not decoration)."""
    exec(compile(_python_blocks()[index], f"README.md python block {index}", "exec"), {})
    assert capsys.readouterr().out.strip()


def test_test_command_is_the_one_ci_runs() -> None:
    assert TEST_COMMAND in _readme().splitlines()
    assert TEST_COMMAND in (ROOT / ".ci" / "run").read_text().splitlines()


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    from mjbalance.cli import build_parser

    parser = build_parser()
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


def test_commands_in_code_blocks_parse() -> None:
    """Every ``mjbalance`` command line in a fenced block parses with the real parser (options and values)."""
    from mjbalance.cli import build_parser

    code = "\n".join(re.findall(r"```bash\n(.*?)```", _readme(), re.DOTALL))
    code = re.sub(r"\\\n\s*", " ", code)
    lines = [m.group(1) for m in re.finditer(r"^(?:MUJOCO_GL=\w+ )?(?:\.venv/bin/)?mjbalance (.+)$", code, re.M)]
    assert lines, "no mjbalance command in a code block"
    for line in lines:
        argv = shlex.split(line.split("#")[0])
        try:
            build_parser().parse_args(argv)
        except SystemExit as e:
            raise AssertionError(f"README command does not parse: mjbalance {line}") from e


def test_inline_commands_name_real_subcommands_and_options() -> None:
    subparsers = _subparsers()
    spans = re.findall(r"`mjbalance ([^`]+)`", _readme())
    assert spans
    for span in spans:
        words = span.split()
        name = words[0].rstrip(",")
        assert name in subparsers or name == "<command>", f"unknown subcommand in `mjbalance {span}`"
        if name in subparsers:
            parser = subparsers[name]
            nested = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
            if nested and len(words) > 1 and words[1] in nested[0].choices:  # e.g. `tables build`
                parser = nested[0].choices[words[1]]
            options = {s for a in parser._actions for s in a.option_strings}
            for flag in (w for w in words[1:] if w.startswith("--")):
                assert flag in options, f"`mjbalance {span}`: {name} has no option {flag}"


def test_local_links_exist() -> None:
    for target in re.findall(r"\]\(([^)#]+)\)", _readme()):
        if "://" not in target:
            assert (ROOT / target).exists(), target


def _tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        return [ROOT / p for p in out.splitlines()]
    except (OSError, subprocess.CalledProcessError):
        return [p for p in ROOT.rglob("*") if ".venv" not in p.parts and ".git" not in p.parts]


def test_no_development_history_in_the_tree() -> None:
    """The repository speaks of the software: history goes to commit messages and ``docs/notes/``."""
    hits = []
    for path in _tracked_files():
        if path.suffix in HISTORY_SUFFIXES and path.is_file():
            for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
                if HISTORY.search(line):
                    hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:80]}")
    assert not hits, "\n".join(hits)


def main(argv: list[str] | None = None) -> int:
    """Write README.md's generated tables again (Table 1 from a ``mjbalance table1 --json`` file, or computed)."""
    from mjbalance.analysis.table1 import markdown

    args = sys.argv[1:] if argv is None else argv
    rows = json.loads(Path(args[0]).read_text()) if args else _table1_rows()
    text = with_block(_readme(), "table1", markdown(rows))
    text = with_block(text, "contact", contact_markdown(json.loads(CONTACT_REPORT.read_text())))
    from mjbalance.analysis.rates import rates_markdown

    text = with_block(text, "rates", rates_markdown(json.loads(ONLINE_BASELINE.read_text())))
    README.write_text(text)
    print(f"wrote {README.relative_to(ROOT)}: {prose_words(text)} words of prose")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
